"""Drift correction against the first template (edge.vision.drift, Matthews et al. 2004):
the re-alignment finds known shifts at the tracker's scale, refuses shifts beyond eps and
patches that are not the first template, and on a sequence where a static look-alike occluder
captures the adaptive trackers the corrected ones stay on the target."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from edge.vision import VisionInputError, ivt, lsst, single_thread
from edge.vision.base import to_gray_float
from edge.vision.drift import DriftCorrector, DriftParams, track_corrected
from edge.vision.particles import state_from_box

single_thread()

H, W, S = 160, 240, 32


def _texture(rng: np.random.Generator, h: int, w: int, blur: float) -> np.ndarray:
    t = cv2.GaussianBlur(rng.standard_normal((h, w)).astype(np.float32), (0, 0), blur)
    return (t - t.min()) / (t.max() - t.min())


def _frame(seed: int = 5) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return (_texture(rng, H, W, 2.0) * 200 + 20).astype(np.uint8)


def _corrector(gray: np.ndarray, box: tuple, params: DriftParams | None = None) -> DriftCorrector:
    dc = DriftCorrector(params)
    dc.start(gray, state_from_box(box, 32), 32)
    return dc


@pytest.mark.parametrize(("side", "core"), [(32.0, 1.0), (48.0, 1.0), (48.0, 0.5)])
def test_finds_a_known_shift_at_the_trackers_scale(side, core):
    gray = to_gray_float(_frame())
    cx, cy = 120.0, 80.0
    dc = _corrector(gray, (cx - side / 2, cy - side / 2, side, side), DriftParams(core=core))
    assert dc.first.shape == (round(32 * core),) * 2
    # the tracker answers 3 px right and 2 px up of the truth (sub-template-pixel at 48 px)
    st = state_from_box((cx + 3 - side / 2, cy - 2 - side / 2, side, side), 32)
    chk = dc.correct(gray, st)
    assert chk.agreed and chk.score > 0.95
    assert np.hypot(chk.center[0] - cx, chk.center[1] - cy) < 0.3
    assert chk.shift_px == pytest.approx(np.hypot(3, 2), abs=0.3)
    assert chk.shift_tpx == pytest.approx(np.hypot(3, 2) * 32 / side, abs=0.3)


def test_a_shift_beyond_eps_is_a_disagreement():
    gray = to_gray_float(_frame())
    dc = _corrector(gray, (104, 64, 32, 32), DriftParams(search_tpx=8, eps_tpx=3.0))
    chk = dc.correct(gray, state_from_box((110, 64, 32, 32), 32))  # 6 px off
    assert not chk.agreed
    assert chk.shift_tpx == pytest.approx(6.0, abs=0.3) and chk.score > 0.95


def test_a_patch_that_is_not_the_first_template_is_a_disagreement():
    gray = to_gray_float(_frame())
    dc = _corrector(gray, (104, 64, 32, 32))
    other = to_gray_float(_frame(seed=99))  # another texture: no correlation peak
    chk = dc.correct(other, state_from_box((104, 64, 32, 32), 32))
    assert not chk.agreed and chk.score < 0.5


def test_flat_first_template_and_bad_params_are_refused():
    with pytest.raises(VisionInputError, match="flat"):
        _corrector(np.full((H, W), 0.5, np.float32), (10, 10, 32, 32))
    with pytest.raises(VisionInputError):
        DriftParams(eps_tpx=9.0, search_tpx=8)
    with pytest.raises(VisionInputError, match="start"):
        _ = DriftCorrector().first


def _occluder_scene(n: int = 160, seed: int = 3) -> tuple[list[np.ndarray], list[tuple]]:
    """A textured target glides right under a static look-alike patch (same texture statistics)
    that covers its path near x = 100; noise sd 6 grey levels. The truth centre per frame."""
    rng = np.random.default_rng(seed)
    bg = _texture(rng, H, W, 2.5) * 110 + 10
    tgt = _texture(rng, S, S, 2.0) * 110 + 140
    occ = _texture(rng, S, S, 2.0) * 110 + 140
    frames, truth = [], []
    for k in range(n):
        x, y = 40 + 1.0 * k, 60 + 8 * np.sin(k / 15)
        m = np.float32([[1, 0, x], [0, 1, y]])
        layer = cv2.warpAffine(tgt, m, (W, H))
        cover = cv2.warpAffine(np.ones_like(tgt), m, (W, H))
        img = bg * (1 - cover) + layer * cover
        img[60:60 + S, 100:100 + S] = occ * 0.9 + img[60:60 + S, 100:100 + S] * 0.1
        img += rng.normal(0, 6.0, img.shape)
        frames.append(np.clip(img, 0, 255).astype(np.uint8))
        truth.append((x + S / 2 - 0.5, y + S / 2 - 0.5))
    return frames, truth


def _run(make, corrected: bool) -> tuple[np.ndarray, int]:
    frames, truth = _occluder_scene()
    tr = make(n_particles=120, seed=0)
    box = (truth[0][0] - S / 2, truth[0][1] - S / 2, S, S)
    tr.init(frames[0], box)
    dc = _corrector(to_gray_float(frames[0]), box)
    err, refused = [], 0
    for k in range(1, len(frames)):
        if corrected:
            r, chk = track_corrected(tr, dc, frames[k])
            if chk.agreed:
                tr.learn(frames[k], r)
            else:
                refused += 1
        else:
            r = tr.update(frames[k])
        err.append(np.hypot(r.center[0] - truth[k][0], r.center[1] - truth[k][1]))
    return np.array(err), refused


def test_the_corrected_trackers_stay_on_a_target_the_adaptive_ones_lose():
    plain_ivt, _ = _run(ivt, corrected=False)
    plain_lsst, _ = _run(lsst, corrected=False)
    # the adaptive appearance learns the look-alike while passing under it: IVT stays on it,
    # LSST ends several pixels off
    assert plain_ivt[-20:].mean() > 20.0
    assert plain_lsst[-20:].mean() > 3.0
    for make in (ivt, lsst):
        err, refused = _run(make, corrected=True)
        assert err.max() < 4.0 and err[-20:].mean() < 1.0
        # while the occluder covers the target the first template disagrees: no update then
        assert 10 <= refused <= 80


def test_shift_to_moves_the_answer_and_particles_but_not_the_appearance():
    frames, truth = _occluder_scene(n=3)
    tr = lsst(n_particles=60, seed=0)
    tr.init(frames[0], (truth[0][0] - S / 2, truth[0][1] - S / 2, S, S))
    r = tr.track(frames[1])
    before = tr.appearance.copy()
    states = tr._states.copy()
    moved = tr.shift_to(frames[1], r, (r.center[0] + 2.0, r.center[1] - 1.0))
    assert moved.center == pytest.approx((r.center[0] + 2.0, r.center[1] - 1.0))
    assert moved.box[2:] == pytest.approx(r.box[2:])
    assert moved.sample is not None and moved.sample.shape == r.sample.shape
    np.testing.assert_allclose(tr._states[:, 0:2], states[:, 0:2] + [2.0, -1.0])
    np.testing.assert_array_equal(tr.appearance, before)
    with pytest.raises(VisionInputError):
        tr.shift_to(frames[1], r, (np.nan, 0.0))
