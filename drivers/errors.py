"""The driver layer's exception tree."""


class DriverError(Exception):
    """A device could not be opened, configured or read."""


class DeviceNotFound(DriverError):
    """The device named by a URI is not there (unplugged, wrong path, wrong address)."""


class DeviceMismatch(DriverError):
    """The device answered but is not what was expected (chip ID, protocol version)."""


class UnknownScheme(DriverError):
    """A URI scheme that no backend handles."""
