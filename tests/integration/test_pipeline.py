"""The per-frame loop end to end on a synthetic rendered body with drifting IMUs.

The frames are drawn by edge.fusion.synthetic (limbs and joint blobs over a textured background,
a known ceiling camera); the IMU orientations drift in heading by a few degrees per second.
The pipeline must calibrate its own camera by the free-root DLT, then track, gate and fuse.
"""

import numpy as np
import pytest

from edge import quat
from edge.fusion import synthetic as syn
from edge.pipeline import FusionPipeline, PipelineError, PipelineParams, boxes_from_points
from edge.types import JOINTS


def _scene(n=90, seed=3):
    return syn.drifting_scene(n, seed)


def _fuse_scene(seed=3):
    """The default pipeline over a rendered drifting scene: (pipeline, results, truth px, q)."""
    m, cam, q_imu, J, uv = _scene(seed=seed)
    rng = np.random.default_rng(0)
    bg = syn.background(seed=1)
    pipe = FusionPipeline(syn.SUBJECT, PipelineParams(n_particles=100))
    res = [pipe.start(syn.render(cam, J[0], bg, rng), 0, q_imu[0],
                      boxes_from_points(uv[0], syn.SUBJECT))]
    for k in range(1, len(uv)):
        res.append(pipe.step(syn.render(cam, J[k], bg, rng), int(k * 40e6), q_imu[k]))
    return pipe, res, uv, q_imu


@pytest.fixture(scope="module")
def run():
    return _fuse_scene()


def test_calibrates_and_records_every_gate_decision(run):
    pipe, res, uv, _ = run
    assert pipe.calibrated
    info = pipe.calibration_info
    assert info["status"] == "calibrated" and info["rms_px"] < 5.0
    first = next(i for i, r in enumerate(res) if r.calibrated)
    assert first <= 40
    for r in res[1:]:
        assert [g.joint for g in r.gates] == list(JOINTS)
        for g in r.gates:
            assert g.accepted == (g.appearance_ok and g.position_ok and g.distance_ok)
    fused = [r for r in res if r.calibrated]
    assert all(r.fused_3d is not None and r.fused_3d.shape == (8, 3) for r in fused)
    assert all(r.predicted_px is not None for r in fused)
    assert sum(len(r.used) for r in fused) > 0


@pytest.fixture(scope="module")
def scenes():
    """Eight drifting scenes (seeds 3-10), last 30 frames: per scene the mean error (px) of
    the fused, IMU-only and tracked joints, (8, 6) each."""
    out = {"fused_px": [], "imu_only_px": [], "tracked_px": []}
    for seed in range(3, 11):
        _, res, uv, _ = _fuse_scene(seed)
        for attr, v in out.items():
            v.append(np.mean([np.linalg.norm(getattr(r, attr) - uv[r.seq], axis=1)
                              for r in res[-30:]], 0))
    return {k: np.array(v) for k, v in out.items()}


def test_fused_joints_beat_the_drifting_imu_and_the_trackers(scenes):
    # One 90-frame scene is one sample of a chaotic loop (a tracker locking on another blob
    # moves it by several px), so the claim is over eight: on shoulders and elbows, where the
    # trackers mostly hold here, the fused joints are nearer the truth than the drifting IMU's
    # projection on at least five of them and on the median scene. Measured (session 8, fused /
    # IMU-only per scene): learning every accepted answer after calibration (the paper's)
    # 7.9/8.0 2.5/6.4 6.0/5.8 7.4/7.1 33.3/30.5 11.4/13.1 7.9/8.3 29.6/26.5 (below on 4 of 8,
    # median ratio 1.01: seed 3, this test's only scene before, passed by 0.1 px); one in ten
    # (the default) 13.6/13.3 3.5/5.2 3.3/4.0 3.8/5.8 13.0/13.6 9.4/9.2 7.6/8.1 27.3/23.4 (5 of
    # 8, median ratio 0.95); none 14.2/12.9 3.4/4.9 15.4/15.5 6.4/9.3 37.3/36.5 6.6/7.6 2.9/4.6
    # 23.1/24.1 (6 of 8, median ratio 0.92).
    upper = [0, 1, 3, 4]
    fused = scenes["fused_px"][:, upper].mean(1)
    imu = scenes["imu_only_px"][:, upper].mean(1)
    ratio = fused / imu
    assert (fused < imu).sum() >= 5, (fused.round(1), imu.round(1))
    assert float(np.median(ratio)) < 1.0, ratio.round(2)
    # the hands' trackers lose their blobs in these scenes; the fused pose must not follow them
    assert scenes["fused_px"].mean() < scenes["tracked_px"].mean()


