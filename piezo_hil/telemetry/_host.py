"""Entry point of the telemetry sink-host process (``Publisher(process=True)``)."""

from __future__ import annotations

from piezo_hil.telemetry.publisher import _host_main

if __name__ == "__main__":
    _host_main()
