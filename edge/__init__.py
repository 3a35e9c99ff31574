"""kinefuse edge application: clock sync, orientation, skeleton, vision, fusion, recorder, service."""

__version__ = "0.1.0"