def test_errors_out_of_order():
    pipe = FusionPipeline(syn.SUBJECT)
    img = np.zeros((576, 720, 3), np.uint8)
    with pytest.raises(PipelineError, match="before start"):
        pipe.step(img, 0, np.tile(quat.IDENTITY, (5, 1)))
    with pytest.raises(PipelineError, match="first-frame boxes"):
        pipe.start(img, 0, np.tile(quat.IDENTITY, (5, 1)))


def _factory(cls, uv, trackers):
    """A tracker_factory making ``cls(joint, uv)`` trackers, kept in ``trackers`` by joint."""
    def factory(joint, seed):
        trackers[joint] = cls(joint, uv)
        return trackers[joint]
    return factory


class _TruthTracker:
    """Lost (150 px off) for the first ``lost_frames`` frames, then finds its part exactly
    wherever it was put."""

    lost_frames = 5

    def __init__(self, joint, truth):
        self.i = JOINTS.index(joint)
        self.truth = truth  # (F, 6, 2), indexed by the frame counter set by the test
        self.k = 0
        self.relocations = 0
        self.appearance = np.full((32, 32), 0.5, np.float32)

    def init(self, image, box):
        pass

    def track(self, image, prior=None, mask=None):
        from edge.vision.base import TrackResult, histogram

        c = self.truth[self.k, self.i] + (150.0 if self.k < self.lost_frames else 0.0)
        return TrackResult(box=(c[0] - 10, c[1] - 10, 20, 20), center=(float(c[0]), float(c[1])),
                           confidence=0.9, template=self.appearance,
                           histogram=histogram(self.appearance))

    def learn(self, image, result):
        pass

    def relocate(self, box):
        self.relocations += 1


@pytest.mark.parametrize(("after", "lockout"), [(0, None), (5, None), (0, 10)])
def test_the_gate_does_not_lock_itself_out_behind_a_wrong_fused_pose(after, lockout):
    # a known camera but a root 0.4 m off: the fused pose is far from every part, and the
    # trackers are lost for the first frames (rejected). A tracker moved to that fused pose at once
    # (after=0) then jumps back to its part, which condition 2 reads as a jump the IMU did not
    # make: rejected, moved back, for ever. Left to track from its own position (after=5) its
    # motion matches the IMU's from the next frame on and it is accepted. (0 is the default: on
    # the rig, trackers kept after rejection drifted more than this lock-out cost.) With the
    # lock-out breaker (lockout=10; off by default) the gate judges the trackers by their own
    # motion once after 10 frames with fewer than two parts used, and the filter follows.
    m, cam, q, J, uv = _scene(n=40, seed=4)
    trackers = {}
    factory = _factory(_TruthTracker, uv, trackers)

    side = np.cross(m.root[0] - cam.centre, [0.0, 0.0, 1.0])
    root0 = m.root[0] + 0.4 * side / np.linalg.norm(side)
    pipe = FusionPipeline(syn.SUBJECT, PipelineParams(relocate_after_frames=after,
                                                      lockout_frames=lockout),
                          camera=cam, tracker_factory=factory)
    img = np.zeros((576, 720, 3), np.uint8)
    pipe.start(img, 0, m.q[0], boxes_from_points(uv[0], syn.SUBJECT), root=root0)
    used = []
    for k in range(1, 40):
        for tr in trackers.values():
            tr.k = k
        r = pipe.step(img, int(k * 40e6), m.q[k])
        used.append(len(r.used))
    err = np.linalg.norm(r.fused_px - uv[39], axis=1).mean()
    if after == 0 and lockout is None:
        assert sum(used[-20:]) == 0 and err > 30.0
    else:
        assert sum(used[-20:]) >= 100 and err < 5.0
    assert pipe.lockout_breaks == (0 if lockout is None else 1)


