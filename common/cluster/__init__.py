"""Settings shared by the distributed services and their coordinator (no sockets are opened here)."""
