"""Re-finding a lost body from its silhouette (edge.fusion.silhouette.check_root): with a mask of
the body drawn at a known root (thick limbs and trunk, as the subject colour mask shows a
shirt), an estimate a body width off is moved back near the truth, one close to it is left
alone, and an empty mask changes nothing."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from edge.fusion import synthetic as syn
from edge.fusion.silhouette import SilhouetteError, SilhouetteParams, check_root
from edge.skeleton import JOINT_INDEX, Skeleton

W, H = 720, 576


def _drawn_body(camera, skeleton: Skeleton, q: np.ndarray, root: np.ndarray) -> np.ndarray:
    j = skeleton.forward(q, root)
    uv = camera.project(j)
    g = {n: uv[i] for n, i in JOINT_INDEX.items()}
    scale = float(camera.jacobian_scale(j[JOINT_INDEX["neck"]]))
    m = np.zeros((H, W), np.uint8)

    def line(a: str, b: str, r_m: float) -> None:
        pa, pb = np.round(g[a]).astype(int), np.round(g[b]).astype(int)
        cv2.line(m, (int(pa[0]), int(pa[1])), (int(pb[0]), int(pb[1])), 255,
                 max(2, int(2 * r_m * scale)))

    line("root", "neck", 0.16)
    for side in ("left", "right"):
        line("neck", f"{side}_shoulder", 0.07)
        line(f"{side}_shoulder", f"{side}_elbow", 0.06)
        line(f"{side}_elbow", f"{side}_hand", 0.05)
    return m


@pytest.fixture(scope="module")
def scene():
    m, cam, _, _, _ = syn.drifting_scene(30, seed=3)
    sk = Skeleton(syn.SUBJECT)
    k = 20
    return cam, sk, m.q[k], m.root[k]


def test_a_lost_estimate_is_moved_back(scene) -> None:
    cam, sk, q, root = scene
    mask = _drawn_body(cam, sk, q, root)
    off = root + np.array([0.6, -0.5, 0.0])
    dec = check_root(20, cam, sk, q, off, mask, float(root[2]), SilhouetteParams())
    assert dec.place, dec.reason
    assert dec.root is not None and dec.shift_widths > 1.0
    rows = [JOINT_INDEX[n] for n in ("left_shoulder", "right_shoulder", "left_hand")]
    err_px = np.linalg.norm(cam.project(sk.forward(q, dec.root)[rows])
                            - cam.project(sk.forward(q, root)[rows]), axis=1)
    assert float(np.max(err_px)) < 15.0


def test_a_close_estimate_is_left_alone(scene) -> None:
    cam, sk, q, root = scene
    mask = _drawn_body(cam, sk, q, root)
    dec = check_root(20, cam, sk, q, root + np.array([0.03, 0.02, 0.0]), mask, float(root[2]),
                     SilhouetteParams())
    assert not dec.place
    assert "agrees" in dec.reason


def test_nothing_to_see_changes_nothing(scene) -> None:
    cam, sk, q, root = scene
    dec = check_root(20, cam, sk, q, root + 1.0, np.zeros((H, W), np.uint8), float(root[2]),
                     SilhouetteParams())
    assert not dec.place and dec.root is None
    assert "too little foreground" in dec.reason


def test_bad_parameters_are_refused() -> None:
    with pytest.raises(SilhouetteError, match="every_frames"):
        SilhouetteParams(every_frames=0)
    with pytest.raises(SilhouetteError, match="root_sd_m"):
        SilhouetteParams(root_sd_m=0.0)