class _DriftTracker(_TruthTracker):
    """On its part, except the right elbow's, which slides off by 4 px a frame from frame 10
    (held by the background) until it is moved, and then slides again from where it was put."""

    def __init__(self, joint, truth):
        super().__init__(joint, truth)
        self.off = np.zeros(2)
        self.drifts = joint == "right_elbow"

    def track(self, image, prior=None, mask=None):
        from edge.vision.base import TrackResult, histogram

        if self.drifts and self.k >= 10:
            self.off = self.off + [4.0, 0.0]
        c = self.truth[self.k, self.i] + self.off
        return TrackResult(box=(c[0] - 10, c[1] - 10, 20, 20), center=(float(c[0]), float(c[1])),
                           confidence=0.9, template=self.appearance,
                           histogram=histogram(self.appearance))

    def relocate(self, box):
        super().relocate(box)
        self.off = np.array([box[0] + box[2] / 2, box[1] + box[3] / 2]) - self.truth[self.k, self.i]


@pytest.mark.parametrize("guide", [True, False])
def test_calibration_guide_keeps_a_drifting_tracker_out_of_the_camera(guide):
    # without the guide the drifting elbow's points go into the camera's calibration until the
    # gate's link condition rejects them (~33 px); with it the part is caught at 12-17 px, left
    # out and moved back onto its prediction
    m, cam, q, J, uv = _scene(n=45, seed=4)
    trackers = {}
    factory = _factory(_DriftTracker, uv, trackers)

    params = PipelineParams() if guide else PipelineParams(calib_guide=None)
    pipe = FusionPipeline(syn.SUBJECT, params, tracker_factory=factory, with_imu_only=False)
    img = np.zeros((576, 720, 3), np.uint8)
    pipe.start(img, 0, m.q[0], boxes_from_points(uv[0], syn.SUBJECT))
    for k in range(1, 45):
        for tr in trackers.values():
            tr.k = k
        pipe.step(img, int(k * 40e6), m.q[k])
        if pipe.calibrated:
            break
    assert pipe.calibrated
    X, x, f, _, _ = pipe._acc.points()
    # each accumulated pixel's distance from the nearest true joint of its frame
    near = np.min(np.linalg.norm(x[:, None, :] - uv[f], axis=-1), axis=1)
    flagged = pipe.guide_drifted
    if guide:
        assert float(near.max()) < 20.0
        assert flagged[JOINTS.index("right_elbow")] > 0
        assert flagged.sum() == flagged[JOINTS.index("right_elbow")]  # no other part
        assert trackers["right_elbow"].relocations > 0
    else:
        assert int((near > 20.0).sum()) >= 5
        assert flagged.sum() == 0


