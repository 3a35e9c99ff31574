import cv2
import numpy as np
import pytest

from edge.fusion import synthetic as syn
from edge.fusion.ground import GroundError, GroundParams, find_feet, standing_root_height_m

CAM = syn.ceiling_camera(3)
ROOT = np.array([0.2, -0.1, 1.0])
P0 = GroundParams(near_edge_m=0.0)


def _person(mask, root, fill=255):
    """A standing person's silhouette: trunk from the neck to the root, legs to the floor point
    under the root (a quad ending exactly on the floor point's image row)."""
    neck = root + [0.0, 0.0, 0.5]
    feet = np.array([root[0], root[1], 0.0])
    ppm = float(CAM.jacobian_scale(feet))
    un, ur, uf = CAM.project(np.stack([neck, root, feet]))
    cv2.line(mask, tuple(int(v) for v in un), tuple(int(v) for v in ur), fill,
             max(1, int(0.3 * ppm)))
    w = 0.12 * ppm
    quad = np.array([[ur[0] - w, ur[1]], [ur[0] + w, ur[1]], [uf[0] + w, uf[1]],
                     [uf[0] - w, uf[1]]])
    cv2.fillConvexPoly(mask, np.round(quad).astype(np.int32), fill)
    return uf, ppm


def test_finds_the_floor_point_under_the_root_from_a_wrong_prediction():
    mask = np.zeros((576, 720), np.uint8)
    uf, ppm = _person(mask, ROOT)
    # the prediction is 0.2 m off horizontally: the window still holds the feet
    cue = find_feet(mask, CAM, ROOT + [0.15, -0.13, 0.0], 0.0, root_sd_m=0.1, params=P0)
    assert cue.found, cue.reason
    assert abs(cue.uv[0] - uf[0]) < 0.06 * ppm
    assert abs(cue.uv[1] - uf[1]) < 0.06 * ppm
    assert cue.sd_px == pytest.approx(P0.sd_m * ppm, rel=0.05)  # the scale at the prediction
    # the near-edge offset moves the answer up by that many metres at the feet
    cue2 = find_feet(mask, CAM, ROOT, 0.0, params=GroundParams(near_edge_m=0.1))
    assert cue2.uv[1] == pytest.approx(find_feet(mask, CAM, ROOT, 0.0, params=P0).uv[1]
                                       - 0.1 * ppm, abs=1e-6)


def test_a_squat_leaves_the_feet_where_they_are():
    mask = np.zeros((576, 720), np.uint8)
    low = ROOT - [0.0, 0.0, 0.45]
    uf, ppm = _person(mask, low)
    cue = find_feet(mask, CAM, ROOT, 0.0, params=P0)  # predicted standing, the subject squats
    assert cue.found, cue.reason
    assert np.hypot(*(cue.uv - uf)) < 0.08 * ppm


