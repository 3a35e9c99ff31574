"""The health monitor: sample rates, gaps, clock residuals, CPU, disk and the service's own loops.

Expected rates come from THE topic table (:mod:`edge.topics`): an IMU source ``left_forearm`` is
checked against ``/imu/left_forearm``'s ``rate_hz``, the camera against ``/camera/image`` (scaled
to the configured fps), the fused pose against ``/fusion/pose``.

Two severities, because systemd's watchdog restarts the whole service:

* **critical** — the service itself is stuck: the bus or the recorder made no progress for
  longer than its limit, or the fusion loop for much longer (``fusion_stall_s``). Restarting
  helps, so ``ok`` becomes False and the service stops sending ``WATCHDOG=1``.
* **warning** — the room is wrong: a node unplugged, a camera silent, a clock fit poor, the CPU
  busy, the disk nearly full. Restarting would not plug a node back in and would interrupt the
  recording of every other device, so these only show in ``STATUS=``, ``kinefuse status`` and the
  log's diagnostics.

Pure: every input carries its host time (ns) and :meth:`HealthMonitor.evaluate` takes ``now_ns``.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field

from edge import topics

NS = 1_000_000_000


@dataclass(frozen=True, slots=True)
class HealthLimits:
    """Thresholds. Rates: a source is low below ``min_rate_ratio`` x expected over ``window_s``;
    a gap is no sample for ``gap_periods`` expected periods (at least ``min_gap_s``); the bus
    loop is stuck after ``stall_s`` seconds without progress, the fusion loop after
    ``fusion_stall_s`` (recording goes on without it, so only a fusion that stays stuck is worth
    a restart that interrupts the recording)."""

    window_s: float = 5.0
    warmup_s: float = 3.0
    min_rate_ratio: float = 0.8
    gap_periods: float = 10.0
    min_gap_s: float = 0.5
    max_clock_residual_ms: float = 2.0
    max_cpu_pct: float = 90.0
    min_free_mb: float = 1024.0
    stall_s: float = 10.0
    fusion_stall_s: float = 60.0


@dataclass(frozen=True, slots=True)
class Check:
    name: str  # "rate:left_forearm", "gap:camera", "clock:torso", "cpu", "disk", "loop:bus"
    ok: bool
    critical: bool
    message: str
    value: float = float("nan")


@dataclass(frozen=True, slots=True)
class SourceHealth:
    source: str
    topic: str
    expected_hz: float
    rate_hz: float
    last_age_s: float  # since the last sample (inf: none yet)
    count: int


@dataclass(frozen=True)
class HealthReport:
    t_ns: int
    ok: bool  # no critical check failed: keep feeding the watchdog
    checks: tuple[Check, ...]
    sources: tuple[SourceHealth, ...]
    cpu_pct: float
    disk_free_mb: float
    warnings: tuple[str, ...] = field(default=())

    @property
    def healthy(self) -> bool:
        """No check failed at all (critical or warning)."""
        return all(c.ok for c in self.checks)

    def summary(self) -> str:
        """One line for systemd's STATUS= and ``kinefuse status``."""
        rates = " ".join(f"{s.source}={s.rate_hz:.0f}/{s.expected_hz:.0f}Hz" for s in self.sources)
        head = "ok" if self.healthy else ("degraded" if self.ok else "STUCK")
        tail = f"; {'; '.join(self.warnings[:3])}" if self.warnings else ""
        more = f" (+{len(self.warnings) - 3} more)" if len(self.warnings) > 3 else ""
        return (f"{head}: {rates} cpu={self.cpu_pct:.0f}% "
                f"disk={self.disk_free_mb:.0f}MB{tail}{more}")


def expected_rate_hz(source: str, camera_fps: float | None = None) -> tuple[str, float]:
    """(topic, expected Hz) for a source name: a segment/node, ``camera`` or ``fusion``."""
    if source == "camera":
        spec = topics.lookup("/camera/image")
        return spec.topic, camera_fps if camera_fps else spec.rate_hz
    if source == "fusion":
        spec = topics.lookup("/fusion/pose")
        return spec.topic, camera_fps if camera_fps else spec.rate_hz
    spec = topics.lookup(topics.imu_topic(source))
    return spec.topic, spec.rate_hz


