"""Clock synchronisation: map a node's u32 microsecond clock to the host's ``monotonic_ns``.

Pure code (no clocks read, no I/O). The driver records one :class:`SyncExchange` per SYNC_REQ /
SYNC_RESP round trip and feeds it to a :class:`ClockSync`, which keeps a sliding window of
exchanges and fits ``host_ns = host_ref_ns + slope * (node_us - node_ref_us)`` to the exchange
exchanges. The default fit uses the exchanges with the shortest delays: it keeps the line inside
the causality bounds of every exchange (request received after it was sent, response sent before
it arrived) with the largest equal margin, so only the fastest exchanges in each direction decide
it; slow round trips cannot pull it (the minimum-delay / convex-hull method of clock
synchronisation). What no two-way method can see is a constant asymmetry of the link's minimum
delays: it biases the offset by half the difference. The result is a frozen :class:`ClockFit`.

Public API (used by the serial driver, the recorder and offline refits):

- :class:`SyncExchange` the raw four timestamps of one exchange (log these; ``to_dict`` /
  ``from_dict`` give a JSON-ready form).
- :class:`ClockFitParams` the fit's parameters; :class:`ClockFit` one fit result.
- :class:`ClockSync` the state: ``add(exchange) -> ClockFit | None``, ``fit``, ``reset(boot)``,
  ``to_host_ns(t_u32)``.
- :func:`fit_exchanges` one fit from a list of exchanges; :func:`refit` replays a log.
- :func:`unwrap_u32` u32 wrap-around (every 2**32 us = 71.6 min).

Node reboots: every exchange carries the node's ``boot`` (the INFO ``boot_count``); a new value
starts a new window. A jump of the node clock against the current fit by more than
``reboot_jump_us`` (a reboot the driver has not seen yet) also starts a new window.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

U32 = 1 << 32
_HALF = 1 << 31


def unwrap_u32(t_u32: int, near_us: int) -> int:
    """The integer congruent to ``t_u32`` modulo 2**32 closest to ``near_us`` (unwrapped us).

    Valid while the true value is within 2**31 us (35.8 min) of ``near_us``.
    """
    return near_us + ((t_u32 - near_us + _HALF) % U32) - _HALF


@dataclass(frozen=True, slots=True)
class SyncExchange:
    """One time-sync round trip, as measured (raw, for logs and offline refits).

    ``host_t1_ns`` host monotonic time the request was written, ``node_t2_us`` / ``node_t3_us``
    the node's raw u32 receive / send times, ``host_t4_ns`` host time the response was read;
    ``boot`` the node's boot count.
    """

    boot: int
    host_t1_ns: int
    node_t2_us: int
    node_t3_us: int
    host_t4_ns: int

    @property
    def node_turnaround_us(self) -> int:
        return (self.node_t3_us - self.node_t2_us) % U32

    @property
    def rtt_ns(self) -> int:
        """Round trip minus the node's turnaround, ns (the link's two-way delay)."""
        return (self.host_t4_ns - self.host_t1_ns) - self.node_turnaround_us * 1000

    def to_dict(self) -> dict[str, int]:
        # field by field: dataclasses.asdict deep-copies, and this runs after every exchange
        return {k: getattr(self, k) for k in _EXCHANGE_FIELDS}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SyncExchange:
        return cls(int(d["boot"]), int(d["host_t1_ns"]), int(d["node_t2_us"]),
                   int(d["node_t3_us"]), int(d["host_t4_ns"]))


@dataclass(frozen=True, slots=True)
class ClockFitParams:
    """Fit parameters.

    window_s: exchanges older than this (host time) leave the window.
    max_exchanges: hard cap on the window length.
    best_fraction: the fraction of the window with the lowest round trip that the midpoint
        method fits (and that the residual is computed on).
    min_used: fit at least this many exchanges (when the window has them).
    min_span_s: below this node-time span of the used exchanges only the offset is fitted and
        the slope is kept from the previous fit (or nominal), since a skew from a short span is
        mostly noise.
    max_rtt_ms: exchanges with a longer two-way delay are ignored (a stalled link).
    reboot_jump_us: a node clock jump against the fit larger than this starts a new window.
    method: ``"envelope"`` (minimum-delay bounds, default) or ``"midpoint"`` (see
        :func:`fit_exchanges`).
    max_skew_ppm: the slope search range of the envelope method.
    slope_every: search the slope (the envelope method's costly part, ~0.5 ms) on every
        ``slope_every``-th exchange only; in between the line keeps the current fit's slope
        and only its offset is refitted to every exchange in the window. A crystal's skew
        drifts with temperature over minutes, so at 4 exchanges/s a slope 2 s old is as good
        (1 = search on every exchange). While the window spans less than 10 s (after a start
        or reboot: its span, and so the slope, still improves fast) the slope is searched on
        every exchange.
    """

    window_s: float = 40.0
    max_exchanges: int = 256
    best_fraction: float = 0.25
    min_used: int = 4
    min_span_s: float = 2.0
    max_rtt_ms: float = 100.0
    reboot_jump_us: int = 2_000_000
    method: str = "envelope"
    max_skew_ppm: float = 1000.0
    slope_every: int = 8

    def __post_init__(self) -> None:
        if self.method not in ("envelope", "midpoint"):
            raise ValueError(f"method must be 'envelope' or 'midpoint', got {self.method!r}")
        if not 0 < self.best_fraction <= 1:
            raise ValueError(f"best_fraction must be in (0, 1], got {self.best_fraction}")
        if self.window_s <= 0 or self.max_exchanges < 1 or self.min_used < 1:
            raise ValueError("window_s, max_exchanges and min_used must be positive")
        if self.slope_every < 1:
            raise ValueError(f"slope_every must be >= 1, got {self.slope_every}")


@dataclass(frozen=True, slots=True)
class ClockFit:
    """host_ns = host_ref_ns + slope_ns_per_us * (node_us - node_ref_us), node_us unwrapped.

    ``skew_ppm`` is how fast the node clock runs against the host's (+50 = node gains 50 us per
    second). ``offset_ns`` = host time minus node time (x1000) at the reference point.
    ``residual_rms_ns`` is the RMS distance of the used exchange midpoints from the line;
    ``rtt_min_ns`` / ``rtt_max_used_ns`` the round-trip range of the used exchanges;
    ``t_fit_ns`` the host receive time of the newest exchange in the window.
    """

    boot: int
    node_ref_us: int
    host_ref_ns: int
    slope_ns_per_us: float
    residual_rms_ns: float
    n_used: int
    n_window: int
    rtt_min_ns: int
    rtt_max_used_ns: int
    t_fit_ns: int
    skew_fitted: bool

    @property
    def skew_ppm(self) -> float:
        return (1000.0 / self.slope_ns_per_us - 1.0) * 1e6

    @property
    def offset_ns(self) -> int:
        return self.host_ref_ns - self.node_ref_us * 1000

    def to_host_ns(self, node_us: int) -> int:
        """Host monotonic ns of an unwrapped node time (us)."""
        return self.host_ref_ns + round(self.slope_ns_per_us * (node_us - self.node_ref_us))

    def map_u32(self, t_u32: int) -> int:
        """Host monotonic ns of a raw u32 node time within 35 min of the fit's reference."""
        return self.to_host_ns(unwrap_u32(t_u32, self.node_ref_us))

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready fields, plus the derived ``skew_ppm`` and ``offset_ns`` for readers."""
        d: dict[str, Any] = {k: getattr(self, k) for k in _FIT_FIELDS}  # scalars: no deep copy
        d["skew_ppm"] = self.skew_ppm
        d["offset_ns"] = self.offset_ns
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ClockFit:
        """Inverse of :meth:`to_dict` (derived keys ignored)."""
        return cls(**{k: d[k] for k in cls.__dataclass_fields__})


_EXCHANGE_FIELDS = tuple(SyncExchange.__dataclass_fields__)
_FIT_FIELDS = tuple(ClockFit.__dataclass_fields__)


@dataclass(frozen=True, slots=True)
class _Point:
    ex: SyncExchange
    t2_us: int  # unwrapped
    t3_us: int  # unwrapped


def _envelope_offset(x2: np.ndarray, x3: np.ndarray, t1: np.ndarray, t4: np.ndarray,
                     slope: float) -> tuple[float, float]:
    """For a fixed slope, the intercept y0 that maximises the smaller one-way delay margin.

    Causality: the request reached the node after it left the host, so
    ``y0 + slope * x2_i - t1_i >= beta`` and the response left before it arrived, so
    ``t4_i - (y0 + slope * x3_i) >= beta``; with equal minimum delays in both directions the
    best y0 is midway between the two bounds. Returns (y0, beta).
    """
    lo = float(np.max(t1 - slope * x2))
    hi = float(np.min(t4 - slope * x3))
    return (lo + hi) / 2.0, (hi - lo) / 2.0


def _undominated(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Indices of the lines (values ``a`` at one end of an interval, ``b`` at the other) that
    are the maximum somewhere on it: a line with another at least as high at both ends (so,
    being lines, everywhere between) never is."""
    order = np.argsort(-a, kind="stable")
    bs = b[order]
    keep = np.ones(len(bs), dtype=bool)
    keep[1:] = bs[1:] > np.maximum.accumulate(bs)[:-1]
    return order[keep]


