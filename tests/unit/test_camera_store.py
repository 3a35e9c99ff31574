"""The camera kept between sessions (edge.service.camera_store): round trip, refusals with clear
messages (corrupt, other format, other image size, other camera), atomic save, the default path
from systemd's StateDirectory, and CameraSession's load / refuse / save decisions."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from edge.camera_model import CameraModel
from edge.service.camera_store import (
    CameraSession,
    CameraStoreError,
    StoredCamera,
    default_path,
    from_json,
    load_camera,
    save_camera,
    to_json,
)
from edge.types import EventKind


def camera(with_intrinsics: bool = True) -> CameraModel:
    k = np.array([[450.0, 0.0, 361.5], [0.0, 452.0, 287.0], [0.0, 0.0, 1.0]])
    r = np.array([[0.6, -0.8, 0.0], [-0.3, -0.225, -0.927], [0.742, 0.557, -0.375]])
    r, _ = np.linalg.qr(r)
    t = np.array([0.1, 1.2, 3.9])
    p = k @ np.column_stack([r, t])
    if not with_intrinsics:
        return CameraModel(P=p, rms_px=2.5, n_points=300, method="pinhole")
    return CameraModel(P=p, rms_px=1.25, n_points=240, method="pnp", K=k,
                       dist=np.array([-0.21, 0.05, 0.001, -0.002, 0.0]), R=r, t=t)


def stored(cam: CameraModel | None = None) -> StoredCamera:
    return StoredCamera(cam or camera(), (720, 576), 0.0, "cam+v4l2:///dev/video0",
                        "2026-12-14T21:00:00Z", calibration={"frames": 40, "spread": 0.08,
                                                              "arm": [1.5, float("nan")]})


@pytest.mark.parametrize("with_k", [True, False])
def test_round_trip(tmp_path: Path, with_k: bool) -> None:
    s = stored(camera(with_k))
    path = tmp_path / "state" / "camera.json"
    save_camera(path, s)
    back = load_camera(path, (720, 576), "cam+v4l2:///dev/video0")
    assert back.image_size == (720, 576) and back.camera_uri == s.camera_uri
    assert back.camera.method == s.camera.method and back.camera.n_points == s.camera.n_points
    assert back.camera.rms_px == pytest.approx(s.camera.rms_px)
    assert back.created_utc == s.created_utc and "ENU" in back.world and back.root_z_m == 0.0
    assert back.calibration["frames"] == 40 and back.calibration["arm"][1] is None  # NaN: null
    np.testing.assert_array_equal(back.camera.P, s.camera.P)
    for name in ("K", "dist", "R", "t"):
        a, b = getattr(back.camera, name), getattr(s.camera, name)
        assert (a is None) == (b is None)
        if a is not None:
            np.testing.assert_array_equal(a, b)
    pts = np.array([[1.0, 2.0, 0.5], [3.0, -1.0, 1.5]])
    np.testing.assert_allclose(back.camera.project(pts), s.camera.project(pts), atol=1e-9)
    assert [p.name for p in path.parent.iterdir()] == ["camera.json"]  # no temporary left


def test_other_image_size_or_camera_refused(tmp_path: Path) -> None:
    path = tmp_path / "camera.json"
    save_camera(path, stored())
    with pytest.raises(CameraStoreError, match=r"calibrated on 720x576 frames, this camera "
                                               r"delivers 640x480"):
        load_camera(path, (640, 480))
    with pytest.raises(CameraStoreError, match="calibrated for camera 'cam\\+v4l2:///dev/video0'"):
        load_camera(path, (720, 576), "cam+rtsp://10.0.0.7/stream")
    load_camera(path)  # nothing to check against: fine


@pytest.mark.parametrize("text, match", [
    ("{not json", "not valid JSON"),
    ("[]", "not a kinefuse camera file"),
    (json.dumps({"format": "kinefuse-camera", "version": 99}), "format version 99"),
    (json.dumps({"format": "kinefuse-camera", "version": 1, "image_size": [720, 576]}),
     "'P' is missing"),
    (json.dumps({"format": "kinefuse-camera", "version": 1, "P": [[1, 0, 0], [0, 1, 0]],
                 "image_size": [720, 576]}), r"'P' has shape \(2, 3\)"),
    (json.dumps({"format": "kinefuse-camera", "version": 1, "P": np.zeros((3, 4)).tolist(),
                 "image_size": [720, 576]}), "singular"),
    (json.dumps({"format": "kinefuse-camera", "version": 1, "P": np.eye(3, 4).tolist(),
                 "image_size": [720]}), "'image_size' must be"),
    (json.dumps({"format": "kinefuse-camera", "version": 1, "P": np.eye(3, 4).tolist(),
                 "image_size": [720, 576], "dist": [0.1, 0.2, 0.3]}), "4, 5 or 8"),
])
def test_corrupt_files_refused(tmp_path: Path, text: str, match: str) -> None:
    path = tmp_path / "camera.json"
    path.write_text(text)
    with pytest.raises(CameraStoreError, match=match) as info:
        load_camera(path, (720, 576))
    assert str(path) in str(info.value)


def test_truncated_file_and_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "camera.json"
    save_camera(path, stored())
    text = path.read_text()
    path.write_text(text[: len(text) // 2])  # a power cut mid-write of a non-atomic writer
    with pytest.raises(CameraStoreError, match="not valid JSON"):
        load_camera(path)
    with pytest.raises(CameraStoreError, match="no saved camera yet"):
        load_camera(tmp_path / "nope.json")
    assert from_json(to_json(stored())).image_size == (720, 576)


def test_unwritable_folder(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(CameraStoreError, match="cannot save the camera"):
        save_camera(blocker / "camera.json", stored())


def test_default_path() -> None:
    assert default_path(Path("/x/cam.json"), {"STATE_DIRECTORY": "/var/lib/kinefuse"}) == \
        Path("/x/cam.json")
    assert default_path(None, {"STATE_DIRECTORY": "/var/lib/kinefuse:/var/lib/other"}) == \
        Path("/var/lib/kinefuse/camera.json")
    assert default_path(None, {}) is None


class _Pipe:
    """What CameraSession uses of a FusionPipeline."""

    def __init__(self, cam: CameraModel | None = None) -> None:
        self.camera = cam
        self.calibrated = cam is not None
        self.calibration_info = {"status": "calibrated", "rms_px": 3.0}

    def learn_background(self, image: np.ndarray) -> np.ndarray:
        return np.zeros(image.shape[:2], np.uint8)


def _frame(w: int = 720, h: int = 576) -> SimpleNamespace:
    return SimpleNamespace(image=np.zeros((h, w, 3), np.uint8), seq=3)


def test_session_refuses_wrong_size_then_saves_a_new_calibration(tmp_path: Path) -> None:
    path = tmp_path / "camera.json"
    save_camera(path, stored())
    ses = CameraSession(path, skeleton=None, camera_uri="cam+v4l2:///dev/video0")
    assert ses.camera is not None and ses.status["state"] == "loaded"
    pipe = _Pipe()
    assert ses.offer(pipe, _frame(640, 480), np.zeros((5, 4))) is None
    assert ses.camera is None and ses.status["state"] == "refused"
    ev = ses.drain_events()
    assert len(ev) == 1 and ev[0].kind is EventKind.ERROR and "640x480" in ev[0].message
    assert pipe.camera is None  # the pipeline calibrates itself, as without a file
    # ... and once it has, the new camera replaces the refused file
    new = camera(False)
    ses.after(_Pipe(new), _frame(640, 480))
    back = load_camera(path, (640, 480))
    np.testing.assert_array_equal(back.camera.P, new.P)
    assert "saved" in ses.drain_events()[0].message
    ses.after(_Pipe(camera()), _frame(640, 480))  # once per session
    np.testing.assert_array_equal(load_camera(path).camera.P, new.P)


def test_session_with_a_corrupt_file_goes_on(tmp_path: Path) -> None:
    path = tmp_path / "camera.json"
    path.write_text("garbage")
    ses = CameraSession(path, skeleton=None)
    assert ses.camera is None and ses.status["state"] == "refused"
    assert "not valid JSON" in ses.drain_events()[0].message
    assert ses.offer(_Pipe(), _frame(), np.zeros((5, 4))) is None
    missing = CameraSession(tmp_path / "none.json", skeleton=None)
    assert missing.camera is None and missing.status["state"] == "no saved camera yet"
    assert missing.drain_events() == []
