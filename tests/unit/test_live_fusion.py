"""LiveFusion's IMU orientations at a frame time past a node's newest sample: carried forward
by the gyro rate (bounded), held beyond the bound, and the nodes carried over missing samples
named (edge.service.fusion)."""

from __future__ import annotations

import numpy as np

from edge import quat
from edge.service.fusion import LiveFusion
from edge.types import SEGMENTS, ImuSample, SubjectMeasurements

RATE_RPS = 1.0  # about the world (and sensor) z axis
PERIOD_NS = 4_000_000  # 250 Hz
M_WORLD = np.array([20.0, 0.0, -40.0])


def sample(node: str, k: int, gyro: tuple[float, float, float] | None = None) -> ImuSample:
    """Sample k of a node turning at RATE_RPS about z: gravity and the field consistent."""
    t = k * PERIOD_NS
    q = quat.from_rotvec(np.array([0.0, 0.0, RATE_RPS * t * 1e-9]))
    mag = quat.rotate(quat.conj(q), M_WORLD)
    g = np.array(gyro if gyro is not None else (0.0, 0.0, RATE_RPS))
    return ImuSample(node, k, k * 4000, t, t, (0, 0, 0), (0, 0, 0), (0, 0, 0),
                     np.array([0.0, 0.0, 9.81]), g, mag)


def fed(n: int) -> LiveFusion:
    lf = LiveFusion(SubjectMeasurements(0.36, 0.3, 0.27, 0.5), max_extrapolation_ms=25.0)
    for k in range(n):
        for s in SEGMENTS:
            lf.on_imu(sample(s, k))
    return lf


def test_extrapolated_orientation_is_closer_to_the_later_samples_than_holding() -> None:
    n = 400
    lf = fed(n)
    t_last = (n - 1) * PERIOD_NS
    t = t_last + 3 * PERIOD_NS  # three samples measured before the frame have not arrived
    held = lf.front.sensor_orientations_at(t)
    ext = lf.orientations_at(t, sensor=True)
    assert set(lf.last_extrapolation_ns) == set(SEGMENTS)
    assert all(v == 3 * PERIOD_NS for v in lf.last_extrapolation_ns.values())
    # the truth: the same filters after those three samples
    later = fed(n + 3)
    truth = later.front.sensor_orientations_at(t)
    err_held = quat.angle_between(held, truth)
    err_ext = quat.angle_between(ext, truth)
    assert np.all(err_held > 0.8 * RATE_RPS * 3 * PERIOD_NS * 1e-9)  # ~0.7 deg held back
    assert np.all(err_ext < err_held / 5)
    # segment orientations: the same with the mounting applied
    seg = lf.orientations_at(t)
    np.testing.assert_allclose(seg, lf.front.mounting.segment_orientations(ext))


def test_extrapolation_is_bounded_and_skips_unusable_rates() -> None:
    lf = fed(50)
    t_last = 49 * PERIOD_NS
    held = lf.front.sensor_orientations_at(t_last + 10**9)
    far = lf.orientations_at(t_last + 10**9, sensor=True)  # a node silent for a second
    assert all(v == 25_000_000 for v in lf.last_extrapolation_ns.values())
    np.testing.assert_allclose(quat.angle_between(far, held), RATE_RPS * 0.025, rtol=0.05)
    # a clipped reading (NaN) is not extrapolated: held
    lf.on_imu(sample("torso", 50, gyro=(np.nan, 0.0, 0.0)))
    q = lf.orientations_at(51 * PERIOD_NS + 3 * PERIOD_NS, sensor=True)
    assert "torso" not in lf.last_extrapolation_ns
    i = SEGMENTS.index("torso")
    np.testing.assert_allclose(q[i], lf.front.sensor_orientations_at(54 * PERIOD_NS)[i])