def test_a_known_camera_start_seeds_the_slow_heading_offsets_torso_included():
    # the automatic start's heading offsets (torso and arms) are persistent ones: with the
    # two-timescale error model they seed the slow offsets (which do not revert) and the torso
    # learns too, against a known camera; without it they start the fast error as before
    from edge.fusion.ukf import UkfParams

    m, cam, q_imu, J, uv = _scene(n=3)
    img = syn.render(cam, J[0], syn.background(seed=1), np.random.default_rng(0))
    e0 = np.zeros((5, 3))
    e0[:, 2] = np.radians([20.0, -30.0, 10.0, 15.0, -5.0])
    slow = PipelineParams(n_particles=20, ukf=UkfParams(heading_learn_tau_s=2.0))
    pipe = FusionPipeline(syn.SUBJECT, slow, camera=cam)
    pipe.start(img, 0, q_imu[0], root=m.root[0], e0=e0)
    assert pipe.ukf is not None
    np.testing.assert_allclose(pipe.ukf.heading_offsets(), e0[:, 2], atol=1e-12)
    assert np.allclose(pipe.ukf.error_rotations(), 0.0)
    assert pipe.ukf.params.heading_learn_torso is True
    old = FusionPipeline(syn.SUBJECT, PipelineParams(
        n_particles=20, ukf=UkfParams(heading_learn_tau_s=None)), camera=cam)
    old.start(img, 0, q_imu[0], root=m.root[0], e0=e0)
    assert old.ukf is not None
    np.testing.assert_allclose(old.ukf.error_rotations(), e0, atol=1e-12)
    assert not np.any(old.ukf.heading_offsets())
    # the same orientation either way
    np.testing.assert_allclose(np.abs(np.sum(pipe.ukf.orientations() * old.ukf.orientations(),
                                             axis=-1)), 1.0, atol=1e-9)


def test_a_background_camera_solve_lets_the_loop_go_on_and_is_taken_when_ready():
    # live, the first solve runs beside the loop (PipelineParams.solve_lag_frames): frames keep
    # coming back (calibrating) while it runs, the camera is taken on the first frame after it
    # is ready (at the latest lag frames after it started) and the filter starts at that
    # frame's root
    import threading

    from edge.camera_model import DltAccumulator

    m, cam, q_imu, J, uv = _scene()
    bg = syn.background(seed=1)
    release = threading.Event()
    finished = threading.Event()
    started: list[int] = []

    def slow_solver(acc):
        started.append(acc.n_frames)
        assert release.wait(60.0), "the test never released the solve"
        try:
            return DltAccumulator.solve(acc)
        finally:
            finished.set()

    hold = 6  # frames the loop runs on while the solve is held

    def run(lag, solver=None, hook=None):
        rng = np.random.default_rng(0)
        pipe = FusionPipeline(syn.SUBJECT, PipelineParams(n_particles=60, solve_lag_frames=lag),
                              solver=solver)
        res = [pipe.start(syn.render(cam, J[0], bg, rng), 0, q_imu[0],
                          boxes_from_points(uv[0], syn.SUBJECT))]
        for k in range(1, len(uv)):
            if hook is not None:
                hook(pipe, k)
            res.append(pipe.step(syn.render(cam, J[k], bg, rng), int(k * 40e6), q_imu[k]))
        return pipe, res

    seen: dict[str, int] = {}

    def hook(pipe, k):
        p = pipe._pending_solve
        if p is not None:
            seen.setdefault("start", k - 1)
            if k == seen["start"] + 1 + hold:
                # the loop got here while the solve was held: it does not wait on it. Let the
                # solve finish before this frame, so that this frame takes it
                release.set()
                assert finished.wait(60.0)

    sync, rs = run(0)
    bgp, rb = run(200, slow_solver, hook)
    k_sync = next(i for i, r in enumerate(rs) if r.calibrated)
    k_bg = next(i for i, r in enumerate(rb) if r.calibrated)
    assert len(started) == 1 and release.is_set()
    assert seen["start"] == k_sync - 1  # the solve was due on the same frame
    assert bgp.calibration_info["status"] == "calibrated"
    # taken on the first frame after it was ready, not at the 200-frame cap
    assert bgp.calibration_info["at_frame"] == seen["start"] + 1 + hold == k_bg - 1
    # the same camera from the same frames; the fused joints as good once both run
    np.testing.assert_allclose(bgp.camera.P / np.linalg.norm(bgp.camera.P),
                               sync.camera.P / np.linalg.norm(sync.camera.P), atol=1e-9)
    err_s = np.mean([np.linalg.norm(r.fused_px - uv[i], axis=1).mean()
                     for i, r in enumerate(rs) if i > k_bg])
    err_b = np.mean([np.linalg.norm(r.fused_px - uv[i], axis=1).mean()
                     for i, r in enumerate(rb) if i > k_bg])
    assert err_b < max(2.0 * err_s, 8.0), (err_b, err_s)
    # a solve slower than its cap is waited for on the cap's frame
    release.clear()
    finished.clear()
    started.clear()
    seen.clear()

    def never_released(pipe, k):
        p = pipe._pending_solve
        if p is not None:
            seen.setdefault("start", k - 1)
            if k == seen["start"] + 3:  # the cap's frame: release it from another thread
                threading.Timer(0.2, release.set).start()

    capped, rc = run(3, slow_solver, never_released)
    assert capped.calibration_info["at_frame"] == seen["start"] + 3
    with pytest.raises(ValueError, match="solve_lag_frames"):
        PipelineParams(solve_lag_frames=-1)


