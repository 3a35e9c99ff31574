"""``kinefuse eval tracking`` and ``kinefuse bench vision`` end to end on tiny synthetic data."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from edge.commands import eval_tracking


def _write_sequence(root: Path, name: str, n: int, center_format: bool) -> None:
    rng = np.random.default_rng(1)
    d = root / name
    (d / "img").mkdir(parents=True)
    (d / "peer_results").mkdir()
    bg = cv2.GaussianBlur(rng.random((120, 160)).astype(np.float32), (0, 0), 2) * 300
    tgt = cv2.GaussianBlur(rng.random((30, 24)).astype(np.float32), (0, 0), 2) * 200 + 150
    rects = []
    for k in range(n):
        x, y = 40 + 2 * k, 30 + k
        img = bg.copy()
        img[y:y + 30, x:x + 24] = tgt
        cv2.imwrite(str(d / "img" / f"{k + 1:04d}.jpg"), np.clip(img, 0, 255).astype(np.uint8))
        rects.append((x + 1, y + 1, 24, 30))  # 1-based, as the files are
    if center_format:
        lines = ["# frame cx cy x y w h x1 y1 x2 y2 x3 y3 x4 y4"]
        for k, (x, y, w, h) in enumerate(rects, 1):
            if k % 2:  # ground truth on every other frame
                lines.append(f"{k} {x + w / 2} {y + h / 2} {x} {y} {w} {h} 0 0 0 0 0 0 0 0")
        (d / "groundtruth.txt").write_text("\n".join(lines) + "\n")
        peer = [f"{k} {x + w / 2 + 3} {y + h / 2} {x + 3} {y} {w} {h} 0 0 0 0 0 0 0 0"
                for k, (x, y, w, h) in enumerate(rects, 1)]
        (d / "peer_results" / "ivt.txt").write_text("# header\n" + "\n".join(peer) + "\n")
    else:
        (d / "groundtruth_rect.txt").write_text(
            "\n".join(f"{x},{y},{w},{h}" for x, y, w, h in rects) + "\n")
        (d / "peer_results" / "p.json").write_text(json.dumps(
            [{"tracker": "PEER", "startFrame": 1, "fps": 7.5,
              "res": [[x, y + 4, w, h] for x, y, w, h in rects]}]))


def test_eval_tracking_end_to_end(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _write_sequence(tmp_path, "CenterSeq", 12, center_format=True)
    _write_sequence(tmp_path, "RectSeq", 10, center_format=False)
    out = tmp_path / "r.json"
    png = tmp_path / "r.png"
    rc = eval_tracking.main(["eval", "tracking"],
                            ["--data", str(tmp_path), "--json", str(out), "--png", str(png),
                             "--trackers", "ivt,lsst", "--seeds", "2"])
    assert rc == 0
    res = json.loads(out.read_text())["sequences"]
    assert set(res) == {"CenterSeq", "RectSeq"}
    for seq in res.values():
        for name in ("ivt", "lsst"):
            r = seq[name]
            assert r["center_error_px"] < 3.0 and r["success_iou50"] == 1.0
            assert r["fps"] > 0 and len(r["center_error_px_per_seed"]) == 2
    # Peers are scored with the same metric: a constant 3 px / 4 px offset.
    # The published file named like one of our trackers is kept apart from our result.
    assert res["CenterSeq"]["ivt_published"]["center_error_px"] == pytest.approx(3.0)
    assert res["CenterSeq"]["ivt_published"]["fps"] is None
    assert res["CenterSeq"]["ivt_published"]["published"] is True
    assert res["CenterSeq"]["ivt"]["frames_scored"] == 6
    assert res["RectSeq"]["PEER"]["center_error_px"] == pytest.approx(4.0)
    assert res["RectSeq"]["PEER"]["fps"] == 7.5
    assert cv2.imread(str(png)) is not None
    table = capsys.readouterr().out
    assert "RectSeq" in table and "(published)" in table


def test_eval_tracking_bad_arguments(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert eval_tracking.main(["eval", "tracking"], ["--data", str(tmp_path / "nope")]) == 2
    assert "no such folder" in capsys.readouterr().err
    assert eval_tracking.main(["eval", "tracking"], ["--data", str(tmp_path)]) == 2
    assert "no sequence folders" in capsys.readouterr().err
    assert eval_tracking.main(["eval", "tracking"], ["--trackers", "kcf"]) == 2
    assert "unknown tracker" in capsys.readouterr().err
    assert eval_tracking.main(["eval", "tracking"], ["--set", "mil.x=1"]) == 2
    assert eval_tracking.main(["eval", "tracking"], ["--set", "ivt.nonsense=1"]) == 2
    assert "nonsense" in capsys.readouterr().err
