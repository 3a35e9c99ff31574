"""The skin-colour hand cue (PipelineParams.skin) on the simulated rig's frames: it finds the
hands near the projected hand centre, the pipeline fuses it on most frames and the fused hands
come out closer to the truth than with the hand trackers' answers; a grey camera or a first
frame without skin in a hand's box switches it off with a message."""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
import pytest

from edge.fusion import evaluate as ev
from edge.fusion.ground import stature_m
from edge.pipeline import FusionPipeline, PipelineParams, boxes_from_points
from edge.types import JOINTS
from edge.vision.skin import HAND_FRACTION_OF_STATURE, SkinParams, find_hands

SCENARIO = Path(__file__).resolve().parents[2] / "drivers/sim/scenarios/short_test.toml"
N = 100
HANDS = (JOINTS.index("left_hand"), JOINTS.index("right_hand"))


@pytest.fixture(scope="module")
def rig_inputs():
    from drivers.sim.rig import Rig

    rig = Rig.from_scenario(SCENARIO)
    inp = ev.scenario_inputs(rig, N)
    return rig, inp, list(ev.rig_frames(rig, inp["q"], inp["n"]))


def test_the_blob_is_the_projected_hand_centre(rig_inputs) -> None:
    rig, inp, frames = rig_inputs
    hand_m = HAND_FRACTION_OF_STATURE * stature_m(rig.subject)
    rng = np.random.default_rng(3)
    err = {0: [], 1: []}
    found = {0: 0, 1: 0}
    n = 0
    for k, _t, image, _q in frames[::2]:
        t3 = inp["truth_3d"][k]  # MODEL_JOINTS: root, neck, LS, LE, LH, RS, RE, RH
        centres = []
        for er, wr in ((3, 4), (6, 7)):
            d = t3[wr] - t3[er]
            centres.append(rig.camera.project(t3[wr] + 0.5 * hand_m * d / np.linalg.norm(d))[0][0])
        centres = np.array(centres)
        pred = centres + rng.normal(0.0, 8.0, centres.shape)  # a prediction ~10 px off
        # the centroid's accuracy: the refusals of far and small blobs are off here (their
        # own test is in tests/unit/test_skin.py; the pipeline test below runs the defaults)
        cues = find_hands(image, pred, np.array([30.0, 30.0]), np.array([400.0, 400.0]), None,
                          SkinParams(max_distance_px=None, min_area_hands=0.0))
        n += 1
        for h in (0, 1):
            if cues[h].uv is not None:
                found[h] += 1
                err[h].append(float(np.linalg.norm(cues[h].uv - centres[h])))
    for h in (0, 1):
        assert found[h] >= 0.7 * n, (h, found[h], n)
        # measured 3-4 px (left) and 6-7 px (right: motion blur) median
        assert np.median(err[h]) < 8.0, (h, np.median(err[h]))


def _run(run_rig_pipeline, frames, truth, subject, skin: SkinParams | None):
    pipe, results, fused, cal = run_rig_pipeline(frames, truth, subject, PipelineParams(skin=skin))
    measured = 0
    for res in results:
        # FrameResult says which hands the skin measured; each was fused or refused by the
        # innovation check
        assert set(res.skin_measured) <= {"left_hand", "right_hand"}
        assert all(j in res.used or j in res.innovation_rejected for j in res.skin_measured)
        measured += len(res.skin_measured)
    assert measured == int(pipe.skin_used.sum())
    return pipe, fused, cal


def test_fused_hands_are_nearer_the_truth_with_the_cue(rig_inputs, run_rig_pipeline) -> None:
    rig, inp, frames = rig_inputs
    truth = inp["truth_px"][:N]
    off_pipe, off, cal = _run(run_rig_pipeline, frames, truth, rig.subject, None)
    on_pipe, on, cal_on = _run(run_rig_pipeline, frames, truth, rig.subject, SkinParams())
    assert np.array_equal(cal, cal_on)  # the calibration window does not use the cue
    assert not off_pipe.skin_hands.any() and off_pipe.skin_used.sum() == 0
    assert on_pipe.skin_hands.all()
    fused_frames = int(cal.sum()) - 1
    assert np.all(on_pipe.skin_used >= 0.6 * fused_frames), (on_pipe.skin_used, fused_frames)
    e_off = np.linalg.norm(off[cal] - truth[cal], axis=-1)[:, HANDS].mean(0)
    e_on = np.linalg.norm(on[cal] - truth[cal], axis=-1)[:, HANDS].mean(0)
    # measured (tracker seed 0): left 14.5 -> 8.1 px, right 14.4 -> 5.4 px
    assert np.all(e_on < 0.8 * e_off), (e_on, e_off)


def test_grey_frames_switch_the_cue_off_and_say_so(rig_inputs, caplog) -> None:
    rig, inp, frames = rig_inputs
    _k, t_ns, image, q = frames[0]
    pipe = FusionPipeline(rig.subject, PipelineParams(skin=SkinParams()), with_imu_only=False)
    grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    with caplog.at_level(logging.WARNING, logger="edge.pipeline"):
        pipe.start(grey, t_ns, q, boxes_from_points(inp["truth_px"][0], rig.subject, 0.2))
    assert not pipe.skin_hands.any()
    assert "no colour" in caplog.text


def _start_painted(rig_inputs, caplog, joint: str, bgr: tuple[int, int, int]):
    """A pipeline started on the first frame with ``joint``'s box painted ``bgr``."""
    rig, inp, frames = rig_inputs
    _k, t_ns, image, q = frames[0]
    boxes = boxes_from_points(inp["truth_px"][0], rig.subject, 0.2)
    x, y, w, h = (int(round(v)) for v in boxes[joint])
    painted = image.copy()
    painted[max(0, y):y + h, max(0, x):x + w] = bgr
    pipe = FusionPipeline(rig.subject, PipelineParams(skin=SkinParams()), with_imu_only=False)
    with caplog.at_level(logging.WARNING, logger="edge.pipeline"):
        pipe.start(painted, t_ns, q, boxes)
    return pipe


def test_a_hand_without_skin_in_its_box_is_not_measured(rig_inputs, caplog) -> None:
    pipe = _start_painted(rig_inputs, caplog, "right_hand", (40, 40, 40))  # a dark glove
    assert pipe.skin_hands.tolist() == [True, False]
    assert "right hand" in caplog.text


def test_a_skin_coloured_sleeve_switches_its_hand_off(rig_inputs, caplog) -> None:
    # the rig's skin colour over the left elbow's box (a bare forearm, a beige sleeve)
    pipe = _start_painted(rig_inputs, caplog, "left_elbow", (120, 150, 200))
    assert pipe.skin_hands.tolist() == [False, True]
    assert "left elbow" in caplog.text and "sleeves" in caplog.text
