"""FusionPipeline converts each frame to float grey once for its six IVT/LSST trackers
(instead of each tracker converting the BGR frame itself): bit-identical results."""

import numpy as np

from edge import quat
from edge.fusion import synthetic as syn
from edge.pipeline import FusionPipeline, PipelineParams, boxes_from_points
from edge.skeleton import Skeleton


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
