"""The pipeline's later camera re-solve (PipelineParams.resolve) end to end on a synthetic body:
a nearly static calibration window, then lively motion; trackers that find their parts with
2 px of noise."""

import numpy as np
import pytest

from edge.camera_model import DltParams
from edge.fusion import synthetic as syn
from edge.fusion.recalib import ResolveParams
from edge.pipeline import FusionPipeline, PipelineParams, boxes_from_points
from edge.skeleton import Skeleton
from edge.types import JOINTS


class _NoisyTruthTracker:
    def __init__(self, joint, truth, seed):
        self.i = JOINTS.index(joint)
        self.truth = truth
        self.k = 0
        self.rng = np.random.default_rng(seed)
        self.appearance = np.full((32, 32), 0.5, np.float32)

    def init(self, image, box):
        pass

    def track(self, image, prior=None, mask=None):
        from edge.vision.base import TrackResult, histogram

        c = self.truth[self.k, self.i] + self.rng.normal(0.0, 2.0, 2)
        return TrackResult(box=(c[0] - 10, c[1] - 10, 20, 20), center=(float(c[0]), float(c[1])),
                           confidence=0.9, template=self.appearance,
                           histogram=histogram(self.appearance))

    def learn(self, image, result):
        pass

    def relocate(self, box):
        pass


def _run(resolve):
    seed = 0
    cam = syn.ceiling_camera(seed)
    sk = Skeleton(syn.SUBJECT)
    ms = syn.motion(30, 25.0, seed=seed, walk_mps=0.0, amplitude=0.12)
    ml = syn.motion(200, 25.0, seed=seed + 50, walk_mps=0.4, amplitude=1.0)
    q = np.concatenate([ms.q, ml.q])
    root = np.concatenate([ms.root, ml.root + ms.root[-1] - ml.root[0]])
    uv = cam.project(sk.forward(q, root)[:, 2:])
    trackers = {}

    def factory(joint, s):
        trackers[joint] = _NoisyTruthTracker(joint, uv, s)
        return trackers[joint]

    params = PipelineParams(dlt=DltParams(min_spread=0.05), resolve=resolve)
    pipe = FusionPipeline(syn.SUBJECT, params, tracker_factory=factory)
    img = np.zeros((576, 720, 3), np.uint8)
    pipe.start(img, 0, q[0], boxes_from_points(uv[0], syn.SUBJECT))
    out = []
    cams = []
    for k in range(1, len(q)):
        for tr in trackers.values():
            tr.k = k
        out.append(pipe.step(img, int(k * 40e6), q[k]))
        cams.append(pipe.camera)
    return pipe, out, cams, uv, cam, root


@pytest.fixture(scope="module")
def runs():
    from edge.pipeline import single_thread_blas

    single_thread_blas()
    # adopt_ratio 1: any held-out improvement is adopted (this tests the pipeline's switch;
    # the criterion and its margin are tested in tests/unit/test_recalib.py)
    rp = ResolveParams(after_frames=150, lag_frames=10, adopt_ratio=1.0)
    return _run(None), _run(rp)


def test_resolve_adopts_a_better_camera_without_a_jump(runs):
    (p0, out0, cams0, uv, cam, root), (p1, out1, cams1, _, _, _) = runs
    assert p0.resolve_log == []
    assert len(p1.resolve_log) == 1
    entry = p1.resolve_log[0]
    assert entry["adopted"], entry["reason"]
    k = int(entry["frame"])  # the frame the new camera was adopted on
    assert cams1[k - 2] is cams0[k - 2] or np.allclose(cams1[k - 2].P, cams0[k - 2].P)
    assert cams1[k - 1] is not cams1[k - 2]  # out/cams index i is frame i + 1
    assert p1.camera is not None and p0.camera is not None

    def centre_err(c):
        return float(np.linalg.norm(c.centre - (cam.centre - root[0])))

    assert centre_err(p1.camera) < 0.5 * centre_err(p0.camera)
    # the root is re-placed so that the fused pose projects where it did: no jump in the output
    step = np.linalg.norm(out1[k - 1].fused_px - out1[k - 2].fused_px, axis=1)
    assert float(np.median(step)) < 8.0
    # IMU-only follows the same camera (the comparison still isolates the vision correction)
    assert p1._imu_only is not None and p1._imu_only.camera is p1.camera
    # after the switch the fused pose is at least as good as without it
    e0 = np.mean([np.linalg.norm(r.fused_px - uv[i + 1], axis=1).mean()
                  for i, r in enumerate(out0) if i + 1 > k + 5])
    e1 = np.mean([np.linalg.norm(r.fused_px - uv[i + 1], axis=1).mean()
                  for i, r in enumerate(out1) if i + 1 > k + 5])
    assert e1 <= e0 + 0.5
