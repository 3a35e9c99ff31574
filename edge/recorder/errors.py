"""The recorder layer's exception tree (DESIGN.md: one tree per layer)."""


class RecorderError(Exception):
    """The recorder could not be configured, started or could not write."""


class LogFormatError(RecorderError):
    """A file is not an MCAP log, or not one of ours, or is damaged beyond what was asked."""


class SalvageError(LogFormatError):
    """An interrupted log could not be salvaged (not MCAP at all, or no complete record)."""