class _CountingTracker(_TruthTracker):
    """On its part from the first frame; counts the answers it was asked to learn."""

    lost_frames = 0

    def __init__(self, joint, truth):
        super().__init__(joint, truth)
        self.learnt: list[int] = []

    def learn(self, image, result):
        self.learnt.append(self.k)


@pytest.mark.parametrize("every", [1, 3, 0])
def test_appearance_learns_every_answer_while_calibrating_and_one_in_n_after(every):
    # while calibrating every accepted answer is learnt; once the UKF runs, one in
    # learn_after_calibration (1: every one, the paper's; 10 the default; 0: none), and the
    # measurements are used either way
    m, cam, q, J, uv = _scene(n=60, seed=4)
    trackers = {}
    factory = _factory(_CountingTracker, uv, trackers)

    pipe = FusionPipeline(syn.SUBJECT, PipelineParams(learn_after_calibration=every),
                          tracker_factory=factory, with_imu_only=False)
    img = np.zeros((576, 720, 3), np.uint8)
    pipe.start(img, 0, m.q[0], boxes_from_points(uv[0], syn.SUBJECT))
    first, used = None, {j: 0 for j in JOINTS}
    for k in range(1, 60):
        for tr in trackers.values():
            tr.k = k
        r = pipe.step(img, int(k * 40e6), m.q[k])
        if r.calibrated and first is None:
            first = k
        if first is not None and k > first:
            for j in r.used:
                used[j] += 1
    assert first is not None and first < 45
    for j, tr in trackers.items():
        before = [k for k in tr.learnt if k <= first]
        after = [k for k in tr.learnt if k > first]
        assert len(before) >= 20, (j, before)  # calibrating: learnt on (nearly) every frame
        assert used[j] >= 10  # fused from after calibration on, learnt or not
        if every == 0:
            assert after == []
        else:
            assert abs(len(after) - used[j] / every) <= 1.0, (j, len(after), used[j])
    with pytest.raises(ValueError, match="learn_after_calibration"):
        PipelineParams(learn_after_calibration=-1)


