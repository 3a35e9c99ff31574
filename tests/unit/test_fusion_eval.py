"""Evaluation tables when the camera never calibrates (no evaluated frames) and when it does;
the camera solve shared by the evaluation's two pipelines."""

import json

import numpy as np
import pytest

from edge.commands import eval_fusion as ef
from edge.fusion import evaluate as ev
from edge.fusion.evaluate import RunResult
from edge.types import JOINTS


def _run(n: int, calibrated_from: int) -> RunResult:
    rng = np.random.default_rng(0)
    truth = rng.uniform(100, 500, (n, 6, 2))
    px = {m: np.full((n, 6, 2), np.nan) for m in ("ours", "lsst", "imu_only")}
    est3 = {m: np.full((n, 8, 3), np.nan) for m in ("ours", "imu_only")}
    truth3 = rng.normal(0, 0.3, (n, 8, 3))
    s = slice(calibrated_from, n)
    px["ours"][s] = truth[s] + 3.0
    px["imu_only"][s] = truth[s] + 4.0
    px["lsst"][:] = truth + 5.0
    est3["ours"][s] = truth3[s]
    est3["imu_only"][s] = truth3[s] + 0.01
    cal = {"status": "retrying", "reason": "too few frames"} if calibrated_from >= n else {
        "status": "calibrated", "method": "pinhole_free_root", "rms_px": 2.0}
    return RunResult("t", n, px, truth, np.ones((n, 6), bool), truth3, est3, calibrated_from,
                     cal, np.full((n, 6), np.nan))


def test_never_calibrated_gives_nan_entries_and_a_clear_message(tmp_path):
    r = _run(20, 20)  # the camera never calibrated
    assert not r.evaluated and "never calibrated" in r.status() and "too few" in r.status()
    t = r.table()  # no 'mean of empty slice' warning (pytest runs with -Werror)
    assert set(t) == {"ours", "lsst", "imu_only"}
    assert all(np.isnan(t[m][j]["mean_px"]) for m in t for j in JOINTS)
    assert "n/a" in ef.format_table("t", t)
    assert "never calibrated" in ef.format_3d(r)
    doc = ef.summarise([r])
    text = json.dumps(doc, allow_nan=False)  # strict JSON: NaN became null
    assert json.loads(text)["scenarios"]["t"]["ours"]["left_hand"]["mean_px"] is None
    assert doc["summary"] == {} and doc["scenarios_in_summary"] == []
    misses = ef.check_targets([r])
    assert len(misses) == 1 and "never calibrated" in misses[0]
    ef.plot_errors(r, tmp_path / "p.png")
    assert (tmp_path / "p.png").stat().st_size > 1000


def test_calibrated_run_still_measures_and_skips_unevaluated_scenarios_in_summary():
    good, bad = _run(20, 5), _run(20, 20)
    bad.name = "never"
    t = good.table()
    assert abs(t["ours"]["left_hand"]["mean_px"] - 3.0 * np.sqrt(2)) < 1e-9
    assert abs(t["lsst"]["left_hand"]["mean_px"] - 5.0 * np.sqrt(2)) < 1e-9
    doc = ef.summarise([good, bad])
    assert doc["scenarios_in_summary"] == ["t"]
    assert abs(doc["summary"]["ours"]["mean_px"] - 3.0 * np.sqrt(2)) < 1e-9
    assert doc["summary"]["ours"]["mean_mm"] < 1e-6
    assert ef.check_targets([good]) == []


class _FakeAccumulator:
    """Stands in for DltAccumulator: points(), K/dist/params/image_size, a counted solve()."""

    def __init__(self, shift=0.0, fail=False):
        self.X = np.arange(12.0).reshape(4, 3) + shift
        self.K = self.dist = None
        self.params = "dlt-params"
        self.image_size = (720, 576)
        self.fail = fail
        self.solves = 0

    def points(self):
        return self.X, self.X[:, :2] * 10.0, np.arange(4), None, None

    def solve(self):
        self.solves += 1
        if self.fail:
            from edge.camera_model import CameraModelError

            raise CameraModelError("degenerate")
        return ("solution", float(self.X.sum()))


def test_shared_solves_solve_identical_content_once():
    from edge.camera_model import CameraModelError

    shared = ev._SharedSolves()
    a, b, c = _FakeAccumulator(), _FakeAccumulator(), _FakeAccumulator(shift=1.0)
    assert shared(a) == shared(b) == ("solution", 66.0)
    assert (a.solves, b.solves) == (1, 0)  # the second pipeline's identical points: no solve
    assert shared(c) == ("solution", 78.0) and c.solves == 1  # other points: solved
    bad1, bad2 = _FakeAccumulator(shift=2.0, fail=True), _FakeAccumulator(shift=2.0, fail=True)
    for acc in (bad1, bad2):
        with pytest.raises(CameraModelError, match="degenerate"):
            shared(acc)
    assert (bad1.solves, bad2.solves) == (1, 0)


