"""URI -> backend (DESIGN.md): ``imu+serial:///dev/ttyACM0?baud=921600``, ``cam+sim://...``.

Backends are imported lazily so that a board without, say, a camera stack can still open IMUs.
Register new backends in ``_IMU`` / ``_CAMERA`` below.
"""

from __future__ import annotations

import importlib
from urllib.parse import urlsplit

from drivers.base import CameraDriver, ImuDriver
from drivers.errors import UnknownScheme

_IMU: dict[str, str] = {
    "imu+serial": "drivers.imu.serial_node:SerialNodeDriver",
    "imu+i2c": "drivers.imu.i2c:I2cImuDriver",
    "imu+sim": "drivers.sim.sim_imu:SimImuDriver",
    "imu+replay": "edge.recorder.replay:ReplayImuDriver",
}
_CAMERA: dict[str, str] = {
    "cam+v4l2": "drivers.camera.v4l2:V4l2Camera",
    "cam+rtsp": "drivers.camera.rtsp:RtspCamera",
    "cam+file": "drivers.camera.file:FileCamera",
    "cam+sim": "drivers.sim.sim_camera:SimCamera",
    "cam+replay": "edge.recorder.replay:ReplayCamera",
}


def scheme_of(uri: str) -> str:
    return urlsplit(uri).scheme.lower()


def _load(table: dict[str, str], uri: str, what: str) -> type:
    scheme = scheme_of(uri)
    target = table.get(scheme)
    if target is None:
        known = ", ".join(sorted(table))
        raise UnknownScheme(f"unknown {what} URI scheme {scheme!r} in {uri!r}; known: {known}")
    module, _, name = target.partition(":")
    cls: type = getattr(importlib.import_module(module), name)
    return cls


def open_imu(uri: str) -> ImuDriver:
    """Construct (not yet open) the IMU backend for ``uri``; raises UnknownScheme."""
    drv: ImuDriver = _load(_IMU, uri, "IMU")(uri)
    return drv


def open_camera(uri: str) -> CameraDriver:
    """Construct (not yet open) the camera backend for ``uri``; raises UnknownScheme."""
    drv: CameraDriver = _load(_CAMERA, uri, "camera")(uri)
    return drv


def known_schemes() -> dict[str, list[str]]:
    return {"imu": sorted(_IMU), "camera": sorted(_CAMERA)}
