"""The subject colour check of accepted parts (ColourParams.on_body_widths) on the simulated rig:
with the paper's gate opened wide (every part accepted), a tracker whose answer is thrown into
the room is refused by the check (reported in FrameResult.off_body_rejected, not used by the
UKF) and used without it; a part is refused exactly when its answer is off the subject's
colours."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from edge.fusion import evaluate as ev
from edge.fusion.gating import GateParams
from edge.pipeline import FusionPipeline, PipelineParams, boxes_from_points, make_tracker
from edge.vision.colour import ColourParams

SCENARIO = Path(__file__).resolve().parents[2] / "drivers/sim/scenarios/short_test.toml"
THROW_FROM = 50  # frame (calibrated at ~30)
OFFSET = (40.0, 0.0)  # px: off the hand, into the room (a 110 px jump the innovation check refuses)


class _Thrown:
    """A real LSST tracker whose answers are moved by OFFSET from frame THROW_FROM on."""

    def __init__(self, inner: object) -> None:
        self.inner = inner
        self.calls = 0

    def __getattr__(self, name: str) -> object:
        return getattr(self.inner, name)

    def track(self, image, prior=None, mask=None):  # type: ignore[no-untyped-def]
        self.calls += 1
        r = self.inner.track(image, prior=prior, mask=mask)  # type: ignore[attr-defined]
        if self.calls < THROW_FROM:
            return r
        b = r.box
        return replace(r, center=(r.center[0] + OFFSET[0], r.center[1] + OFFSET[1]),
                       box=(b[0] + OFFSET[0], b[1] + OFFSET[1], b[2], b[3]))


@pytest.fixture(scope="module")
def rig_inputs():
    from drivers.sim.rig import Rig

    rig = Rig.from_scenario(SCENARIO)
    inp = ev.scenario_inputs(rig, THROW_FROM + 10)
    return rig.subject, list(ev.rig_frames(rig, inp["q"], inp["n"])), inp["truth_px"]


def _run(rig_inputs, on_body: float | None):
    subject, frames, truth = rig_inputs
    wide = GateParams(appearance_threshold=1e9, position_threshold=1e9, distance_threshold=1e9)
    # drift=None: this is the colour check alone. With the first-template drift check (on by
    # default after calibration) the thrown answer is mostly re-aligned onto the hand before
    # the colour check sees it (measured: only the right elbow was refused at frame 50)
    # skin=None: a hand measured by its skin (on by default since session 12) is used whatever
    # its tracker answered, and this test is about the trackers' answers; arm_lines=None for
    # the same reason (an elbow measured by its forearm's line, on since session 15)
    params = PipelineParams(gate=wide, colour=ColourParams(on_body_widths=on_body), drift=None,
                            skin=None, arm_lines=None)
    thrown: dict[str, _Thrown] = {}

    def factory(joint: str, seed: int) -> object:
        tr = make_tracker(params.tracker, params.n_particles, seed)
        if joint == "left_hand":
            thrown[joint] = _Thrown(tr)
            return thrown[joint]
        return tr

    pipe = FusionPipeline(subject, params, with_imu_only=False, tracker_factory=factory)
    out = []
    for k, t_ns, image, q in frames:
        if k == 0:
            pipe.start(image, t_ns, q, boxes_from_points(truth[0], subject, params.box_m))
        else:
            out.append((k, image, pipe.step(image, t_ns, q)))
    return pipe, out


def test_a_tracker_thrown_off_the_body_is_refused(rig_inputs) -> None:
    pipe, out = _run(rig_inputs, on_body=0.15)
    assert pipe.calibrated
    assert bool(np.all(pipe.on_body_parts))  # every part starts on the subject's colours
    fused = [(k, img, r) for k, img, r in out if r.calibrated]
    after = [(img, r) for k, img, r in fused if k >= THROW_FROM]
    assert after
    refused_on_body = 0
    for k, img, r in fused:
        d = pipe._colour.off_body_px(img, r.tracked_px, 200.0)
        # the check's unit: the projected shoulder width at the neck (the pipeline takes the
        # predicted neck, this the fused one: hence the margins below)
        width = float(pipe.camera.jacobian_scale(r.fused_3d[1])) * pipe.subject.shoulder_width_m
        for i, g in enumerate(r.gates):
            assert g.accepted  # the gate is wide open
            off = d[i] > 0.15 * width * 1.3
            refused_on_body += int(g.joint in r.off_body_rejected and d[i] < 0.15 * width * 0.7)
            if off:
                assert g.joint in r.off_body_rejected and g.joint not in r.used, (k, g.joint)
    assert refused_on_body == 0
    for _img, r in after:
        assert "left_hand" in r.off_body_rejected
        assert "left_hand" not in r.used


def test_without_the_check_the_thrown_answer_is_used(rig_inputs) -> None:
    _, out = _run(rig_inputs, on_body=None)
    after = [r for k, _, r in out if r.calibrated and k >= THROW_FROM]
    assert after
    assert all(r.off_body_rejected == () for r in after)
    assert sum("left_hand" in r.used for r in after) >= len(after) // 2
