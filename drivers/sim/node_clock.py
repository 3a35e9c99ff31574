"""An imperfect node clock and a simulated time-sync link (pure; seeded; for the virtual node,
the tests and the ``bench proto`` clock-sync figures).

The node clock is a free-running u32 microsecond counter: ``node_us = offset_us + (host_ns -
origin_ns) * (1 + skew_ppm * 1e-6) / 1000`` (+ timestamp jitter), wrapping at 2**32. A crystal of
+-50 ppm (typical for the boards' 32 MHz crystals over temperature) gains or loses 50 us per
second; the model has no drift of the skew itself (temperature) and no quantisation beyond 1 us.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from edge.clock import ClockFit, ClockFitParams, ClockSync, SyncExchange

U32 = 1 << 32


@dataclass(frozen=True, slots=True)
class NodeClockParams:
    """offset_us: node clock at the origin; skew_ppm: rate error (+ = fast);
    jitter_us: standard deviation of the noise on each timestamp the firmware takes."""

    offset_us: int = 0
    skew_ppm: float = 0.0
    jitter_us: float = 0.0

    def __post_init__(self) -> None:
        if abs(self.skew_ppm) > 1000 or self.jitter_us < 0:
            raise ValueError(f"skew {self.skew_ppm} ppm must be within +-1000, jitter >= 0")


class NodeClock:
    """Maps host ``monotonic_ns`` to the node's raw u32 us clock and back (ground truth)."""

    def __init__(self, params: NodeClockParams, origin_ns: int,
                 rng: np.random.Generator | None = None) -> None:
        self.params = params
        self.origin_ns = origin_ns
        self._rate = 1.0 + params.skew_ppm * 1e-6
        self._rng = rng or np.random.default_rng(0)

    def node_us_unwrapped(self, host_ns: int, jitter: bool = True) -> int:
        t = self.params.offset_us + (host_ns - self.origin_ns) * self._rate / 1000.0
        if jitter and self.params.jitter_us > 0:
            t += float(self._rng.normal(0.0, self.params.jitter_us))
        return math.floor(t)

    def node_u32(self, host_ns: int, jitter: bool = True) -> int:
        return self.node_us_unwrapped(host_ns, jitter) % U32

    def host_ns(self, node_us_unwrapped: float) -> int:
        """True host time at which the (jitter-free) node clock read ``node_us_unwrapped``."""
        return self.origin_ns + round((node_us_unwrapped - self.params.offset_us) * 1000.0
                                      / self._rate)


@dataclass(frozen=True, slots=True)
class LinkParams:
    """One-way delay = base_us + an exponential of mean jitter_us, independently per direction
    (heavy-ish tail: USB and Bluetooth scheduling); node turnaround uniform in turnaround_us."""

    base_us: float = 100.0
    jitter_us: float = 1000.0
    turnaround_us: tuple[float, float] = (20.0, 200.0)


@dataclass(frozen=True, slots=True)
class SyncSimResult:
    """errors_ns: estimated minus true host time of each probe sample (with the fit the driver
    had at that moment); exchanges: the raw log; fits: the fit after each exchange."""

    errors_ns: np.ndarray
    probe_t_s: np.ndarray
    exchanges: list[SyncExchange]
    fits: list[ClockFit | None]


def simulate_sync(duration_s: float, *, skew_ppm: float = 50.0, offset_us: int = 3_000_000_000,
                  period_s: float = 0.25, burst: int = 8, link: LinkParams | None = None,
                  warmup_s: float = 5.0, warmup_period_s: float = 0.1,
                  probe_hz: float = 225.0, params: ClockFitParams | None = None,
                  seed: int = 0, node_jitter_us: float = 2.0) -> SyncSimResult:
    """Simulate SYNC exchanges every ``period_s`` (after a fast burst of ``burst``) over a link
    with random delays (every ``warmup_period_s`` during the first ``warmup_s``), fit them with
    :class:`ClockSync`, and measure the mapping error at
    ``probe_hz`` sample times. The offset starts near the u32 wrap so wrap-around is exercised."""
    link = link or LinkParams()
    rng = np.random.default_rng(seed)
    origin = 10**12
    clock = NodeClock(NodeClockParams(offset_us, skew_ppm, node_jitter_us), origin, rng)
    sync = ClockSync(params)
    times = [0.01 * i for i in range(burst)]
    if warmup_s > 0:
        times += list(np.arange(times[-1] + warmup_period_s, warmup_s, warmup_period_s))
    times += list(np.arange(times[-1] + period_s, duration_s, period_s))
    exchanges: list[SyncExchange] = []
    fits: list[ClockFit | None] = []
    fit_at: list[tuple[int, ClockFit | None]] = []
    for t in times:
        t1 = origin + int(t * 1e9)
        up = (link.base_us + rng.exponential(link.jitter_us)) * 1000
        turn = rng.uniform(*link.turnaround_us) * 1000
        down = (link.base_us + rng.exponential(link.jitter_us)) * 1000
        t2 = clock.node_u32(t1 + int(up))
        t3 = clock.node_u32(t1 + int(up + turn))
        t4 = t1 + int(up + turn + down)
        ex = SyncExchange(0, t1, t2, t3, t4)
        exchanges.append(ex)
        fit = sync.add(ex)
        fits.append(fit)
        fit_at.append((t4, fit))
    # probes: sample timestamps, mapped with the newest fit available when they arrive
    probe_t = np.arange(times[burst - 1] + 0.05, duration_s, 1.0 / probe_hz)
    errs = np.empty(len(probe_t))
    j = 0
    for i, t in enumerate(probe_t):
        host_true = origin + int(t * 1e9)
        while j + 1 < len(fit_at) and fit_at[j + 1][0] <= host_true:
            j += 1
        fit = fit_at[j][1]
        assert fit is not None
        node = clock.node_u32(host_true)
        errs[i] = fit.map_u32(node) - host_true
    return SyncSimResult(errs, probe_t, exchanges, fits)
