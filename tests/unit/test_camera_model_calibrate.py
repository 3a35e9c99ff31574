"""``kinefuse calibrate camera`` on synthetic rendered checkerboards with known intrinsics."""

import json

import cv2
import numpy as np
import pytest

from edge.camera_model import CameraModelError
from edge.commands import calibrate as cal

K = np.array([[620.0, 0.0, 355.0], [0.0, 615.0, 290.0], [0.0, 0.0, 1.0]])
DIST = np.array([-0.12, 0.03, 0.0, 0.0, 0.0])
PATTERN = (7, 5)
SQ = 0.04


def _views(n=8, dist=DIST):
    rng = np.random.default_rng(0)
    out = []
    for _ in range(n):
        rvec = rng.normal(0, 0.35, 3)
        tvec = np.array([-0.12 + rng.normal(0, 0.05), -0.08 + rng.normal(0, 0.04),
                         rng.uniform(0.55, 0.8)])
        out.append(cal.render_checkerboard(K, dist, rvec, tvec, PATTERN, SQ, (720, 576)))
    return out


def test_calibrate_recovers_known_intrinsics(tmp_path):
    imgs = _views()
    intr = cal.calibrate(imgs, PATTERN, SQ)
    assert intr.views >= 6
    assert intr.rms_px < 0.5
    np.testing.assert_allclose(intr.K[[0, 1, 0, 1], [0, 1, 2, 2]], K[[0, 1, 0, 1], [0, 1, 2, 2]],
                               rtol=0.02)
    assert abs(intr.dist[0] - DIST[0]) < 0.04
    # the command writes the same as JSON
    for i, im in enumerate(imgs):
        cv2.imwrite(str(tmp_path / f"v{i}.png"), im)
    out = tmp_path / "k.json"
    rc = cal.main(["calibrate", "camera"], [str(tmp_path), "--pattern", "7x5", "--square-mm", "40",
                                            "--out", str(out)])
    assert rc == 0
    back = cal.Intrinsics.from_json(out.read_text())
    np.testing.assert_allclose(back.K, intr.K, rtol=1e-6)
    assert json.loads(out.read_text())["image_size"] == [720, 576]


def test_calibrate_refuses_without_boards_and_bad_pattern(tmp_path, capsys):
    blank = [np.full((576, 720, 3), 128, np.uint8)] * 3
    with pytest.raises(CameraModelError, match="found in 0 of 3"):
        cal.calibrate(blank, PATTERN, SQ)
    rc = cal.main(["calibrate", "camera"], [str(tmp_path / "missing.png")])
    assert rc == 1
    assert "no such image" in capsys.readouterr().err
