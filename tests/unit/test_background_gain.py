"""The background model's camera-gain compensation (edge.vision.background)."""
from __future__ import annotations

import numpy as np
import pytest

from edge.vision.background import BackgroundModel, BackgroundParams


def _scene(rng: np.random.Generator) -> np.ndarray:
    import cv2

    bg = cv2.GaussianBlur(rng.random((144, 180)).astype(np.float32), (0, 0), 4) * 300 + 40
    return np.clip(bg, 0, 255)


def _run(gain_compensation: bool, gains: np.ndarray, seed: int = 0
         ) -> tuple[list[float], list[float], BackgroundModel]:
    """A textured room whose camera gain follows ``gains``; a bright square walks across from
    frame 40. Returns the foreground share of the image outside the square and inside it."""
    rng = np.random.default_rng(seed)
    bg = _scene(rng)
    model = BackgroundModel(BackgroundParams(gain_compensation=gain_compensation, downscale=1))
    outside, inside = [], []
    for k, g in enumerate(gains):
        img = bg * g + rng.normal(0, 1.5, bg.shape)
        box = None
        if k >= 40:
            x = 20 + (k - 40)
            box = (slice(60, 90), slice(x, x + 30))
            img[box] = 235
        mask = model.apply(np.clip(img, 0, 255).astype(np.uint8)) > 0
        if box is not None:
            inside.append(float(mask[box].mean()))
            mask[box] = False
            outside.append(float(mask.sum() / (mask.size - 900)))
        else:
            outside.append(float(mask.mean()))
    return outside, inside, model


def test_a_gain_drift_no_longer_floods_the_mask_and_the_mover_still_shows() -> None:
    # an automatic gain that drifts down 25% over four seconds, as the rig's AGC does
    gains = np.concatenate([np.ones(20), np.linspace(1.0, 0.75, 100)])
    off, _, _ = _run(False, gains)
    on, inside, model = _run(True, gains)
    assert max(off[60:]) > 0.3  # without it most of the room turns foreground
    assert max(on[5:]) < 0.02
    assert min(inside) > 0.9  # the subject is still foreground
    assert model.gain == pytest.approx(1 / 0.75, rel=0.03)


def test_an_unchanged_camera_gives_a_gain_of_one_and_the_same_mask() -> None:
    gains = np.ones(80)
    off, in_off, _ = _run(False, gains)
    on, in_on, model = _run(True, gains)
    assert model.gain == pytest.approx(1.0, abs=0.01)
    assert max(on[5:]) < 0.01 and max(off[5:]) < 0.01
    assert min(in_on) > 0.9 and min(in_off) > 0.9


def test_a_dark_or_all_foreground_frame_keeps_the_last_gain() -> None:
    model = BackgroundModel(BackgroundParams(downscale=1, gain_compensation=True))
    rng = np.random.default_rng(1)
    bg = _scene(rng).astype(np.uint8)
    for _ in range(10):
        model.apply(bg)
    model.apply((bg * 0.8).astype(np.uint8))
    g = model.gain
    assert g == pytest.approx(1.25, rel=0.05)
    model.apply(np.zeros_like(bg))  # lens cap: every pixel below the dark limit
    assert model.gain == g
