"""FusionPipeline converts each frame to float grey and its foreground mask to an integral
image once for its six IVT/LSST trackers (instead of each tracker doing both itself):
bit-identical results."""

import numpy as np
import pytest

from edge import quat
from edge.fusion import synthetic as syn
from edge.pipeline import FusionPipeline, PipelineParams, boxes_from_points
from edge.skeleton import Skeleton
from edge.vision.base import MaskIntegral, VisionInputError, foreground_fraction


def test_shared_grey_frame_gives_identical_results() -> None:
    m = syn.motion(40, 25.0, seed=3, walk_mps=0.2)
    cam = syn.ceiling_camera(3)
    q = quat.mul(quat.from_axis_angle([0, 0, 1], np.radians([0.5, 10, -10, 10, -10])[None]
                                      * m.t_s[:, None]), m.q)
    joints = Skeleton(syn.SUBJECT).forward(m.q, m.root)
    uv = cam.project(joints[:, 2:])
    bg = syn.background(seed=1)
    rng = np.random.default_rng(0)
    frames = [syn.render(cam, joints[k], bg, rng) for k in range(len(uv))]
    runs = []
    for share in (True, False):
        pipe = FusionPipeline(syn.SUBJECT, PipelineParams(n_particles=60))
        assert pipe._share_grey  # the default LSST trackers share one conversion
        pipe._share_grey = share
        res = [pipe.start(frames[0], 0, q[0], boxes_from_points(uv[0], syn.SUBJECT))]
        res += [pipe.step(frames[k], int(k * 40e6), q[k]) for k in range(1, len(frames))]
        runs.append(res)
    for a, b in zip(*runs, strict=True):
        np.testing.assert_array_equal(a.fused_px, b.fused_px)
        np.testing.assert_array_equal(a.confidence, b.confidence)
    # a custom tracker factory gets the frame as given
    pipe = FusionPipeline(syn.SUBJECT, PipelineParams(n_particles=60),
                          tracker_factory=lambda joint, seed: None)
    assert not pipe._share_grey


def test_mask_integral_gives_the_fractions_of_the_mask() -> None:
    rng = np.random.default_rng(2)
    mask = ((rng.random((57, 71)) > 0.6) * 255).astype(np.uint8)
    boxes = np.column_stack([rng.uniform(-10, 70, 50), rng.uniform(-10, 60, 50),
                             rng.uniform(0, 30, 50), rng.uniform(0, 30, 50)])
    shared = MaskIntegral(mask)
    assert shared.shape == mask.shape and shared.ndim == 2
    np.testing.assert_array_equal(foreground_fraction(shared, boxes),
                                  foreground_fraction(mask, boxes))
    with pytest.raises(VisionInputError, match="HxW"):
        MaskIntegral(np.zeros((4, 4, 3), np.uint8))
