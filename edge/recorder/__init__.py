"""The MCAP recorder (see :mod:`edge.recorder.recorder`)."""

from edge.recorder.errors import LogFormatError, RecorderError, SalvageError
from edge.recorder.recorder import (
    Diagnostic,
    Recorder,
    RecorderConfig,
    RecorderStatus,
    SessionMetadata,
)
from edge.recorder.salvage import SalvageResult, salvage, scan

__all__ = [
    "Diagnostic", "LogFormatError", "Recorder", "RecorderConfig", "RecorderError",
    "RecorderStatus", "SalvageError", "SalvageResult", "SessionMetadata", "salvage", "scan",
]
