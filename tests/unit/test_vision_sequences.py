"""Sequence parsers, the two metrics, the background model, and a short slice of real video."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from edge.vision import BackgroundModel, BackgroundParams, VisionInputError, ivt, lsst
from edge.vision.sequences import (
    SequenceError,
    iou,
    load_sequence,
    parse_center_format,
    parse_otb_json,
    parse_rect_format,
    score,
)


def test_center_format_is_converted_to_zero_based() -> None:
    text = ("# frame cx cy x y w h x1 y1 x2 y2 x3 y3 x4 y4\n"
            "1 177.5 147.5 120 75 115 145 120 75 120 220 235 220 235 75\n"
            "7 180 150 122.5 77.5 115 145 0 0 0 0 0 0 0 0\n"
            "9 0 0 0 0 0 0 0 0 0 0 0 0 0 0\n"
            "10 NaN NaN NaN NaN NaN NaN 0 0 0 0 0 0 0 0\n")
    gt = parse_center_format(text)
    assert gt == {1: (119.0, 74.0, 115.0, 145.0), 7: (121.5, 76.5, 115.0, 145.0)}
    x, y, w, h = gt[1]
    assert (x + w / 2 + 1, y + h / 2 + 1) == (177.5, 147.5)  # the file's own cx, cy
    with pytest.raises(SequenceError, match="expected"):
        parse_center_format("1 2 3\n", "gt.txt")
    with pytest.raises(SequenceError, match="gt.txt:1"):
        parse_center_format("1 a b c d e f\n", "gt.txt")


def test_rect_format_tabs_commas_and_absent_target() -> None:
    gt = parse_rect_format("51\t47\t25\t62\n47,42,24,62\n0 0 0 0\n")
    assert gt == {1: (50.0, 46.0, 25.0, 62.0), 2: (46.0, 41.0, 24.0, 62.0)}
    with pytest.raises(SequenceError, match="x,y,w,h"):
        parse_rect_format("1,2,3\n", "r.txt")


def test_otb_json() -> None:
    text = json.dumps([{"tracker": "MEEM", "startFrame": 3, "fps": 11,
                        "res": [[11, 21, 5, 6], [12, 22, 5, 6]]}])
    (peer,) = parse_otb_json(text, "x.json")
    assert peer.name == "MEEM" and peer.fps == 11.0
    assert peer.boxes == {3: (10.0, 20.0, 5.0, 6.0), 4: (11.0, 21.0, 5.0, 6.0)}
    with pytest.raises(SequenceError, match="x.json"):
        parse_otb_json("{}", "x.json")


def test_metrics() -> None:
    assert iou((0, 0, 10, 10), (0, 0, 10, 10)) == 1.0
    assert iou((0, 0, 10, 10), (5, 0, 10, 10)) == pytest.approx(50 / 150)
    assert iou((0, 0, 10, 10), (20, 20, 5, 5)) == 0.0
    gt = {1: (0.0, 0.0, 10.0, 10.0), 5: (10.0, 0.0, 10.0, 10.0)}
    boxes = {1: (0.0, 0.0, 10.0, 10.0), 2: (99.0, 99.0, 1.0, 1.0), 5: (13.0, 4.0, 10.0, 10.0)}
    s = score(boxes, gt)
    assert s.frames == 2 and s.center_error_px == pytest.approx(2.5)  # (0 + 5) / 2
    assert s.success_iou50 == 0.5  # IoU of frame 5 is 42/158
    with pytest.raises(SequenceError, match="no result"):
        score({1: gt[1]}, gt)


def test_background_keeps_a_slow_mover_and_ignores_a_static_scene() -> None:
    rng = np.random.default_rng(0)
    bg = (cv2.GaussianBlur(rng.random((120, 160)).astype(np.float32), (0, 0), 3) * 400)
    bg = np.clip(bg, 0, 255)
    model = BackgroundModel(BackgroundParams(learning_rate=0.001))
    fg_static, fg_square = [], []
    for k in range(60):
        img = bg + rng.normal(0, 2, bg.shape)
        if k >= 30:  # a bright square creeping at 0.5 px/frame, then the last 10 frames still
            x = 40 + int(min(k - 30, 20) * 0.5)
            img[50:80, x:x + 30] = 240
        mask = model.apply(np.clip(img, 0, 255).astype(np.uint8))
        if k < 30:
            fg_static.append((mask > 0).mean())
        else:
            fg_square.append((mask[52:78, x + 2:x + 28] > 0).mean())
    assert max(fg_static[5:]) < 0.01
    assert min(fg_square) > 0.9  # still foreground, even while it stands still
    with pytest.raises(VisionInputError):
        model.apply(np.zeros((4, 4), np.float32))  # type: ignore[arg-type]
    with pytest.raises(VisionInputError, match="learning_rate"):
        BackgroundParams(learning_rate=2.0)


def test_real_slice_occlusion1(shared) -> None:
    folder: Path = shared.path("tracking", "Occlusion1")
    seq = load_sequence(folder)
    assert len(seq.images) == 898 and len(seq.gt) == 179
    assert {p.name for p in seq.peers} >= {"pca", "mil", "srpca"}
    # The published IVT error (9.2 px) comes out of our metric on the peer file.
    assert score(next(p for p in seq.peers if p.name == "pca").boxes,
                 seq.gt).center_error_px == pytest.approx(9.2, abs=0.05)
    frames = [cv2.imread(str(p)) for p in seq.images[:60]]
    gt = {k: v for k, v in seq.gt.items() if k <= 60}
    limit = {"ivt": 12.0, "lsst": 6.0}
    for tr in (ivt(), lsst()):
        tr.init(frames[0], seq.first_box)
        boxes = {1: seq.first_box}
        for k in range(2, 61):
            boxes[k] = tr.update(frames[k - 1]).box
        s = score(boxes, gt)
        # The book covers the face from ~frame 30; the published IVT has 4.3 px here (max 8).
        assert s.center_error_px < limit[tr.name], (tr.name, s.errors)
        assert s.success_iou50 == 1.0, (tr.name, s.errors)