def _max_margin_slope(x2: np.ndarray, x3: np.ndarray, t1: np.ndarray, t4: np.ndarray,
                      max_skew_ppm: float) -> float:
    """The slope (ns per node us) maximising the envelope margin, which is concave in the slope:
    a 33-point grid over +-max_skew_ppm, zoomed 6 times around the best point (each zoom
    narrows the interval 16-fold, to far below 0.001 ppm), vectorised over the grid."""
    lo = 1000.0 / (1 + max_skew_ppm * 1e-6)
    hi = 1000.0 / (1 - max_skew_ppm * 1e-6)
    best = (lo + hi) / 2
    # Only exchanges whose bound can be the binding one somewhere in [lo, hi] matter (the
    # bounds are lines in the slope): usually a handful of the window's ~160.
    up = _undominated(t1 - lo * x2, t1 - hi * x2)
    dn = _undominated(-(t4 - lo * x3), -(t4 - hi * x3))  # the minimum of the upper bounds
    x2, t1, x3, t4 = x2[up], t1[up], x3[dn], t4[dn]
    x2c, t1c, x3c, t4c = x2[None, :], t1[None, :], x3[None, :], t4[None, :]
    for _ in range(6):
        s = (lo + (hi - lo) * _GRID)[:, None]
        margin = (t4c - s * x3c).min(axis=1) - (t1c - s * x2c).max(axis=1)
        k = int(margin.argmax())
        best = float(s[k, 0])
        lo, hi = float(s[max(k - 1, 0), 0]), float(s[min(k + 1, 32), 0])
    return best


