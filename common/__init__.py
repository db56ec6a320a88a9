"""The library every DisasterVC process shares. Nothing here opens a socket or owns a process."""