def test_structure_shaped_noise_reaches_both_filters_and_weights_down_a_flat_part(monkeypatch):
    # PipelineParams.structure: every used part's variance is shaped by its answer's patch
    # (edge.fusion.structure), in the fused filter and the in-loop IMU-only one alike; a part
    # whose surroundings are painted flat counts at most max_factor times less, textured ones not
    from edge.fusion.structure import StructureParams
    from edge.fusion.ukf import PoseUKF

    m, cam, q, J, uv = _scene(n=60, seed=4)
    trackers = {}
    factory = _factory(_CountingTracker, uv, trackers)
    seen: list[tuple[int, dict]] = []
    real_update = PoseUKF.update

    def spy(self, observations, feet=None, shapes=None, **kw):
        seen.append((id(self), {j: np.array(s) for j, s in (shapes or {}).items()},
                     tuple(observations)))
        return real_update(self, observations, feet=feet, shapes=shapes, **kw)

    monkeypatch.setattr(PoseUKF, "update", spy)
    p = StructureParams(max_factor=16.0)
    # arm_lines=None: an elbow measured by its forearm's line (on since session 15) carries the
    # line's covariance, not its patch's shape; this test is about the trackers' answers
    pipe = FusionPipeline(syn.SUBJECT, PipelineParams(structure=p, arm_lines=None),
                          tracker_factory=factory)
    bg = syn.background(seed=1)
    rng = np.random.default_rng(0)
    flat = JOINTS.index("left_hand")

    def frame(k):
        img = syn.render(cam, J[k], bg, rng)
        if k > 0:  # the first frame (the reference) as drawn; later the hand's surroundings flat
            # in the hand's own colour, so that the subject colour check still finds it on body
            x, y = (int(v) for v in uv[k, flat])
            img[max(0, y - 20):y + 20, max(0, x - 20):x + 20] = img[y, x].copy()
        return img

    pipe.start(frame(0), 0, q[0], boxes_from_points(uv[0], syn.SUBJECT))
    for k in range(1, 60):
        for tr in trackers.values():
            tr.k = k
        pipe.step(frame(k), int(k * 40e6), q[k])
    assert np.isfinite(pipe._structure_ref) and pipe._structure_ref > 0
    filters = {fid for fid, s, obs in seen if obs and s}
    assert len(filters) == 2  # the fused filter and the in-loop IMU-only one
    shaped = [(s, obs) for _, s, obs in seen if obs]
    assert len(shaped) > 20
    for s, obs in shaped:
        assert set(s) == set(obs)  # a shape for every part offered
        for v in s.values():
            assert np.allclose(v, v.T) and np.all(np.linalg.eigvalsh(v) >= 1.0 - 1e-9)
            assert np.all(np.linalg.eigvalsh(v) <= 16.0 + 1e-9)
    hand = [s["left_hand"] for s, _ in shaped if "left_hand" in s]
    others = [v for s, _ in shaped for j, v in s.items() if j != "left_hand"]
    assert hand and all(np.allclose(v, 16.0 * np.eye(2)) for v in hand)
    assert np.median([np.trace(v) / 2 for v in others]) < 8.0


class _SnapshotTracker(_CountingTracker):
    """A counting tracker whose appearance can be snapshot and put back (as IVT/LSST's)."""

    def __init__(self, joint, truth):
        super().__init__(joint, truth)
        self.snapshots: list[int] = []
        self.restored: list[tuple[int, object]] = []

    def appearance_snapshot(self):
        self.snapshots.append(self.k)
        return ("first", self.i)

    def restore_appearance(self, snap):
        self.restored.append((self.k, snap))


@pytest.mark.parametrize("reset", [True, False])
def test_reset_appearance_puts_the_first_frame_templates_back_when_the_camera_is_solved(reset):
    m, cam, q, J, uv = _scene(n=50, seed=4)
    trackers = {}
    pipe = FusionPipeline(syn.SUBJECT, PipelineParams(reset_appearance=reset),
                          tracker_factory=_factory(_SnapshotTracker, uv, trackers),
                          with_imu_only=False)
    img = np.zeros((576, 720, 3), np.uint8)
    pipe.start(img, 0, m.q[0], boxes_from_points(uv[0], syn.SUBJECT))
    hist0 = {j: h.copy() for j, h in pipe._hist.items()}
    first = None
    for k in range(1, 50):
        for tr in trackers.values():
            tr.k = k
        if pipe.step(img, int(k * 40e6), m.q[k]).calibrated and first is None:
            first = k
    assert first is not None
    for j, tr in trackers.items():
        if reset:
            assert tr.snapshots == [0]  # taken once, on the first frame
            # put back once, on the frame the camera is solved on (that frame's own output is
            # still the calibration window's: the first fused output is the next frame's)
            assert tr.restored == [(first - 1, ("first", tr.i))]
            np.testing.assert_array_equal(pipe._hist[j], hist0[j])
        else:
            assert tr.snapshots == [] and tr.restored == []


