"""The fusion loop's drift correction (PipelineParams.drift): a part whose patch no longer
looks like its first template (its blocks shuffled: nearly the same histogram, so the gate's
appearance test passes it) keeps its old appearance, while the agreeing parts learn; the
trackers are checked on every frame; off, the scrambled part would have been learnt."""

import numpy as np
import pytest

from edge.fusion import synthetic as syn
from edge.pipeline import FusionPipeline, PipelineParams, boxes_from_points
from edge.skeleton import Skeleton
from edge.types import JOINTS
from edge.vision import DriftParams


def _frames():
    m = syn.motion(3, 25.0, seed=3, walk_mps=0.0)
    cam = syn.ceiling_camera(3)
    joints = Skeleton(syn.SUBJECT).forward(m.q, m.root)
    uv = cam.project(joints[:, 2:])
    bg = syn.background(seed=1)
    rng = np.random.default_rng(0)
    f0 = syn.render(cam, joints[0], bg, rng)
    return f0, m.q, uv


@pytest.mark.parametrize("drift", [None, DriftParams(), DriftParams(in_calibration=False),
                                   DriftParams(hold_on_disagree=False)])
def test_a_disagreeing_part_keeps_its_old_appearance(drift):
    f0, q, uv = _frames()
    boxes = boxes_from_points(uv[0], syn.SUBJECT)
    hand = JOINTS.index("left_hand")
    # the hand's patch cut into 8 px blocks and shuffled: nearly the same grey-level histogram
    # (the gate's appearance test passes it), but no longer the first template
    f1 = f0.copy()
    x, y, w, _ = (int(round(v)) for v in boxes["left_hand"])
    b = 8
    n = (w + 8) // b
    p = f1[y - 4:y - 4 + n * b, x - 4:x - 4 + n * b].copy()
    blocks = p.reshape(n, b, n, b, 3).transpose(0, 2, 1, 3, 4).reshape(n * n, b, b, 3)
    blocks = np.random.default_rng(1).permutation(blocks)
    f1[y - 4:y - 4 + n * b, x - 4:x - 4 + n * b] = blocks.reshape(n, n, b, b, 3).transpose(
        0, 2, 1, 3, 4).reshape(n * b, n * b, 3)
    pipe = FusionPipeline(syn.SUBJECT, PipelineParams(n_particles=60, calib_guide=None,
                                                      drift=drift))
    pipe.start(f0, 0, q[0], boxes)
    res = pipe.step(f1, int(40e6), q[0])
    learnt = np.array([len(pipe._trackers[j]._batch) for j in JOINTS])
    accepted = np.array([g.accepted for g in res.gates])
    assert accepted[hand]  # the gate alone passes the scrambled hand (same histogram)
    if drift is None or not drift.in_calibration:
        # off, or not while calibrating (this frame is in the calibration window)
        assert learnt[hand] == 1
        assert pipe.drift_checked.sum() == 0
    elif not drift.hold_on_disagree:
        # checked and refused, but learnt anyway
        assert learnt[hand] == 1 and pipe.drift_agreed[hand] == 0
        assert np.all(pipe.drift_checked == 1)
    else:
        assert learnt[hand] == 0
        others = [i for i in range(len(JOINTS)) if i != hand and accepted[i]]
        assert others and all(learnt[i] == 1 for i in others)
        assert np.all(pipe.drift_checked == 1)
        assert pipe.drift_agreed[hand] == 0 and pipe.drift_agreed.sum() >= len(others)
