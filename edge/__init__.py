"""kinefuse edge application: clock sync, orientation, skeleton, vision, fusion, recorder,
service, evaluation, benchmarks and the command line."""

__version__ = "0.1.0"