def test_the_first_template_anchor_comes_only_from_given_boxes():
    # boxes projected from the IMU pose (a known camera and root: the automatic start) are off
    # their joints by the pose's error, so neither the reset nor the drift check anchors to them
    m, cam, q, J, uv = _scene(n=5, seed=4)
    img = syn.render(cam, J[0], syn.background(seed=1), np.random.default_rng(0))
    for given in (True, False):
        trackers = {}
        pipe = FusionPipeline(syn.SUBJECT, PipelineParams(), camera=None if given else cam,
                              tracker_factory=_factory(_SnapshotTracker, uv, trackers),
                              with_imu_only=False)
        if given:
            pipe.start(img, 0, m.q[0], boxes_from_points(uv[0], syn.SUBJECT))
        else:
            pipe.start(img, 0, m.q[0], root=m.root[0])
        assert pipe.anchored is given
        assert all(tr.snapshots == ([0] if given else []) for tr in trackers.values())
    # real LSST trackers: the drift correctors exist only for given boxes
    for given in (True, False):
        pipe = FusionPipeline(syn.SUBJECT, PipelineParams(n_particles=30),
                              camera=None if given else cam, with_imu_only=False)
        if given:
            pipe.start(img, 0, m.q[0], boxes_from_points(uv[0], syn.SUBJECT))
        else:
            pipe.start(img, 0, m.q[0], root=m.root[0])
        assert (len(pipe._drift) == len(JOINTS)) is given and (pipe._drift == {}) is not given


def test_drift_checked_parts_are_weighted_by_their_check(monkeypatch):
    # PipelineParams.agreed_variance / disagreed_variance: a used part whose first-template
    # check agreed this frame has its variance multiplied by the one, a disagreeing one by the
    # other, in both filters; a part with no check made keeps its plain variance
    from edge.fusion.ukf import PoseUKF

    m, cam, q, J, uv = _scene(n=70, seed=4)
    seen: list[tuple[dict, dict, np.ndarray, np.ndarray]] = []
    real_update = PoseUKF.update
    # arm_lines=None: an elbow measured by its forearm's line (on since session 15) is not its
    # tracker's answer, so its tracker's check does not weight it
    pipe = FusionPipeline(syn.SUBJECT, PipelineParams(n_particles=40, agreed_variance=0.25,
                                                      disagreed_variance=3.0, arm_lines=None))

    def spy(self, observations, feet=None, shapes=None, **kw):
        seen.append(({j: np.array(s) for j, s in (shapes or {}).items()}, dict(observations),
                     pipe._drift_agree.copy(), pipe._drift_made.copy()))
        return real_update(self, observations, feet=feet, shapes=shapes, **kw)

    monkeypatch.setattr(PoseUKF, "update", spy)
    bg, rng = syn.background(seed=1), np.random.default_rng(0)
    pipe.start(syn.render(cam, J[0], bg, rng), 0, q[0], boxes_from_points(uv[0], syn.SUBJECT))
    for k in range(1, 70):
        pipe.step(syn.render(cam, J[k], bg, rng), int(k * 40e6), q[k])
    assert pipe.calibrated and len(pipe._drift) == len(JOINTS)
    offered = [(s, obs, ag, made) for s, obs, ag, made in seen if obs]
    assert len(offered) > 20
    n = {"agreed": 0, "disagreed": 0}
    for s, obs, ag, made in offered:
        assert set(s) <= set(obs)
        for j in obs:
            i = JOINTS.index(j)
            if not made[i]:
                assert j not in s
            elif ag[i]:
                np.testing.assert_allclose(s[j], 0.25 * np.eye(2))
                n["agreed"] += 1
            else:
                np.testing.assert_allclose(s[j], 3.0 * np.eye(2))
                n["disagreed"] += 1
    assert n["agreed"] > 10 and n["disagreed"] > 0, n
    with pytest.raises(ValueError, match="agreed_variance"):
        PipelineParams(agreed_variance=0.0)
    with pytest.raises(ValueError, match="disagreed_variance"):
        PipelineParams(disagreed_variance=float("nan"))
