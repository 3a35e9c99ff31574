"""The automatic start's root search (edge.fusion.autostart) on synthetic masks with a known
answer: a body rasterised from sampled 3D points (with legs, which the search's model lacks, and
other radii than its own), refusals on empty, saturated, noise and two-person masks, and the
AutoStarter's confirmation."""

from __future__ import annotations

import numpy as np
import pytest

from edge import quat
from edge.camera_model import CameraModel
from edge.fusion.autostart import (
    AutoStarter,
    AutoStartError,
    AutoStartParams,
    find_root,
    yawed,
)
from edge.skeleton import JOINT_INDEX, Skeleton
from edge.types import SubjectMeasurements

W, H = 720, 576
SUBJECT = SubjectMeasurements(0.38, 0.30, 0.27, 0.50)
ROOT_Z = 0.95  # the calibration root's height in this world (a standing adult's hip)
TR = 0.16  # torso radius of the drawn body (the search assumes 0.15; limbs as its own)


def ceiling_camera(centre: tuple[float, float, float] = (0.3, 0.4, 2.7),
                   target: tuple[float, float, float] = (3.0, 2.5, 0.9)) -> CameraModel:
    c = np.asarray(centre, dtype=np.float64)
    f = np.asarray(target) - c
    f /= np.linalg.norm(f)
    right = np.cross(f, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(f, right)
    r = np.stack([right, down, f])  # OpenCV camera: x right, y down, z forward
    k = np.array([[480.0, 0.0, W / 2], [0.0, 480.0, H / 2], [0.0, 0.0, 1.0]])
    return CameraModel(P=k @ np.column_stack([r, -r @ c]), method="test")


def pose(heading_deg: float = 215.0) -> np.ndarray:
    """Torso turned to ``heading_deg``; left arm raised forward 70 deg with the elbow bent,
    right arm out sideways 40 deg."""
    yaw = quat.from_rotvec(np.array([0.0, 0.0, np.radians(heading_deg)]))
    lua = quat.mul(yaw, quat.from_rotvec(np.array([0.0, -np.radians(70.0), 0.0])))
    lfa = quat.mul(yaw, quat.from_rotvec(np.array([0.0, -np.radians(110.0), 0.0])))
    rua = quat.mul(yaw, quat.from_rotvec(np.array([np.radians(40.0), 0.0, 0.0])))
    rfa = quat.mul(yaw, quat.from_rotvec(np.array([np.radians(50.0), 0.0, 0.0])))
    return np.stack([yaw, lua, lfa, rua, rfa])


def _capsule_points(a: np.ndarray, b: np.ndarray, r: float, rng: np.random.Generator,
                    n: int = 3000) -> np.ndarray:
    t = rng.uniform(0.0, 1.0, n)[:, None]
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return a + t * (b - a) + r * rng.uniform(0.0, 1.0, (n, 1)) ** (1 / 3) * d


def body_mask(camera: CameraModel, q: np.ndarray, roots: list[np.ndarray],
              seed: int = 0) -> np.ndarray:
    """The full body (head and legs included) as a filled foreground mask."""
    import cv2

    rng = np.random.default_rng(seed)
    sk = Skeleton(SUBJECT)
    mask = np.zeros((H, W), np.uint8)
    for root in roots:
        j = sk.forward(q, root)
        g = {n: j[i] for n, i in JOINT_INDEX.items()}
        up = (g["neck"] - g["root"]) / np.linalg.norm(g["neck"] - g["root"])
        parts = [(g["root"], g["neck"], TR), (g["neck"], g["neck"] + 0.22 * up, 0.1)]
        for side in ("left", "right"):
            parts += [(g["neck"], g[f"{side}_shoulder"], 0.065),
                      (g[f"{side}_shoulder"], g[f"{side}_elbow"], 0.055),
                      (g[f"{side}_elbow"], g[f"{side}_hand"], 0.045)]
            hip = g["root"] + (0.1 if side == "left" else -0.1) * np.cross(up, [1.0, 0, 0])
            parts.append((hip, hip - np.array([0.0, 0.0, ROOT_Z - 0.05]), 0.07))  # legs
        pts = np.concatenate([_capsule_points(a, b, r, rng) for a, b, r in parts])
        uv = np.round(camera.project(pts)).astype(int)
        ok = (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
        mask[uv[ok, 1], uv[ok, 0]] = 255
    return np.asarray(cv2.morphologyEx(mask, cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8)))


@pytest.fixture(scope="module")
def scene() -> tuple[CameraModel, Skeleton, np.ndarray, np.ndarray]:
    return ceiling_camera(), Skeleton(SUBJECT), pose(), np.array([3.1, 2.4, ROOT_Z])


def _along_across(cam: CameraModel, found: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """|error| along the viewing ray through the true root and across it (m)."""
    ray = truth - cam.centre
    ray /= np.linalg.norm(ray)
    e = found - truth
    along = float(e @ ray)
    return abs(along), float(np.linalg.norm(e - along * ray))


ROOT_ONLY = AutoStartParams(search_heading=False)


def test_root_found_on_a_synthetic_mask(scene) -> None:  # type: ignore[no-untyped-def]
    cam, sk, q, root = scene
    for true_root in (root, root + [0.5, -0.3, 0.0]):
        res = find_root(cam, sk, q, body_mask(cam, q, [true_root]), ROOT_Z, ROOT_ONLY)
        assert res.found and res.root is not None, res.reason
        along, across = _along_across(cam, res.root, true_root)
        # across the viewing ray the silhouette decides (a few cm); along it the height plane
        # does, and a few % of scale are hard to see: 0.19 and 0.41 m measured at ~3.9 m (the
        # module docstring)
        assert across < 0.08 and along < 0.5, (along, across)
        err = cam.project(sk.tracked(q, res.root)) - cam.project(sk.tracked(q, true_root))
        assert np.max(np.linalg.norm(err, axis=1)) < 12.0
        assert res.score > 0.6 and res.runner_up < 0.6 * res.score


@pytest.mark.parametrize("yaw_deg", [25.0, -30.0])
def test_body_heading_offset_found(scene, yaw_deg: float) -> None:  # type: ignore[no-untyped-def]
    """The IMU world turned against the camera's (an uncalibrated magnetometer): the body is
    drawn turned by yaw_deg, the search gets the IMU's unturned pose."""
    cam, sk, q, root = scene
    q_drawn = yawed(q, np.full(5, np.radians(yaw_deg)))
    res = find_root(cam, sk, q, body_mask(cam, q_drawn, [root]), ROOT_Z)
    assert res.root is not None and res.heading_rad is not None, res.reason
    assert abs(np.degrees(res.heading_rad[0]) - yaw_deg) < 10.0, res.as_dict()
    along, across = _along_across(cam, res.root, root)
    assert across < 0.08 and along < 0.5, (along, across)
    # the UKF's start: e0 holds the same yaws about the vertical
    assert res.e0 is not None and np.allclose(res.e0[:, 2], res.heading_rad)
    # shoulders and elbows land on the drawn ones (the hands depend on arm headings, which
    # are weakly seen when an arm points along the viewing ray)
    got = cam.project(sk.tracked(yawed(q, res.heading_rad), res.root))
    want = cam.project(sk.tracked(q_drawn, root))
    err = np.linalg.norm(got - want, axis=1)
    assert np.max(err[[0, 1, 3, 4]]) < 15.0, err


def test_seated_subject_found_below_the_standing_band(scene) -> None:  # type: ignore[no-untyped-def]
    cam, sk, q, root = scene
    seated = root - [0.0, 0.0, 0.42]
    res = find_root(cam, sk, q, body_mask(cam, q, [seated]), ROOT_Z, ROOT_ONLY)
    assert res.root is not None, res.reason
    along, across = _along_across(cam, res.root, seated)
    assert across < 0.08 and along < 0.5, (along, across, res.root - seated)
    assert res.root[2] < ROOT_Z - 0.2  # the seated band won


def test_refusals(scene) -> None:  # type: ignore[no-untyped-def]
    cam, sk, q, root = scene
    empty = find_root(cam, sk, q, np.zeros((H, W), np.uint8), ROOT_Z)
    assert not empty.found and "too little foreground" in empty.reason
    full = find_root(cam, sk, q, np.full((H, W), 255, np.uint8), ROOT_Z)
    assert not full.found and "too much foreground" in full.reason
    # scattered noise: foreground enough, but nothing shaped like this body in this pose
    rng = np.random.default_rng(3)
    noise = np.where(rng.uniform(size=(H // 8, W // 8)) < 0.06, 255, 0).astype(np.uint8)
    noise = np.kron(noise, np.ones((8, 8), np.uint8))
    res = find_root(cam, sk, q, noise, ROOT_Z)
    assert not res.found and "no person-shaped foreground" in res.reason, res
    # two people seen alike: the second one stands where the first would be if the camera
    # turned 25 deg about its vertical axis, and is turned as much (within the heading
    # search), so nothing tells which one wears the IMUs
    turn = np.radians(25.0)
    rz = np.array([[np.cos(turn), -np.sin(turn), 0.0], [np.sin(turn), np.cos(turn), 0.0],
                   [0.0, 0.0, 1.0]])
    other = cam.centre + rz @ (root - cam.centre)
    two = np.maximum(body_mask(cam, q, [root]),
                     body_mask(cam, yawed(q, np.full(5, turn)), [other], seed=1))
    amb = find_root(cam, sk, q, two, ROOT_Z)
    assert not amb.found and "ambiguous" in amb.reason, amb
    # each alone is found
    assert find_root(cam, sk, q, body_mask(cam, q, [root]), ROOT_Z).found


def test_bad_input_raises(scene) -> None:  # type: ignore[no-untyped-def]
    cam, sk, q, _ = scene
    with pytest.raises(AutoStartError, match="uint8"):
        find_root(cam, sk, q, np.zeros((H, W), np.float32), ROOT_Z)
    with pytest.raises(AutoStartError, match=r"\(5, 4\)"):
        find_root(cam, sk, q[:4], np.zeros((H, W), np.uint8), ROOT_Z)
    with pytest.raises(AutoStartError, match="ambiguity_ratio"):
        AutoStartParams(ambiguity_ratio=0.0)


def test_autostarter_waits_then_confirms(scene) -> None:  # type: ignore[no-untyped-def]
    cam, sk, q, root = scene
    mask = body_mask(cam, q, [root])
    st = AutoStarter(cam, sk, ROOT_Z, min_frames=4, every_frames=2, confirm=2)
    got = [st.offer(mask, q) for _ in range(6)]
    # tries at frames 4 and 6; the second one agrees with the first and is accepted
    assert got[:5] == [None] * 5 and got[5] is not None
    assert st.tries == 2 and st.frames == 6
    # an empty frame in between resets the confirmation
    st2 = AutoStarter(cam, sk, ROOT_Z, min_frames=1, every_frames=1, confirm=2,
                      accumulate_frames=1)
    assert st2.offer(mask, q) is None
    assert st2.offer(np.zeros_like(mask), q) is None
    assert st2.last is not None and "too little" in st2.last.reason
    assert st2.offer(mask, q) is None
    assert st2.offer(mask, q) is not None
