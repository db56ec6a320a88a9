"""Telemetry every DisasterVC process shares.

* :mod:`.metrics` — Prometheus metrics on a private registry, the metric catalogue, the HTTP
  endpoint and Prometheus file_sd target files.
* :mod:`.logging_setup` — log lines with time, service, pid and module; rate-limited warnings.
"""
