"""The live engine's automatic start (edge.service.fusion + camera_store + fusion.autostart) on
the simulated rig: a saved camera and no init file -> the trackers start by themselves from the
projected IMU pose and the published pose is fused (not IMU-only); without the file, or with one
for another image size, the engine stays IMU-only as before."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from edge.camera_model import CameraModel
from edge.config import resolve
from edge.service.camera_store import CameraSession, StoredCamera, save_camera
from edge.service.fusion import ImuOnlyResult, LiveFusion
from edge.skeleton import Mounting, Skeleton
from edge.types import SEGMENTS, Frame

SCENARIO = "drivers/sim/scenarios/short_test.toml"
N_FRAMES = 100  # the whole of short_test (4 s)


@pytest.fixture(scope="module")
def rig():  # type: ignore[no-untyped-def]
    from drivers.sim.rig import Rig

    return Rig.from_scenario(SCENARIO)


def saved_camera(rig, path: Path, size: tuple[int, int] | None = None) -> None:  # type: ignore[no-untyped-def]
    """The rig's true camera as a saved file (world: the room; the calibration root's height:
    the subject's root at frame 0)."""
    c = rig.camera
    r, _ = cv2.Rodrigues(np.asarray(c.rvec, dtype=np.float64).reshape(3))
    cam = CameraModel(P=np.asarray(c.P, dtype=np.float64), rms_px=0.0, n_points=0,
                      method="true", K=np.asarray(c.K, dtype=np.float64),
                      dist=np.asarray(c.dist, dtype=np.float64), R=r,
                      t=np.asarray(c.tvec, dtype=np.float64))
    root_z = float(rig.truth["joints_3d"][0, 0, 2])
    save_camera(path, StoredCamera(cam, size or (c.width, c.height), root_z,
                                   f"cam+sim://{SCENARIO}"))


def run(rig, engine: LiveFusion, n: int = N_FRAMES) -> list[object]:  # type: ignore[no-untyped-def]
    """IMU samples and frames in time order, as replay hands them over."""
    items: list[tuple[int, int, object]] = []
    for s in SEGMENTS:
        items += [(x.t_sample_ns, 0, x) for x in rig.imu_samples(s)]
    frames = [f for f, _ in rig.frames(0, n)]
    items += [(f.t_sample_ns, 1, f) for f in frames]
    items.sort(key=lambda it: (it[0], it[1]))
    last_t = frames[-1].t_sample_ns
    out = []
    for t, kind, it in items:
        if t > last_t:
            break
        if kind == 0:
            engine.on_imu(it)  # type: ignore[arg-type]
        else:
            assert isinstance(it, Frame)
            out.append(engine.on_frame(it))
    return out


def engine(rig, path: Path | None) -> LiveFusion:  # type: ignore[no-untyped-def]
    session = None if path is None else CameraSession(path, Skeleton(rig.subject),
                                                      f"cam+sim://{SCENARIO}")
    return LiveFusion(rig.subject, mounting=Mounting(np.asarray(rig.truth["mount_quat"])),
                      camera_session=session)


def test_saved_camera_starts_the_trackers_and_the_pose_is_fused(rig, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    path = tmp_path / "camera.json"
    saved_camera(rig, path)
    lf = engine(rig, path)
    results = run(rig, lf)
    kinds = [type(r).__name__ for r in results]
    started = lf.camera_session.status
    assert started["state"] == "started", started
    k0 = kinds.index("FrameResult")
    # nothing (nodes not all heard yet) or the IMU-only pose until then
    assert all(r is None or isinstance(r, ImuOnlyResult) for r in results[:k0])
    assert any(isinstance(r, ImuOnlyResult) for r in results[:k0])
    assert 5 <= k0 < N_FRAMES - 15, k0
    fused = results[k0 + 1:]
    assert all(type(r).__name__ == "FrameResult" for r in fused)
    assert all(r.calibrated and r.fused_3d is not None for r in fused)  # type: ignore[attr-defined]
    # the trackers measure: most frames update the UKF with tracked parts
    used = [len(r.used) for r in fused]  # type: ignore[attr-defined]
    assert np.mean([u >= 2 for u in used]) > 0.5, used
    # on the subject: fused joints within tens of pixels of the truth (boxes: 9-13 px on this
    # scenario in autostart_eval runs; a wrong start would be off by the body's size)
    truth = rig.truth["joints_2d"]
    err = [np.linalg.norm(r.fused_px - truth[r_seq], axis=1).mean()  # type: ignore[attr-defined]
           for r, r_seq in zip(fused, range(k0 + 1, len(results)), strict=True)]
    assert np.mean(err) < 40.0, np.round(err, 1)
    # the root: 0.65 m off here (0.25 m across the viewing ray, the rest along it: only the
    # height plane fixes that), with a -26 deg body heading offset; the fused pose is on the
    # subject all the same (above)
    root = np.asarray(started["root_m"])
    true_root = rig.truth["joints_3d"][k0, 0]
    centre = -np.linalg.solve(np.asarray(rig.camera.P)[:, :3], np.asarray(rig.camera.P)[:, 3])
    ray = (true_root - centre) / np.linalg.norm(true_root - centre)
    e = root - true_root
    assert np.linalg.norm(e - (e @ ray) * ray) < 0.4 and abs(e @ ray) < 1.0, e
    events = lf.drain_events()
    assert any("trackers started automatically" in e.message for e in events), events
    # a camera known from the file is not saved again
    assert not any("saved to" in e.message for e in events)


def test_without_a_file_or_for_another_size_the_engine_stays_imu_only(rig, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    path = tmp_path / "camera.json"
    saved_camera(rig, path, size=(640, 480))
    for p in (None, path):
        lf = engine(rig, p)
        results = run(rig, lf, 20)
        assert all(r is None or isinstance(r, ImuOnlyResult) for r in results)
    assert lf.camera_session is not None and lf.camera_session.status["state"] == "refused"
    assert "640x480" in lf.drain_events()[0].message


def test_from_config_wires_the_camera_file(tmp_path: Path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    path = tmp_path / "cam.json"
    base = {"camera": {"uri": "cam+sim://x"},
            "imu": {s: {"uri": f"imu+sim://x#{s}"} for s in SEGMENTS}}
    cfg = resolve({**base, "fusion": {"camera_file": str(path)}})
    lf = LiveFusion.from_config(cfg)
    assert lf.camera_session is not None and lf.camera_session.path == path
    assert lf.camera_session.status["state"] == "no saved camera yet"
    monkeypatch.delenv("STATE_DIRECTORY", raising=False)
    assert LiveFusion.from_config(resolve(base)).camera_session is None
    monkeypatch.setenv("STATE_DIRECTORY", str(tmp_path))
    lf = LiveFusion.from_config(resolve(base))
    assert lf.camera_session is not None and lf.camera_session.path == tmp_path / "camera.json"
