"""Clock-fit accuracy under jitter, skew and wrap-around; reboots; offline refit."""

from __future__ import annotations

import json

import numpy as np
import pytest

from drivers.sim.node_clock import LinkParams, NodeClock, NodeClockParams, simulate_sync
from edge.clock import (
    ClockFit,
    ClockFitParams,
    ClockSync,
    SyncExchange,
    fit_exchanges,
    refit,
    unwrap_u32,
)

U32 = 1 << 32


def test_unwrap_u32() -> None:
    assert unwrap_u32(5, 10) == 5
    assert unwrap_u32(U32 - 5, 10) == -5
    assert unwrap_u32(3, U32 - 2) == U32 + 3
    assert unwrap_u32(U32 - 1, 3 * U32 + 7) == 3 * U32 - 1
    assert unwrap_u32(7, 5 * U32 + 7) == 5 * U32 + 7


def test_exchange_round_trip_and_rtt() -> None:
    ex = SyncExchange(boot=2, host_t1_ns=1_000_000, node_t2_us=U32 - 10, node_t3_us=20,
                      host_t4_ns=1_000_000 + 1_030_000)
    assert ex.node_turnaround_us == 30
    assert ex.rtt_ns == 1_000_000
    assert SyncExchange.from_dict(ex.to_dict()) == ex


@pytest.mark.parametrize("skew", [-100.0, -37.0, 0.0, 50.0, 100.0])
def test_fit_accuracy_with_1ms_jitter(skew: float) -> None:
    r = simulate_sync(60.0, skew_ppm=skew, seed=int(skew) + 500)
    err_us = r.errors_ns / 1000
    assert np.sqrt(np.mean(err_us**2)) < 100.0
    assert np.percentile(np.abs(err_us), 99) < 300.0
    steady = err_us[r.probe_t_s > 15]
    assert np.sqrt(np.mean(steady**2)) < 50.0
    fit = r.fits[-1]
    assert fit is not None and fit.skew_fitted
    assert abs(fit.skew_ppm - skew) < 5.0
    assert fit.residual_rms_ns > 0


def test_wraps_around_inside_the_run() -> None:
    # the node clock starts 20 s before its u32 wrap
    r = simulate_sync(40.0, skew_ppm=80.0, offset_us=U32 - 20_000_000, seed=3)
    assert np.max(np.abs(r.errors_ns)) < 1_000_000
    assert np.sqrt(np.mean((r.errors_ns / 1000) ** 2)) < 100.0


def test_exact_without_jitter() -> None:
    link = LinkParams(base_us=300.0, jitter_us=1e-9, turnaround_us=(50.0, 50.0))
    r = simulate_sync(30.0, skew_ppm=-60.0, link=link, node_jitter_us=0.0, seed=4)
    assert np.max(np.abs(r.errors_ns[r.probe_t_s > 3])) < 5_000  # 1 us quantisation, 5 us bound


def test_prefers_fast_exchanges_over_slow_ones() -> None:
    """Heavy one-sided delays on most exchanges (a host that reads late) must not bias the fit."""
    rng = np.random.default_rng(9)
    clock = NodeClock(NodeClockParams(12345, 30.0), 0, rng)
    sync = ClockSync()
    for i in range(200):
        t1 = int(i * 0.25e9)
        late = 0 if i % 10 == 0 else int(rng.uniform(2e6, 8e6))  # 90 % are read 2-8 ms late
        t2 = clock.node_u32(t1 + 200_000, jitter=False)
        t3 = clock.node_u32(t1 + 250_000, jitter=False)
        fit = sync.add(SyncExchange(0, t1, t2, t3, t1 + 450_000 + late))
    assert fit is not None
    t = int(49e9)
    assert abs(fit.map_u32(clock.node_u32(t, jitter=False)) - t) < 20_000


def test_reboot_by_boot_count_and_by_clock_jump() -> None:
    r = simulate_sync(20.0, skew_ppm=20.0, seed=5)
    sync = ClockSync()
    for ex in r.exchanges:
        sync.add(ex)
    assert sync.resets == 0
    base = r.exchanges[-1].host_t4_ns + 10**9
    # a reboot the driver reports: boot count 1, node clock restarted near 0
    sync.add(SyncExchange(1, base, 1000, 1010, base + 500_000))
    assert sync.resets == 1 and sync.fit is not None and sync.fit.boot == 1
    assert not sync.fit.skew_fitted and abs(sync.fit.skew_ppm - 20.0) < 3.0  # same crystal
    assert abs(sync.fit.map_u32(1005) - (base + 250_000)) < 100_000
    # an unseen reboot: same boot count, the clock is 5 s behind where the fit expects it
    base += 6 * 10**9
    sync.add(SyncExchange(1, base, 50, 60, base + 500_000))
    assert sync.resets == 2
    assert abs(sync.fit.map_u32(55) - (base + 250_000)) < 100_000


def test_offline_refit_reproduces_the_live_fits() -> None:
    r = simulate_sync(20.0, skew_ppm=-45.0, seed=6)
    logged = [json.loads(json.dumps(ex.to_dict())) for ex in r.exchanges]  # as a log has them
    assert refit([SyncExchange.from_dict(d) for d in logged]) == r.fits
    last = r.fits[-1]
    assert last is not None
    assert ClockFit.from_dict(json.loads(json.dumps(last.to_dict()))) == last