_GRID = np.linspace(0.0, 1.0, 33)


def fit_exchanges(points: Iterable[tuple[int, int, int, int]], params: ClockFitParams,
                  boot: int, prior_slope: float = 1000.0, t_fit_ns: int = 0, *,
                  search_slope: bool = True) -> ClockFit | None:
    """Fit one line to exchanges given as (t1_ns, t2_us, t3_us, t4_ns), node times unwrapped
    (an iterable of tuples, or an (N, 4) int64 array, which is not modified).

    ``params.method == "envelope"`` (default): the convex-hull / minimum-delay estimate: the line
    that leaves the largest equal margin to the causality bounds of every exchange (the binding
    exchanges are the ones with the shortest delay in one direction; long or stalled round
    trips, and a host that reads the response late, cannot pull it). The slope is found by
    maximising the (concave) margin over +-``max_skew_ppm``. ``"midpoint"``: least squares through
    the midpoints of the ``best_fraction`` of exchanges with the lowest round trip (the NTP-style
    baseline, kept for comparison). Either way, with a node span under ``min_span_s`` only the
    offset is fitted, keeping ``prior_slope`` (ns per node us). ``search_slope=False`` keeps
    ``prior_slope`` although the span would allow a slope fit (it is a fitted slope of this
    window, kept by :class:`ClockSync` between searches: ``skew_fitted`` stays true).

    The residual reported is the RMS of the lowest-round-trip midpoints around the line.
    Returns None when no exchange is usable.
    """
    if isinstance(points, np.ndarray):
        arr = points.astype(np.int64, copy=False)
    else:
        arr = np.array(points if isinstance(points, list) else list(points), dtype=np.int64)
    if not len(arr):
        return None
    rtt = (arr[:, 3] - arr[:, 0]) - (arr[:, 2] - arr[:, 1]) * 1000
    keep = rtt <= params.max_rtt_ms * 1e6
    if not keep.all():
        if not keep.any():
            return None
        arr, rtt = arr[keep], rtt[keep]
    n_window = len(arr)
    k = min(n_window, max(params.min_used, math.ceil(params.best_fraction * n_window)))
    best = np.argsort(rtt, kind="stable")[:k]
    # Work relative to integer references so float64 keeps sub-ns resolution.
    x_ref = int(round(float(np.mean((arr[best, 1] + arr[best, 2]) / 2))))
    y_base = int(arr[best[0], 0])
    x2 = (arr[:, 1] - x_ref).astype(np.float64)
    x3 = (arr[:, 2] - x_ref).astype(np.float64)
    t1 = (arr[:, 0] - y_base).astype(np.float64)
    t4 = (arr[:, 3] - y_base).astype(np.float64)
    xm = (x2 + x3) / 2
    ym = (t1 + t4) / 2
    span_us = float(xm.max() - xm.min())
    fit_slope = n_window >= 2 and span_us >= params.min_span_s * 1e6
    slope = prior_slope
    if params.method == "midpoint":
        xb, yb = xm[best], ym[best]
        if fit_slope and len(best) >= 2:
            dx = xb - xb.mean()
            slope = float(np.dot(dx, yb - yb.mean()) / np.dot(dx, dx))
        else:
            fit_slope = False
        y0 = float(np.mean(yb - slope * xb))
    else:
        if fit_slope and search_slope:
            slope = _max_margin_slope(x2, x3, t1, t4, params.max_skew_ppm)
        y0 = _envelope_offset(x2, x3, t1, t4, slope)[0]
    res = ym[best] - (y0 + slope * xm[best])
    rms = float(np.sqrt(np.mean(res * res)))
    return ClockFit(boot=boot, node_ref_us=x_ref, host_ref_ns=y_base + round(y0),
                    slope_ns_per_us=slope, residual_rms_ns=rms, n_used=int(len(best)),
                    n_window=n_window, rtt_min_ns=int(rtt[best[0]]),
                    rtt_max_used_ns=int(rtt[best[-1]]), t_fit_ns=t_fit_ns,
                    skew_fitted=bool(fit_slope))


