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