def test_in_time_order_nothing_is_reported_missing() -> None:
    """A frame after every sample up to its time (replay, or the bus's old rule): carried
    forward less than one period, and no node reported."""
    lf = fed(100)
    t = 99 * PERIOD_NS + PERIOD_NS // 2
    q = lf.orientations_at(t, sensor=True)
    assert lf.last_extrapolation_ns == {}
    held = lf.front.sensor_orientations_at(t)
    np.testing.assert_allclose(quat.angle_between(q, held), RATE_RPS * PERIOD_NS / 2 * 1e-9,
                               rtol=0.05)
    # at a sample's own time: exactly the front's
    np.testing.assert_allclose(lf.orientations_at(99 * PERIOD_NS, sensor=True),
                               lf.front.sensor_orientations_at(99 * PERIOD_NS))


def test_negative_bound_refused() -> None:
    import pytest

    with pytest.raises(ValueError, match="max_extrapolation_ms"):
        LiveFusion(SubjectMeasurements(0.36, 0.3, 0.27, 0.5), max_extrapolation_ms=-1.0)


def test_gate_log_says_which_accepted_parts_were_used() -> None:
    # a calibrated frame: left hand accepted but refused by the colour check, left elbow by the
    # innovation check, right hand used, right elbow rejected by the gate
    import numpy as np

    from edge.fusion.gating import GateDecision
    from edge.pipeline import FrameResult
    from edge.service.fusion import _gate_dict

    def gate(joint: str, ok: bool) -> GateDecision:
        return GateDecision(joint, 0.1, 1.0, 1.0, 1.0, True, ok, True, 10.0, 10.0)

    gates = (gate("left_hand", True), gate("left_elbow", True), gate("right_hand", True),
             gate("right_elbow", False))
    r = FrameResult(40, 0, True, np.zeros((6, 2)), np.zeros((6, 2)), np.ones(6), gates,
                    used=("right_hand",), innovation_rejected=("left_elbow",),
                    off_body_rejected=("left_hand",))
    d = {g.joint: _gate_dict(g, r) for g in gates}
    assert d["left_hand"]["accepted"] and not d["left_hand"]["used"]
    assert d["left_hand"]["refused_by"] == "off_body"
    assert d["left_elbow"]["refused_by"] == "innovation" and not d["left_elbow"]["used"]
    assert d["right_hand"]["used"] and d["right_hand"]["refused_by"] == ""
    assert not d["right_elbow"]["accepted"] and not d["right_elbow"]["used"]
    assert all(d[j]["measured_by"] == "tracker" for j in d)
    # the hands measured by their skin: the left one whose tracker answer the colour check
    # refused is used (refused_by says nothing of its tracker), the right one the UKF's
    # innovation check refused says so
    sk = FrameResult(41, 0, True, np.zeros((6, 2)), np.zeros((6, 2)), np.ones(6), gates,
                     used=("left_hand",), innovation_rejected=("right_hand",),
                     off_body_rejected=("left_hand",), skin_measured=("left_hand", "right_hand"))
    d = {g.joint: _gate_dict(g, sk) for g in gates}
    assert d["left_hand"]["measured_by"] == "skin" and d["left_hand"]["used"]
    assert d["left_hand"]["refused_by"] == ""
    assert d["right_hand"]["measured_by"] == "skin"
    assert d["right_hand"]["refused_by"] == "innovation"
    assert d["left_elbow"]["measured_by"] == "tracker"
    # an elbow measured by its forearm's line (PipelineParams.arm_lines), whose tracker answer
    # the colour check refused: used, and refused_by says nothing of its tracker
    ln = FrameResult(42, 0, True, np.zeros((6, 2)), np.zeros((6, 2)), np.ones(6), gates,
                     used=("left_elbow",), off_body_rejected=("left_elbow",),
                     lines_measured=("left_elbow",))
    d = {g.joint: _gate_dict(g, ln) for g in gates}
    assert d["left_elbow"]["measured_by"] == "lines" and d["left_elbow"]["used"]
    assert d["left_elbow"]["refused_by"] == ""
    assert d["right_elbow"]["measured_by"] == "tracker"
    # while calibrating (no UKF) an accepted part counts as used (it goes to the camera)
    cal = FrameResult(5, 0, False, np.zeros((6, 2)), np.zeros((6, 2)), np.ones(6), gates)
    assert _gate_dict(gates[0], cal)["used"] and not _gate_dict(gates[3], cal)["used"]
