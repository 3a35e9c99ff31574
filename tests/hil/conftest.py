"""Hardware-in-the-loop tests: opt-in (``pytest -m hil``), and they skip unless devices are named.

    KINEFUSE_HIL_IMU="imu+i2c://1/0x68?mux=0x70&channel=0#torso,imu+serial:///dev/kinefuse/left_forearm"
    KINEFUSE_HIL_CAMERA="cam+v4l2:///dev/kinefuse/camera?deinterlace=none"
    KINEFUSE_HIL_SECONDS=10      # how long to record (default 10)
    .venv/bin/python -m pytest -m hil tests/hil -v

The IMU nodes must lie still on a table during the run (the at-rest checks).
"""

from __future__ import annotations

import os

import pytest


def _uris(var: str) -> list[str]:
    return [u.strip() for u in os.environ.get(var, "").split(",") if u.strip()]


def pytest_generate_tests(metafunc: pytest.Metafunc) -> None:
    if "imu_uri" in metafunc.fixturenames:
        uris = _uris("KINEFUSE_HIL_IMU")
        metafunc.parametrize("imu_uri", uris or [pytest.param(
            "", marks=pytest.mark.skip(reason="set KINEFUSE_HIL_IMU to the IMU URIs to test"))])
    if "camera_uri" in metafunc.fixturenames:
        uris = _uris("KINEFUSE_HIL_CAMERA")
        metafunc.parametrize("camera_uri", uris or [pytest.param(
            "", marks=pytest.mark.skip(reason="set KINEFUSE_HIL_CAMERA to the camera URI"))])


@pytest.fixture
def seconds() -> float:
    return float(os.environ.get("KINEFUSE_HIL_SECONDS", "10"))
