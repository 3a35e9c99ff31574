"""The arm line cue (PipelineParams.arm_lines, edge.fusion.arm_silhouette) on the simulated
rig's frames: the forearm's centre line found on the subject colour mask passes nearer the true
elbow than the predicted forearm's, and the pipeline that measures the elbows by it puts the
right elbow (the arm short_test holds against the room) nearer the truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from edge.fusion import evaluate as ev
from edge.fusion.arm_silhouette import ArmLineParams, segment_line
from edge.pipeline import FusionPipeline, PipelineParams, boxes_from_points
from edge.types import JOINTS
from edge.vision.colour import ColourModel

SCENARIO = Path(__file__).resolve().parents[2] / "drivers/sim/scenarios/short_test.toml"
N = 100
RE, RH = JOINTS.index("right_elbow"), JOINTS.index("right_hand")


@pytest.fixture(scope="module")
def rig_inputs():
    from drivers.sim.rig import Rig

    rig = Rig.from_scenario(SCENARIO)
    inp = ev.scenario_inputs(rig, N)
    return rig, inp, list(ev.rig_frames(rig, inp["q"], inp["n"]))


def test_the_forearm_line_passes_near_the_true_elbow(rig_inputs) -> None:
    rig, inp, frames = rig_inputs
    truth = inp["truth_px"]
    colour = ColourModel()
    colour.learn(frames[0][2], truth[0])
    rng = np.random.default_rng(5)
    ap = ArmLineParams()
    found, near, off = 0, [], []
    for k, _t, image, _q in frames[1::2]:
        e, w = truth[k, RE], truth[k, RH]
        # a prediction some 8 px off at each end
        pe, pw = e + rng.normal(0.0, 6.0, 2), w + rng.normal(0.0, 6.0, 2)
        line, _why = segment_line(colour.mask(image), pe, pw, 12.0, ap)
        if line is None:
            continue
        found += 1
        near.append(line.distance(e))
        d = (pw - pe) / np.linalg.norm(pw - pe)
        off.append(abs(d[0] * (e - pe)[1] - d[1] * (e - pe)[0]))
    assert found >= 0.3 * len(frames[1::2]), found
    # measured: 31 of 50 frames, median 0.7 px against the prediction's 3.3
    assert np.median(near) < 2.0 and np.median(near) < 0.5 * np.median(off), (
        np.median(near), np.median(off))


def _run(run_rig_pipeline, frames, truth, subject, arm_lines: ArmLineParams | None):
    pipe, results, fused, cal = run_rig_pipeline(frames, truth, subject,
                                                 PipelineParams(arm_lines=arm_lines))
    measured = 0
    for res in results:
        assert set(res.lines_measured) <= {"left_elbow", "right_elbow"}
        assert all(j in res.used or j in res.innovation_rejected for j in res.lines_measured)
        measured += len(res.lines_measured)
    assert measured == int(pipe.arm_lines_used.sum())
    return pipe, fused, cal


def test_fused_right_elbow_is_nearer_the_truth_with_the_cue(rig_inputs, run_rig_pipeline) -> None:
    rig, inp, frames = rig_inputs
    truth = inp["truth_px"][:N]
    off_pipe, off, cal = _run(run_rig_pipeline, frames, truth, rig.subject, None)
    on_pipe, on, cal_on = _run(run_rig_pipeline, frames, truth, rig.subject, ArmLineParams())
    assert np.array_equal(cal, cal_on)  # the calibration window does not use the cue
    assert off_pipe.arm_lines_used.sum() == 0
    fused_frames = int(cal.sum()) - 1
    assert on_pipe.arm_lines_used[1] >= 0.3 * fused_frames, (on_pipe.arm_lines_used, fused_frames)
    e_off = np.linalg.norm(off[cal] - truth[cal], axis=-1)[:, RE].mean()
    e_on = np.linalg.norm(on[cal] - truth[cal], axis=-1)[:, RE].mean()
    # measured (tracker seed 0): 10.0 -> 5.3 px, the right elbow measured on 46 of 70 frames
    assert e_on < 0.75 * e_off, (e_on, e_off)


def test_the_imu_only_filter_moves_its_own_elbow_onto_the_line(rig_inputs, monkeypatch) -> None:
    # the IMU-only ablation takes the same forearm line, but its measurement is its own
    # predicted elbow moved onto it, not ours' (which would hold it to ours' elbow along it)
    from edge.fusion.ukf import PoseUKF

    rig, inp, frames = rig_inputs
    truth = inp["truth_px"]
    seen: list[tuple[int, dict]] = []
    real_update = PoseUKF.update

    def spy(self, observations, *a, **kw):
        seen.append((id(self), dict(observations)))
        return real_update(self, observations, *a, **kw)

    monkeypatch.setattr(PoseUKF, "update", spy)
    params = PipelineParams()
    pipe = FusionPipeline(rig.subject, params)  # with the IMU-only filter
    checked, apart = 0, 0
    for k, t_ns, image, q in frames[:80]:
        if k == 0:
            pipe.start(image, t_ns, q, boxes_from_points(truth[0], rig.subject, params.box_m))
            continue
        seen.clear()
        res = pipe.step(image, t_ns, q)
        if not res.lines_measured:
            continue
        ours = [o for f, o in seen if f == id(pipe.ukf)]
        io = [o for f, o in seen if f != id(pipe.ukf)]
        assert len(ours) == 1 and len(io) == 1
        for j in res.lines_measured:
            if j not in res.used:
                continue
            (line,) = pipe._elbow_lines[j]  # the forearm's, the default's only segment
            zo, zi = np.array(ours[0][j][:2]), np.array(io[0][j][:2])
            assert line.distance(zo) < 1e-6 and line.distance(zi) < 1e-6
            checked += 1
            apart += int(np.linalg.norm(zo - zi) > 0.5)
    assert checked >= 10, checked
    assert apart >= 0.5 * checked, (apart, checked)  # the two predictions differ along it