def test_midpoint_method_is_available_and_worse_than_envelope() -> None:
    env = simulate_sync(40.0, skew_ppm=50.0, seed=7)
    mid = simulate_sync(40.0, skew_ppm=50.0, seed=7, params=ClockFitParams(method="midpoint"))
    rms = [float(np.sqrt(np.mean(x.errors_ns[x.probe_t_s > 15] ** 2))) for x in (env, mid)]
    assert rms[0] < rms[1] < 300_000


def test_bad_params_are_rejected() -> None:
    with pytest.raises(ValueError, match="method"):
        ClockFitParams(method="magic")
    with pytest.raises(ValueError, match="best_fraction"):
        ClockFitParams(best_fraction=0)
    with pytest.raises(ValueError, match="slope_every"):
        ClockFitParams(slope_every=0)


def test_slope_search_every_8th_exchange_costs_no_accuracy(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """With slope_every=8 the slope is searched on every exchange while the window spans under
    10 s, then on every 8th (offset refitted on each): about as accurate as searching on every
    exchange, with far fewer searches."""
    import edge.clock as C

    calls = [0]
    real = C._max_margin_slope

    def counting(*a: object) -> float:
        calls[0] += 1
        return real(*a)  # type: ignore[arg-type]

    monkeypatch.setattr(C, "_max_margin_slope", counting)
    every = simulate_sync(60.0, skew_ppm=70.0, seed=11, params=ClockFitParams(slope_every=1))
    n_every, calls[0] = calls[0], 0
    sparse = simulate_sync(60.0, skew_ppm=70.0, seed=11)
    assert ClockFitParams().slope_every == 8
    n_ex = len(sparse.exchanges)
    assert n_every >= n_ex - 40  # (the first ~2 s of exchanges span too little for a slope)
    dense = sum(1 for e in sparse.exchanges
                if e.host_t4_ns - sparse.exchanges[0].host_t4_ns < 10.5e9)
    assert calls[0] < dense + (n_ex - dense) / 8 + 2
    rms = [float(np.sqrt(np.mean(x.errors_ns[x.probe_t_s > 15] ** 2))) for x in (every, sparse)]
    assert rms[1] < 1.2 * rms[0] + 2_000  # ns
    assert sparse.fits[-1] is not None and sparse.fits[-1].skew_fitted
    assert abs(sparse.fits[-1].skew_ppm - 70.0) < 5.0


def test_slope_search_on_the_binding_exchanges_equals_the_search_on_all() -> None:
    """_max_margin_slope keeps only the exchanges whose bound can bind somewhere in the slope
    range: the slope found is the one the same grid search over every exchange finds."""
    import edge.clock as C

    def brute(x2: np.ndarray, x3: np.ndarray, t1: np.ndarray, t4: np.ndarray) -> float:
        lo, hi = 1000.0 / (1 + 1e-3), 1000.0 / (1 - 1e-3)
        best = (lo + hi) / 2
        for _ in range(6):
            s = (lo + (hi - lo) * np.linspace(0.0, 1.0, 33))[:, None]
            m = (t4[None] - s * x3[None]).min(axis=1) - (t1[None] - s * x2[None]).max(axis=1)
            k = int(m.argmax())
            best = float(s[k, 0])
            lo, hi = float(s[max(k - 1, 0), 0]), float(s[min(k + 1, 32), 0])
        return best

    rng = np.random.default_rng(9)
    for _ in range(20):
        n = int(rng.integers(5, 200))
        x = np.sort(rng.uniform(-2e7, 2e7, n))  # node us around the reference
        skew = 1000.0 / (1 + rng.uniform(-200e-6, 200e-6))
        d1, d2 = rng.exponential(3e5, n) + 1e5, rng.exponential(3e5, n) + 1e5
        t1 = skew * x - d1
        t4 = skew * (x + 50.0) + d2
        x2, x3 = x, x + 50.0
        assert C._max_margin_slope(x2, x3, t1, t4, 1000.0) == pytest.approx(
            brute(x2, x3, t1, t4), abs=1e-9)
        assert len(C._undominated(t1 - 999.0 * x2, t1 - 1001.0 * x2)) < n or n < 8


def test_window_array_tracks_the_window_exactly() -> None:
    """ClockSync's cached int64 rows of the window give the same fit as the window's exchanges
    listed afresh, through the max_exchanges cap, the time-window expiry, compaction of the
    buffer and a reset (reboot)."""
    params = ClockFitParams(max_exchanges=16, window_s=5.0, slope_every=3)
    cs = ClockSync(params)
    rng = np.random.default_rng(5)
    t = 1_000_000_000
    boot = 1
    for i in range(300):
        t += int(rng.integers(50_000_000, 400_000_000))
        node = (t // 1000 * 1_000_050 // 1_000_000 + 17) % (1 << 32)
        if i == 150:
            boot = 2
        ex = SyncExchange(boot, t, node + int(rng.integers(0, 900)), node + 1000,
                          t + 1_100_000 + int(rng.integers(0, 2_000_000)))
        prior = cs.fit.slope_ns_per_us if cs.fit is not None else None
        fit = cs.add(ex)
        pts = [(p.ex.host_t1_ns, p.t2_us, p.t3_us, p.ex.host_t4_ns) for p in cs._window]
        assert cs._rows[cs._lo:cs._hi].tolist() == [list(r) for r in pts]
        assert fit is not None and fit.n_window == len(pts)
        if prior is not None and fit.skew_fitted:
            again = fit_exchanges(pts, params, cs.boot, fit.slope_ns_per_us, ex.host_t4_ns,
                                  search_slope=False)
            assert again is not None and again.host_ref_ns == fit.host_ref_ns
