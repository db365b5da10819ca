"""drivefx's version, in the lowest layer so provenance can record it without the facade."""

__version__ = "0.2.0"
