"""IVT, LSST and the MIL wrapper on a synthetic translating patch with known truth (with and
without an occluder), determinism, the track/learn split, priors, masks and the histogram."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from edge.vision import (
    MilTracker,
    Prior,
    TrackerStateError,
    VisionInputError,
    compare_histograms,
    histogram,
    ivt,
    lsst,
    single_thread,
)
from edge.vision.particles import affine_matrices, state_from_box, warp_batch

single_thread()

H, W = 180, 240
SIZE = 36


def _texture(rng: np.random.Generator, h: int, w: int, blur: float) -> np.ndarray:
    t = cv2.GaussianBlur(rng.standard_normal((h, w)).astype(np.float32), (0, 0), blur)
    t = (t - t.min()) / (t.max() - t.min())
    return t


def _scene(n: int, occlude: bool, seed: int = 7,
           tgt_blur: float = 2.0) -> tuple[list[np.ndarray], list[tuple]]:
    """A textured target gliding over a textured background; the box truth per frame.

    With ``occlude``, a dark bar covers the middle third of the target's rows on frames 12-22.
    """
    rng = np.random.default_rng(seed)
    bg = _texture(rng, H, W, 2.5) * 110 + 10
    tgt = _texture(rng, SIZE, SIZE, tgt_blur) * 110 + 140
    frames, truth = [], []
    for k in range(n):
        x, y = 60.0 + 1.6 * k, 50.0 + 0.8 * k
        img = bg.copy()
        # Sub-pixel placement: warp the target into place.
        m = np.float32([[1, 0, x], [0, 1, y]])
        layer = cv2.warpAffine(tgt, m, (W, H), flags=cv2.INTER_LINEAR)
        cover = cv2.warpAffine(np.ones_like(tgt), m, (W, H), flags=cv2.INTER_LINEAR)
        img = img * (1 - cover) + layer * cover
        if occlude and 12 <= k <= 22:
            img[int(y) + 12:int(y) + 24, int(x) - 8:int(x) + SIZE + 8] = 10.0
        img += rng.normal(0, 2.0, img.shape)
        frames.append(np.clip(img, 0, 255).astype(np.uint8))
        truth.append((x - 0.5, y - 0.5, float(SIZE), float(SIZE)))
    return frames, truth


def _run(tracker, frames, truth, **kw) -> np.ndarray:
    tracker.init(frames[0], truth[0])
    errs = []
    for f, t in zip(frames[1:], truth[1:], strict=True):
        r = tracker.update(f, **kw)
        errs.append(np.hypot(r.center[0] - (t[0] + t[2] / 2), r.center[1] - (t[1] + t[3] / 2)))
    return np.array(errs)


@pytest.mark.parametrize("make", [ivt, lsst], ids=["ivt", "lsst"])
def test_follows_a_translating_patch(make) -> None:
    frames, truth = _scene(30, occlude=False)
    errs = _run(make(n_particles=200), frames, truth)
    assert errs.mean() < 1.5, errs
    assert errs.max() < 4.0, errs


def test_mil_follows_a_translating_patch() -> None:
    # OpenCV MIL's Haar features lose the fine random texture; give it blobs.
    frames, truth = _scene(15, occlude=False, tgt_blur=5.0)
    errs = _run(MilTracker(), frames, truth)
    assert errs.mean() < 4.0, errs


def test_lsst_rides_through_an_occluder_and_flags_it() -> None:
    frames, truth = _scene(34, occlude=True)
    tr = lsst(n_particles=200)
    tr.init(frames[0], truth[0])
    errs, occ = [], []
    for f, t in zip(frames[1:], truth[1:], strict=True):
        r = tr.update(f)
        errs.append(np.hypot(r.center[0] - (t[0] + t[2] / 2), r.center[1] - (t[1] + t[3] / 2)))
        occ.append(r.occlusion)
    errs_a, occ_a = np.array(errs), np.array(occ)
    assert errs_a.mean() < 2.0, errs_a
    assert errs_a[-5:].max() < 3.0, errs_a  # still on target after the occluder left
    # Frames 12-22 (indices 11-21 here) are a third covered; the others nearly clean.
    assert occ_a[12:21].mean() > 0.25, occ_a
    assert np.median(occ_a[:10]) < 0.1, occ_a


def test_lsst_does_not_learn_the_occluder_ivt_does() -> None:
    frames, truth = _scene(24, occlude=True)  # ends just after the occluder leaves
    bars = {}
    for tr in (lsst(n_particles=200), ivt(n_particles=200)):
        tr.init(frames[0], truth[0])
        clean = tr.appearance[12:24].mean()
        for f in frames[1:]:
            tr.update(f)
        bars[tr.name] = (clean, tr.appearance[12:24].mean())
    # The bar rows of LSST's mean appearance keep the target (occluded pixels are replaced by
    # the reconstruction); IVT's mean has absorbed part of the dark bar.
    assert abs(bars["lsst"][1] - bars["lsst"][0]) < 0.05, bars
    assert bars["ivt"][0] - bars["ivt"][1] > 0.15, bars


@pytest.mark.parametrize("make", [ivt, lsst], ids=["ivt", "lsst"])
def test_same_seed_same_result_other_seed_differs(make) -> None:
    frames, truth = _scene(12, occlude=False)
    runs = []
    for seed in (5, 5, 6):
        tr = make(n_particles=100, seed=seed)
        tr.init(frames[0], truth[0])
        runs.append([tr.update(f).state for f in frames[1:]])
    assert runs[0] == runs[1]
    assert runs[0] != runs[2]
    # init() resets the generator: a tracker reused from the start repeats itself.
    tr = make(n_particles=100, seed=5)
    for _ in range(2):
        tr.init(frames[0], truth[0])
        again = [tr.update(f).state for f in frames[1:]]
        assert again == runs[0]


def test_track_without_learn_keeps_the_appearance() -> None:
    frames, truth = _scene(20, occlude=False)
    tr = ivt(n_particles=100)
    tr.init(frames[0], truth[0])
    before = tr.appearance.copy()
    rank = tr.model.rank
    for f in frames[1:]:
        r = tr.track(f)
    np.testing.assert_array_equal(tr.appearance, before)
    assert tr.model.rank == rank
    for _ in range(5):
        tr.learn(frames[-1], r)  # five learns make one batch
    assert not np.array_equal(tr.appearance, before)
    assert tr.model.rank > rank


@pytest.mark.parametrize("make", [ivt, lsst], ids=["ivt", "lsst"])
def test_an_appearance_snapshot_is_put_back_whole_and_learning_leaves_it_alone(make) -> None:
    frames, truth = _scene(20, occlude=False)
    tr = make(n_particles=100)
    tr.init(frames[0], truth[0])
    snap = tr.appearance_snapshot()
    first, rank = tr.appearance.copy(), tr.model.rank
    for f in frames[1:13]:
        tr.update(f)  # 12 learns: two batches in the model, two samples queued
    learnt = tr.appearance.copy()
    assert not np.array_equal(learnt, first) and tr.model.rank > rank
    tr.restore_appearance(snap)
    np.testing.assert_array_equal(tr.appearance, first)
    assert tr.model.rank == rank
    for f in frames[13:]:
        tr.update(f)  # learning again changes the tracker, not the snapshot it came from
    tr.restore_appearance(snap)
    np.testing.assert_array_equal(tr.appearance, first)
    r = tr.track(frames[-1])  # and it still tracks the target from where the search stands
    t = truth[-1]
    assert np.hypot(r.center[0] - (t[0] + t[2] / 2), r.center[1] - (t[1] + t[3] / 2)) < 3.0


def test_prior_pulls_the_search_and_relocate_moves_it() -> None:
    frames, truth = _scene(20, occlude=False)
    tr = lsst(n_particles=200, sigma_xy_px=1.0)
    tr.init(frames[0], truth[0])
    # Jump: skip ahead 12 frames (~21 px); tight dynamics alone cannot follow, the prior can.
    t = truth[12]
    r = tr.track(frames[12], prior=Prior((t[0] + t[2] / 2 + 1, t[1] + t[3] / 2 - 1), 3.0))
    assert np.hypot(r.center[0] - (t[0] + 18), r.center[1] - (t[1] + 18)) < 2.0
    tr2 = ivt(n_particles=200, sigma_xy_px=1.0)
    tr2.init(frames[0], truth[0])
    tr2.relocate(truth[12])
    r2 = tr2.track(frames[12])
    assert np.hypot(r2.center[0] - (t[0] + 18), r2.center[1] - (t[1] + 18)) < 2.0


def test_mask_steers_particles_to_foreground() -> None:
    frames, truth = _scene(3, occlude=False)
    tr = ivt(n_particles=200, sigma_xy_px=8.0)
    tr.init(frames[0], truth[0])
    t = truth[1]
    mask = np.zeros((H, W), np.uint8)
    mask[int(t[1]):int(t[1] + t[3]), int(t[0]):int(t[0] + t[2])] = 255
    r = tr.track(frames[1], mask=mask)
    assert abs(r.center[0] - (t[0] + 18)) < 2 and abs(r.center[1] - (t[1] + 18)) < 2
    with pytest.raises(VisionInputError, match="mask"):
        tr.track(frames[1], mask=mask[:10])


def test_result_fields_and_histogram_eq2() -> None:
    frames, truth = _scene(3, occlude=False)
    for tr in (ivt(n_particles=50), lsst(n_particles=50), MilTracker()):
        tr.init(frames[0], truth[0])
        r = tr.update(frames[1])
        assert r.template.shape == (32, 32) and r.template.dtype == np.float32
        assert 0.0 <= r.confidence <= 1.0
        assert r.histogram.shape == (32,) and abs(float(r.histogram.sum()) - 1) < 1e-5
        x, y, w, h = r.box
        assert r.center == pytest.approx((x + w / 2, y + h / 2))
    h1 = histogram(np.full((32, 32), 0.2, np.float32))
    h2 = histogram(np.full((32, 32), 0.8, np.float32))
    assert compare_histograms(h1, h1) == 0.0
    # Eq. 2 by hand: sum over bins of (H1 - H2)^2 / H1 where H1 > 0.
    mask = h1 > 0
    expected = float((((h1 - h2) ** 2)[mask] / h1[mask]).sum())
    assert compare_histograms(h1, h2) == pytest.approx(expected)
    assert compare_histograms(h1, h2) > 0.5


def test_bad_use_raises() -> None:
    frames, truth = _scene(2, occlude=False)
    tr = ivt()
    with pytest.raises(TrackerStateError):
        tr.track(frames[0])
    with pytest.raises(VisionInputError, match="box"):
        tr.init(frames[0], (1, 2, 0, 5))
    tr.init(frames[0], truth[0])
    with pytest.raises(VisionInputError, match="frame"):
        tr.track(frames[0][:50])
    with pytest.raises(VisionInputError):
        tr.track(frames[0].astype(np.float64))  # type: ignore[arg-type]
    other = lsst()
    other.init(frames[0], truth[0])
    with pytest.raises(TrackerStateError):
        tr.learn(frames[1], other.track(frames[1]))
    with pytest.raises(VisionInputError):
        Prior((1.0, 2.0), 0.0)


def test_warp_matches_the_geometry() -> None:
    # A linear ramp image: the sampled patch must be the ramp at the warped coordinates.
    yy, xx = np.mgrid[0:100, 0:120].astype(np.float32)
    img = (0.003 * xx + 0.002 * yy).astype(np.float32)
    st = np.array([state_from_box((30.0, 20.0, 40.0, 48.0), 32)])
    st[0, 3] = 0.1  # rotation
    patch = warp_batch(img, st, 32)[0]
    c = np.arange(32) - 15.5
    v, u = np.meshgrid(c, c, indexing="ij")
    a = affine_matrices(st)[0]
    x = st[0, 0] + a[0, 0] * u + a[0, 1] * v
    y = st[0, 1] + a[1, 0] * u + a[1, 1] * v
    np.testing.assert_allclose(patch, (0.003 * x + 0.002 * y).ravel(), atol=1e-4)


def test_single_thread_finds_the_bundled_blas() -> None:
    import glob
    import os

    libs = os.path.join(os.path.dirname(os.path.dirname(np.__file__)), "numpy.libs")
    if not glob.glob(os.path.join(libs, "*openblas*.so*")):
        pytest.skip("this numpy has no bundled OpenBLAS (a system BLAS: nothing to find)")
    assert single_thread() is True


def test_search_stays_on_the_frame() -> None:
    rng = np.random.default_rng(2)
    frames = [rng.integers(0, 255, (H, W), dtype=np.uint8) for _ in range(15)]
    tr = lsst(n_particles=100, sigma_xy_px=40.0, sigma_log_scale=0.3)
    tr.init(frames[0], (5.0, 5.0, 20.0, 20.0))
    for f in frames[1:]:
        r = tr.update(f)
        assert 0 <= r.center[0] <= W - 1 and 0 <= r.center[1] <= H - 1
        assert 4.0 <= r.box[2] <= max(H, W) + 1e-6
