"""``kinefuse sim render`` end to end on the short scenario (edge/commands/sim.py)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from edge.commands import sim


def test_render_writes_video_truth_sheet_and_summary(tmp_path: Path) -> None:
    out = tmp_path / "r"
    rc = sim.main(["sim", "render"], ["short_test", "--out", str(out), "--frames", "6",
                                      "--sheet", "4", "--quiet"])
    assert rc == 0
    summ = json.loads((out / "summary.json").read_text())
    assert summ["frames"] == 6 and summ["image_size"] == [720, 576]
    video = out / summ["files"]["video"]
    cap = cv2.VideoCapture(str(video))
    n = 0
    while cap.read()[0]:
        n += 1
    assert n == 6
    t = np.load(out / "truth.npz")
    assert t["joints_2d"].shape == (6, 6, 2) and t["joints_3d"].shape == (6, 8, 3)
    assert t["sensor_quat"].shape[1:] == (5, 4) and t["mount_quat"].shape == (5, 4)
    imu = np.load(out / "imu.npz")
    assert imu["torso_acc"].dtype == np.int16 and imu["torso_t_true_ns"].shape[0] > 800
    sheet = cv2.imread(str(out / "contact_sheet.png"))
    assert sheet is not None and sheet.shape[1] == 4 * 360


def test_unknown_scenario_is_a_clear_error(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    assert sim.main(["sim", "render"], ["nope", "--out", str(tmp_path)]) == 2
    assert "shipped scenarios" in capsys.readouterr().err
