"""The ``drivefx`` command line (click + rich)."""
