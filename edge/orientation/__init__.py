"""Per-IMU orientation (placeholder docstring, replaced below)."""
from edge.orientation.kalman import (FilterParams, FilterState, OrientationError, OrientationFilter,
                                     initial_state, run, step)

__all__ = ["FilterParams", "FilterState", "OrientationError", "OrientationFilter", "initial_state",
           "run", "step"]
