"""Helpers of ``kinefuse eval orientation`` / ``eval chain``: grouping, joint identification,
resampling, alignment fitting. (The commands themselves run whole recordings: they are evals.)"""

from __future__ import annotations

import math

import numpy as np

from edge import quat
from edge.commands.eval_chain import (
    chain_order,
    fit_alignment,
    joint_angle,
    joint_structure,
    resample_quats,
)
from edge.commands.eval_orientation import trial_groups


def test_trial_groups_from_table_and_from_name() -> None:
    table = {"31_disturbed_stationary_magnet_D": {"groups": ["all_trials", "disturbed",
                                                            "stationary_magnet"]}}
    assert "magnet" in trial_groups("31_disturbed_stationary_magnet_D", table)
    g = trial_groups("40_undisturbed_fast_rotation_X", {})
    assert {"all_trials", "undisturbed", "rotation"} <= set(g) and "disturbed" not in g
    assert "disturbed" in trial_groups("41_disturbed_tapping_X", {})


def test_joint_structure_finds_a_hinge_and_its_axis() -> None:
    rng = np.random.default_rng(0)
    n = 500
    axis = np.array([0.2, 0.9, -0.3]) / np.linalg.norm([0.2, 0.9, -0.3])
    qp = quat.from_rotvec(rng.normal(0, 1.0, (n, 3)))
    ang = np.sin(np.linspace(0, 20, n)) * 1.2
    qc = quat.mul(qp, quat.from_axis_angle(axis, ang))
    dof, sv, ax = joint_structure(qp, qc)
    assert dof == 1 and abs(abs(ax @ axis) - 1) < 1e-6
    est = joint_angle(qp, qc, ax * np.sign(ax @ axis))
    assert np.allclose(est, ang, atol=1e-9)
    free = quat.mul(qp, quat.from_rotvec(rng.normal(0, 0.5, (n, 3))))
    assert joint_structure(qp, free)[0] == 3


def test_chain_order_walks_the_chain() -> None:
    t = np.arange(50)[:, None] * 0.0
    cents = [np.array([[x, 0.0, 0.0]]) + t for x in (0.6, 0.0, 0.9, 0.3, 1.2)]
    order = chain_order(cents)
    assert order in ([1, 3, 0, 2, 4], [4, 2, 0, 3, 1])


def test_resample_quats_is_exact_on_a_uniform_rotation_and_nan_at_gaps() -> None:
    rate_in = 30.0
    k = np.arange(90)
    q = quat.from_axis_angle([0, 0, 1], 0.1 * k)
    q[40] = np.nan
    t = np.arange(100) / 40.0
    out = resample_quats(q, rate_in, t)
    good = np.all(np.isfinite(out), 1)
    expect = quat.from_axis_angle([0, 0, 1], 0.1 * t * rate_in)
    assert np.allclose(np.degrees(quat.angle_between(out[good], expect[good])), 0, atol=1e-6)
    assert not good[int(40 / rate_in * 40)]  # next to the missing frame


def test_fit_alignment_recovers_earth_offset_and_mountings() -> None:
    rng = np.random.default_rng(2)
    q_e = quat.from_rotvec([0.0, 0.0, 0.7])
    mounts = [quat.from_rotvec(rng.normal(0, 1, 3)) for _ in range(3)]
    sens = [quat.from_rotvec(rng.normal(0, 1.5, (200, 3))) for _ in range(3)]
    ref = [quat.mul(q_e, quat.mul(s, m)) for s, m in zip(sens, mounts, strict=True)]
    e, ms = fit_alignment(sens, ref)
    assert math.degrees(float(quat.angle_between(e, q_e))) < 1e-4
    for m, m0 in zip(ms, mounts, strict=True):
        assert math.degrees(float(quat.angle_between(m, m0))) < 1e-4


def test_eval_orientation_rejects_a_missing_folder(tmp_path, capsys) -> None:
    from edge.commands import eval_orientation

    rc = eval_orientation.main(["eval", "orientation"], ["--data", str(tmp_path / "missing")])
    assert rc == 2 and "not a folder" in capsys.readouterr().err


def test_sim_per_imu_figure_on_the_short_scenario() -> None:
    # The simulated rig's per-IMU figure of ``kinefuse eval chain --sim``: every node's sensor
    # orientation after one earth offset per node. A regression bound: 0.69 deg when written.
    from pathlib import Path

    from edge.commands.eval_chain import evaluate_sim
    from edge.orientation import FilterParams
    from edge.types import SEGMENTS

    scen = Path(__file__).resolve().parents[2] / "drivers" / "sim" / "scenarios" / "short_test.toml"
    r = evaluate_sim(str(scen), FilterParams())
    assert set(r["per_imu_rmse_deg"]) == set(SEGMENTS)
    assert r["mean_per_imu_rmse_deg"] < 1.0
    # the segment figure carries one common earth offset for all nodes on top (here larger)
    assert r["mean_per_imu_rmse_deg"] < r["no_constraint"]["mean_segment_rmse_deg"]
