"""The paper's three gate conditions, each alone, with hand-computed inputs."""

import numpy as np
import pytest

from edge.fusion.gating import GateParams, chi_squared, evaluate
from edge.types import JOINTS

P = GateParams(appearance_threshold=0.5, position_threshold=10.0, distance_threshold=5.0,
               relative_to_body=False)
BASE = np.array([[100, 100], [90, 150], [85, 200], [160, 100], [170, 150], [175, 200]], float)


def _eval(new, app=None, imu_new=None, params=P, scale=1.0):
    imu_new = BASE if imu_new is None else imu_new
    app = np.zeros(6) if app is None else app
    return {g.joint: g for g in evaluate(params, new, BASE, BASE, imu_new, app, scale)}


def test_everything_still_accepts():
    assert all(g.accepted for g in _eval(BASE.copy()).values())


def test_condition_1_appearance():
    app = np.zeros(6)
    app[JOINTS.index("left_hand")] = 0.7
    g = _eval(BASE.copy(), app=app)
    assert not g["left_hand"].accepted and not g["left_hand"].appearance_ok
    assert g["left_hand"].position_ok and g["left_hand"].distance_ok
    assert sum(x.accepted for x in g.values()) == 5


def test_condition_2_is_about_magnitudes_of_motion():
    # the whole body translates by 20 px and the IMU says it moved 20 px: accepted (cond. 2),
    # and no separation changed (cond. 3)
    new = BASE + [20.0, 0.0]
    g = _eval(new, imu_new=BASE + [0.0, 20.0])
    assert all(x.position_ok for x in g.values())
    assert all(x.accepted for x in g.values())
    # the IMU says nothing moved: |20 - 0| >= 10 fails every part
    g = _eval(new)
    assert not any(x.position_ok for x in g.values())


def test_condition_3_mean_of_nonzero_distance_changes_of_incident_links():
    new = BASE.copy()
    i = JOINTS.index("right_hand")
    new[i] += [0.0, 8.0]  # the forearm grows by ~8 px; imu change 0 -> condition 2 ok (8 < 10)
    g = _eval(new)
    assert g["right_hand"].position_ok
    assert not g["right_hand"].distance_ok  # one incident link, |change| 8 >= 5
    grow = np.hypot(5.0, 58.0) - np.hypot(5.0, 50.0)  # the forearm's new minus old length
    assert g["right_hand"].distance_change == pytest.approx(grow)
    # the elbow has two incident links: forearm grows, upper arm 0 (zero is excluded)
    assert g["right_elbow"].distance_change == pytest.approx(grow)
    assert not g["right_elbow"].accepted
    # parts not touching the right forearm have no nonzero change: accepted
    assert g["left_hand"].accepted and g["left_shoulder"].accepted
    assert np.isnan(g["left_hand"].distance_change)


def test_relative_thresholds_scale_with_the_body_and_nan_fails():
    rel = GateParams(0.5, 0.1, 0.05, relative_to_body=True)
    new = BASE + [20.0, 0.0]
    g = _eval(new, params=rel, scale=100.0)  # 0.1 * 100 px = 10 px: fails
    assert not g["left_shoulder"].position_ok and g["left_shoulder"].position_threshold_px == 10
    g = _eval(new, params=rel, scale=300.0)  # 30 px: passes
    assert g["left_shoulder"].position_ok
    bad = BASE.copy()
    bad[0] = np.nan
    assert not _eval(bad)["left_shoulder"].accepted
    with pytest.raises(ValueError, match="position_threshold"):
        GateParams(position_threshold=0.0)


def test_chi_squared_is_paper_eq2_and_matches_opencv():
    import cv2

    rng = np.random.default_rng(0)
    a = rng.random(32).astype(np.float32)
    b = rng.random(32).astype(np.float32)
    a[3] = 0.0
    exp = sum((a[i] - b[i]) ** 2 / a[i] for i in range(32) if a[i] != 0)
    assert chi_squared(a, b) == pytest.approx(exp, rel=1e-5)
    assert chi_squared(a, b) == pytest.approx(cv2.compareHist(a, b, cv2.HISTCMP_CHISQR), rel=1e-4)
    assert chi_squared(a, a) == 0.0