#: while the window spans less host time than this the slope is searched on every exchange
_SEARCH_ALWAYS_NS = 10_000_000_000


class ClockSync:
    """Sliding-window clock fit for one node (mutable state; pure: no clocks read)."""

    def __init__(self, params: ClockFitParams | None = None) -> None:
        self.params = params or ClockFitParams()
        self.fit: ClockFit | None = None
        self.boot: int | None = None
        self.resets = 0
        self._window: deque[_Point] = deque(maxlen=self.params.max_exchanges)
        # The window's (t1, t2, t3, t4) rows as int64, rows [_lo, _hi) of _rows, kept in step
        # with _window (building the array from the deque on every exchange cost about a
        # third of a refit)
        self._rows = np.empty((2 * self.params.max_exchanges + 1, 4), np.int64)
        self._lo = self._hi = 0
        self._last_node_us: int | None = None
        self._prior_slope = 1000.0
        self._since_search = 0  # exchanges since the last slope search

    @property
    def exchanges(self) -> list[SyncExchange]:
        """The exchanges in the current window, oldest first."""
        return [p.ex for p in self._window]

    def reset(self, boot: int) -> None:
        """Forget the window (the node rebooted); the next exchanges start a new fit.

        A fitted slope is kept as the prior of the new fit: a reboot restarts the node's
        counter, not its crystal, so the skew stays about the same.
        """
        if self.fit is not None and self.fit.skew_fitted:
            self._prior_slope = self.fit.slope_ns_per_us
        self.boot = boot
        self.fit = None
        self._window.clear()
        self._lo = self._hi = 0
        self._last_node_us = None
        self._since_search = 0
        self.resets += 1

    def add(self, ex: SyncExchange) -> ClockFit | None:
        """Add one exchange and refit; returns the new fit (None while none is possible)."""
        if self.boot is None:
            self.boot = ex.boot
        elif ex.boot != self.boot:
            self.reset(ex.boot)
        near = self._last_node_us if self._last_node_us is not None else ex.node_t2_us
        t2 = unwrap_u32(ex.node_t2_us, near)
        t3 = unwrap_u32(ex.node_t3_us, t2)
        host_mid = (ex.host_t1_ns + ex.host_t4_ns) / 2
        if self.fit is not None:
            predicted = self.fit.to_host_ns(round((t2 + t3) / 2))
            if abs(predicted - host_mid) > self.params.reboot_jump_us * 1000:
                self.reset(ex.boot)  # the node clock jumped: an unseen reboot
                t2 = ex.node_t2_us
                t3 = unwrap_u32(ex.node_t3_us, t2)
        self._last_node_us = t3
        if len(self._window) == self._window.maxlen:
            self._lo += 1  # the deque drops its oldest on append
        self._window.append(_Point(ex, t2, t3))
        if self._hi == len(self._rows):  # compact the live rows to the front
            n = self._hi - self._lo
            self._rows[:n] = self._rows[self._lo:self._hi]
            self._lo, self._hi = 0, n
        self._rows[self._hi] = (ex.host_t1_ns, t2, t3, ex.host_t4_ns)
        self._hi += 1
        oldest = ex.host_t4_ns - self.params.window_s * 1e9
        while self._window and self._window[0].ex.host_t4_ns < oldest:
            self._window.popleft()
            self._lo += 1
        prior = self._prior_slope
        if self.fit is not None:
            prior = self.fit.slope_ns_per_us
        # the slope is searched every slope_every-th exchange; on every one while the window
        # spans under 10 s (its slope still improves fast as the span grows) or has no fitted
        # slope
        self._since_search += 1
        search = (self.fit is None or not self.fit.skew_fitted
                  or self._since_search >= self.params.slope_every
                  or ex.host_t4_ns - self._window[0].ex.host_t4_ns < _SEARCH_ALWAYS_NS)
        fit = fit_exchanges(self._rows[self._lo:self._hi], self.params, self.boot, prior,
                            ex.host_t4_ns, search_slope=search)
        if fit is not None:
            if search or not fit.skew_fitted:
                self._since_search = 0
            self.fit = fit
        return self.fit

    def to_host_ns(self, t_u32: int) -> int | None:
        """Host ns of a raw u32 node time with the current fit; None before the first fit."""
        return None if self.fit is None else self.fit.map_u32(t_u32)

    def unwrap(self, t_u32: int) -> int:
        """Unwrapped node us of a raw u32 node time, near the newest exchange."""
        return unwrap_u32(t_u32, self._last_node_us if self._last_node_us is not None else t_u32)


def refit(exchanges: Iterable[SyncExchange],
          params: ClockFitParams | None = None) -> list[ClockFit | None]:
    """Replay logged exchanges: the fit after each one, exactly as the live driver had it."""
    cs = ClockSync(params)
    return [cs.add(ex) for ex in exchanges]