class HealthMonitor:
    """Collects observations (from any thread, under the caller's lock) and judges them.

    ``sources`` maps source name -> expected rate (Hz) and topic, usually from
    :func:`expected_rate_hz`; ``loops`` names the service loops whose progress is critical.
    """

    def __init__(self, sources: Mapping[str, tuple[str, float]], loops: tuple[str, ...],
                 limits: HealthLimits, start_ns: int) -> None:
        self.limits = limits
        self._sources = dict(sources)
        self._start_ns = start_ns
        self._times: dict[str, deque[tuple[int, int]]] = {s: deque() for s in sources}
        self._counts: dict[str, int] = dict.fromkeys(sources, 0)
        self._last: dict[str, int | None] = dict.fromkeys(sources, None)
        self._clock_ms: dict[str, float] = {}
        self._loops: dict[str, int] = dict.fromkeys(loops, start_ns)
        self._cpu_pct = 0.0
        self._free_mb = float("inf")
        self._conditions: dict[str, Check] = {}

    def observe(self, source: str, t_ns: int, n: int = 1) -> None:
        """``n`` samples of ``source`` reached the host at ``t_ns``."""
        if source not in self._times or n <= 0:
            return
        dq = self._times[source]
        dq.append((t_ns, n))
        self._counts[source] += n
        self._last[source] = t_ns
        horizon = t_ns - int(self.limits.window_s * NS)
        while dq and dq[0][0] < horizon:
            dq.popleft()

    def observe_clock(self, source: str, residual_ns: float) -> None:
        self._clock_ms[source] = abs(float(residual_ns)) / 1e6

    def observe_cpu(self, pct: float) -> None:
        self._cpu_pct = float(pct)

    def observe_disk(self, free_mb: float) -> None:
        self._free_mb = float(free_mb)

    def observe_condition(self, name: str, ok: bool, message: str, critical: bool = False) -> None:
        """Any other check the service makes (the recorder's disk level, its writer thread)."""
        self._conditions[name] = Check(name, ok, critical, "" if ok else message)

    def progress(self, loop: str, t_ns: int) -> None:
        """A service loop did its work at ``t_ns`` (critical liveness)."""
        self._loops[loop] = t_ns

    def evaluate(self, now_ns: int) -> HealthReport:
        lim = self.limits
        checks: list[Check] = []
        sources: list[SourceHealth] = []
        warm = (now_ns - self._start_ns) >= lim.warmup_s * NS
        for name, (topic, hz) in self._sources.items():
            dq = self._times[name]
            horizon = now_ns - int(lim.window_s * NS)
            while dq and dq[0][0] < horizon:
                dq.popleft()
            span_s = min(lim.window_s, max((now_ns - self._start_ns) / NS, 1e-9))
            rate = sum(n for _, n in dq) / span_s
            last = self._last[name]
            age = (now_ns - last) / NS if last is not None else float("inf")
            sources.append(SourceHealth(name, topic, hz, rate, age, self._counts[name]))
            if hz <= 0 or not warm:
                continue
            ok = rate >= lim.min_rate_ratio * hz
            checks.append(Check(f"rate:{name}", ok, False,
                                "" if ok else f"{name} at {rate:.1f} Hz, expected {hz:.0f} Hz",
                                rate))
            gap_s = max(lim.min_gap_s, lim.gap_periods / hz)
            ok = age <= gap_s
            silent = "no data yet" if last is None else f"no data for {age:.1f} s"
            checks.append(Check(f"gap:{name}", ok, False, "" if ok else f"{name}: {silent}", age))
        for name, ms in sorted(self._clock_ms.items()):
            ok = ms <= lim.max_clock_residual_ms
            checks.append(Check(f"clock:{name}", ok, False,
                                "" if ok else f"{name} clock residual {ms:.2f} ms "
                                f"> {lim.max_clock_residual_ms:g} ms", ms))
        ok = self._cpu_pct <= lim.max_cpu_pct
        checks.append(Check("cpu", ok, False, "" if ok else f"cpu {self._cpu_pct:.0f}%",
                            self._cpu_pct))
        ok = self._free_mb >= lim.min_free_mb
        checks.append(Check("disk", ok, False,
                            "" if ok else f"disk {self._free_mb:.0f} MB free "
                            f"< {lim.min_free_mb:.0f} MB", self._free_mb))
        for loop, t in self._loops.items():
            stalled = (now_ns - t) / NS
            ok = stalled <= (lim.fusion_stall_s if loop == "fusion" else lim.stall_s)
            checks.append(Check(f"loop:{loop}", ok, True,
                                "" if ok else f"{loop} loop stuck for {stalled:.1f} s", stalled))
        checks.extend(self._conditions.values())
        ok_all = all(c.ok for c in checks if c.critical)
        warnings = tuple(c.message for c in checks if not c.ok)
        return HealthReport(now_ns, ok_all, tuple(checks), tuple(sources), self._cpu_pct,
                            self._free_mb, warnings)
