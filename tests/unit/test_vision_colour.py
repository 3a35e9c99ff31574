"""The subject colour model (edge.vision.colour): learnt on the first frame's body, it finds the
body again after the body moved, ignores the room, and re-learns a room whose colours changed."""

from __future__ import annotations

import numpy as np
import pytest

from edge.vision.colour import ColourError, ColourModel, ColourParams, body_region

H, W = 240, 320


def _room(rng: np.random.Generator) -> np.ndarray:
    img = np.empty((H, W, 3), np.uint8)
    img[...] = (150, 160, 170)  # greyish beige wall (BGR)
    img[H // 2:] = (120, 120, 120)  # grey floor
    noise = rng.integers(-12, 13, size=img.shape)
    return np.clip(img.astype(np.int32) + noise, 0, 255).astype(np.uint8)


def _points(du: float) -> np.ndarray:
    # LS LE LH RS RE RH of a subject facing the camera, shifted du px to the right
    return np.array([[100, 80], [92, 110], [90, 140], [140, 80], [148, 110], [150, 140]],
                    np.float64) + [du, 0.0]


def _subject(img: np.ndarray, du: float) -> np.ndarray:
    out = img.copy()
    m = body_region(_points(du), (H, W), ColourParams()) > 0
    out[m] = (170, 60, 30)  # blue shirt (BGR)
    return out


def test_finds_the_moved_body_and_not_the_room() -> None:
    rng = np.random.default_rng(0)
    model = ColourModel(ColourParams(downscale=1))
    model.learn(_subject(_room(rng), 0.0), _points(0.0))
    img = _subject(_room(rng), 90.0)
    m = model.mask(img) > 0
    body = body_region(_points(90.0), (H, W), ColourParams()) > 0
    assert m[body].mean() > 0.95
    assert m[~body].mean() < 0.01
    # where the body was on the first frame is room now
    old = body_region(_points(0.0), (H, W), ColourParams()) > 0
    assert m[old & ~body].mean() < 0.01


def test_relearning_forgets_a_changed_room() -> None:
    rng = np.random.default_rng(1)
    p = ColourParams(downscale=2, relearn_rate=1.0)
    model = ColourModel(p)
    model.learn(_subject(_room(rng), 0.0), _points(0.0))
    img = _subject(_room(rng), 0.0)
    img[10:60, 220:310] = (170, 60, 30)  # a window lit blue like the shirt, far from the body
    assert (model.mask(img)[10:60, 220:310] > 0).mean() > 0.9  # looks like the shirt
    model.relearn(img, _points(0.0))
    m = model.mask(img) > 0
    assert m[10:60, 220:310].mean() < 0.05
    body = body_region(_points(0.0), (H, W), p) > 0
    # the shirt's colour is now mostly the window's: the body is no longer called body either
    # (pixel counts: the window is larger than the shirt), the honest answer for that colour
    assert m[body].mean() < 0.05


def test_bad_input_is_refused() -> None:
    with pytest.raises(ColourError, match="threshold"):
        ColourParams(threshold=1.5)
    with pytest.raises(ColourError, match="combine"):
        ColourParams(combine="and")
    model = ColourModel()
    with pytest.raises(ColourError, match="before learn"):
        model.mask(np.zeros((H, W, 3), np.uint8))
    with pytest.raises(ColourError, match="BGR"):
        model.learn(np.zeros((H, W), np.uint8), _points(0.0))
    with pytest.raises(ColourError, match="six finite"):
        model.learn(np.zeros((H, W, 3), np.uint8), np.full((6, 2), np.nan))


def test_distance_to_the_subject() -> None:
    rng = np.random.default_rng(2)
    model = ColourModel(ColourParams(downscale=2))
    img = _subject(_room(rng), 0.0)
    model.learn(img, _points(0.0))
    p = _points(0.0)
    # on the body (the right shoulder), 40 px right of the right elbow's sleeve, outside the frame
    far = p[4] + [40.0, 0.0]
    d = model.off_body_px(img, np.array([p[3], far, [-5.0, 10.0], [np.nan, 1.0]]), 60.0)
    assert d[0] <= 2.0
    sleeve_edge = 148 + ColourParams().link_width * 40.0 / 2  # the drawn sleeve's half width
    assert abs(d[1] - (far[0] - sleeve_edge)) < 5.0
    assert np.isinf(d[2]) and np.isinf(d[3])
    assert np.all(np.isinf(model.off_body_px(_room(rng), p, 60.0)))  # nobody there
    assert np.isinf(model.off_body_px(img, far[None], 10.0)[0])  # not looked for that far
    with pytest.raises(ColourError, match="on_body_widths"):
        ColourParams(on_body_widths=0.0)