def test_segment_direction_error_is_the_limbs_angle_after_the_alignment():
    from edge import quat
    from edge.types import MODEL_JOINTS

    n = 12
    rng = np.random.default_rng(1)
    truth3 = np.zeros((n, 8, 3))
    truth3[:] = rng.normal(0, 0.3, (8, 3))
    truth3 += rng.normal(0, 0.5, (n, 1, 3))  # the body moves about the room
    est = truth3.copy()
    # the left forearm turned 30 deg about its elbow; the whole estimate yawed by 50 deg and
    # shifted: the alignment takes the yaw and the shift, not the forearm's turn
    le, lh = MODEL_JOINTS.index("left_elbow"), MODEL_JOINTS.index("left_hand")
    d = est[:, lh] - est[:, le]
    axis = np.cross(d, [0.0, 0.0, 1.0])
    turn = quat.from_axis_angle(axis, np.full(n, np.radians(30.0)))
    est[:, lh] = est[:, le] + quat.rotate(turn, d)
    yaw = quat.from_axis_angle([0.0, 0.0, 1.0], np.radians(50.0))
    est = quat.rotate(yaw, est.reshape(-1, 3)).reshape(est.shape) + [1.0, -2.0, 0.3]
    r = _run(n, 0)
    r.truth_3d, r.est_3d["ours"] = truth3, est
    bo = r.bone_errors_deg("ours")
    assert bo.shape == (n, len(ev.BONES))
    k = list(ev.BONES).index("left_forearm")
    # the turned forearm pulls the best-fit yaw a little: within 3 deg of 30 and of 0
    np.testing.assert_allclose(bo[:, k], 30.0, atol=3.0)
    assert np.delete(bo, k, axis=1).max() < 3.0
    doc = ef.summarise([r])
    seg = doc["details"]["t"]["ours"]["segment_direction_deg"]
    assert set(seg) == set(ev.BONES) and abs(seg["left_forearm"] - 30.0) < 3.0
    assert "segment direction error" in ef.format_3d(r)
    # without estimates: NaN, no warning
    assert np.all(np.isnan(_run(n, n).bone_errors_deg("ours")))


def test_measurement_echo_tells_an_echo_of_the_prediction_from_news_about_it():
    n, cal = 400, 100
    r = _run(n, cal)
    rng = np.random.default_rng(1)
    pred_err = rng.normal(0, 15.0, (n, 6, 2))
    noise = rng.normal(0, 8.0, (n, 6, 2))
    r.predicted_px = r.truth_px + pred_err
    r.gate_accept = np.ones((n, 6))
    r.gate_accept[:cal] = np.nan
    r.gate_accept[:, 2] = 0.0  # the left hand never fused: not counted
    assert np.isnan(r.measurement_echo()["all"]["slope"])  # no answers recorded: NaN, no warning
    r.measured_px = r.predicted_px + noise  # the answer = the prediction + its own noise
    echo = r.measurement_echo()
    assert echo["all"]["n"] == (n - cal) * 5 and echo["left_hand"]["n"] == 0
    assert np.isnan(echo["left_hand"]["slope"])
    assert echo["all"]["slope"] == pytest.approx(1.0, abs=0.05)
    assert echo["all"]["nearer"] < 0.5  # noise on top of the prediction's error: mostly farther
    r.measured_px = r.truth_px + noise  # independent of the prediction: news about its error
    echo = r.measurement_echo()
    assert abs(echo["all"]["slope"]) < 0.05 and abs(echo["all"]["corr"]) < 0.05
    assert echo["all"]["tracker_px"] < echo["all"]["prediction_px"]
    assert echo["all"]["nearer"] > 0.5
    text = ef.format_3d(r)
    assert "slope 0.0" in text or "slope -0.0" in text
    doc = ef.summarise([r])
    assert doc["details"]["t"]["ours"]["measurement_echo"]["all"]["n"] == (n - cal) * 5


def test_the_lens_field_of_view_option_reaches_the_self_calibration(monkeypatch, capsys):
    # --hfov DEG / --rig-hfov: the focal prior of ours' and IMU-only's self-calibration (the
    # service's camera.hfov_deg); a value off the 30-120 deg bounds is refused before any run
    from types import SimpleNamespace

    from drivers.sim import rig as rig_mod

    assert ef.main(["eval", "fusion"], ["x.toml", "--hfov", "20"]) == 2
    assert "30-120 deg" in capsys.readouterr().err
    cam = SimpleNamespace(width=720, K=np.array([[444.56, 0, 360], [0, 444.56, 288], [0, 0, 1]]))
    fake = SimpleNamespace(camera=cam, scenario=SimpleNamespace(name="fake"), subject=None)
    monkeypatch.setattr(rig_mod.Rig, "from_scenario", staticmethod(lambda path, seed=None: fake))
    monkeypatch.setattr(ev, "scenario_inputs", lambda *a, **k: {
        "q": None, "n": 0, "truth_px": None, "truth_3d": None, "visible": None})
    monkeypatch.setattr(ev, "rig_frames", lambda *a: None)
    seen = []
    monkeypatch.setattr(ev, "run", lambda *a, params=None, **k: seen.append(params))
    ef.run_rig_scenario("x.toml", None, None, True, hfov_deg=92.0)
    ef.run_rig_scenario("x.toml", None, None, True, hfov_deg="rig")
    ef.run_rig_scenario("x.toml", None, None, True)
    assert seen[0].dlt.prior.hfov_deg == 92.0
    assert seen[1].dlt.prior.hfov_deg == pytest.approx(78.0, abs=0.1)  # 2 atan(360 / 444.56)
    assert seen[2] is None  # the pipeline's defaults: no focal prior