def test_refuses_masks_that_do_not_show_the_feet():
    empty = np.zeros((576, 720), np.uint8)
    assert not find_feet(empty, CAM, ROOT, 0.0).found
    assert "too little" in find_feet(empty, CAM, ROOT, 0.0).reason
    lamp = np.full((576, 720), 255, np.uint8)  # a lamp switching: everything changed
    r = find_feet(lamp, CAM, ROOT, 0.0)
    assert not r.found and "too much" in r.reason
    # a subject who stood still: the legs are learnt into the background, only the arms move
    arms = np.zeros((576, 720), np.uint8)
    sh, hand = CAM.project(np.stack([ROOT + [0.0, 0.2, 0.45], ROOT + [0.1, 0.25, 0.1]]))
    cv2.line(arms, tuple(int(v) for v in sh), tuple(int(v) for v in hand), 255, 12)
    r = find_feet(arms, CAM, ROOT, 0.0)
    assert not r.found and "no foreground under" in r.reason
    # two people side by side: whose feet?
    two = np.zeros((576, 720), np.uint8)
    _person(two, ROOT)
    ray = ROOT - CAM.centre
    side = np.cross(ray, [0.0, 0.0, 1.0])
    side /= np.linalg.norm(side)
    _person(two, ROOT + 0.9 * side)
    r = find_feet(two, CAM, ROOT + 0.45 * side, 0.0, root_sd_m=0.4)
    assert not r.found and "two separate" in r.reason
    # someone walking in front of the subject (nearer the camera) hides the subject's feet:
    # hers are the lowest foreground under the body, far below the predicted feet
    front = np.zeros((576, 720), np.uint8)
    _person(front, ROOT)
    toward = CAM.centre - ROOT
    toward[2] = 0.0
    toward /= np.linalg.norm(toward)
    _person(front, ROOT + 0.9 * toward)
    r = find_feet(front, CAM, ROOT, 0.0)
    assert not r.found and "goes on below the window" in r.reason
    # within the window, but farther than max_offset_m from the predicted feet
    far = ROOT - 1.0 * toward
    front = np.zeros((576, 720), np.uint8)
    _person(front, far)
    uf, _ = _person(front, far + 1.4 * toward)
    assert uf[1] < 570
    r = find_feet(front, CAM, far, 0.0, params=GroundParams(below_m=1.0))
    assert not r.found and "far from the predicted feet" in r.reason
    assert find_feet(front, CAM, far, 0.0,
                     params=GroundParams(below_m=1.0, max_offset_m=None)).found
    # a large object (a trolley) fills the window under the body
    box = np.zeros((576, 720), np.uint8)
    uf = CAM.project(np.array([ROOT[0], ROOT[1], 0.0]))
    cv2.rectangle(box, (int(uf[0]) - 80, int(uf[1]) - 90), (int(uf[0]) + 80, int(uf[1]) + 80),
                  255, -1)
    r = find_feet(box, CAM, ROOT, 0.0)
    assert not r.found and "window under the body" in r.reason


def test_bad_input_is_refused_with_a_clear_error():
    with pytest.raises(GroundError, match="uint8"):
        find_feet(np.zeros((10, 10), np.float32), CAM, ROOT, 0.0)
    with pytest.raises(GroundError, match="3-vector"):
        find_feet(np.zeros((10, 10), np.uint8), CAM, ROOT[:2], 0.0)
    with pytest.raises(GroundError):
        GroundParams(scale=0)
    with pytest.raises(GroundError):
        GroundParams(min_foreground=0.5, max_foreground=0.2)


def test_standing_root_height_from_the_arms():
    # Winter: stature = (upper arm + forearm) / 0.332, hip 0.530 stature
    h = standing_root_height_m(syn.SUBJECT)
    assert h == pytest.approx(0.530 * (0.30 + 0.27) / 0.332, rel=1e-9)
    assert 0.8 < h < 1.0


def test_motion_mask_shows_what_moved_and_not_a_gain_change():
    from edge.fusion.ground import MotionMask

    mm = MotionMask(GroundParams(motion_gap=2))
    rng = np.random.default_rng(0)
    base = rng.integers(60, 200, (576, 720)).astype(np.uint8)
    base = cv2.GaussianBlur(base, (0, 0), 3)
    for k in range(3):
        img = (base.astype(np.float32) * (1.0 + 0.15 * k)).clip(0, 255).astype(np.uint8)
        if k == 2:
            cv2.rectangle(img, (300, 200), (340, 400), 255, -1)  # something moved in
        assert mm.mask() is None or k == 2
        mm.push(cv2.cvtColor(img, cv2.COLOR_GRAY2BGR))
    m = mm.mask()
    assert m is not None and m.shape == (576, 720) and m.dtype == np.uint8
    assert m[250:350, 305:335].mean() > 200  # the moved object
    # a 15% per frame gain change alone does not show (the frames are divided by their mean)
    outside = np.ones(m.shape, bool)
    outside[190:410, 290:350] = False
    assert (m[outside] > 0).mean() < 0.01
