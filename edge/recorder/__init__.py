"""The MCAP recorder (see :mod:`edge.recorder.recorder`)."""
