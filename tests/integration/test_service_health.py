"""edge.service.health: rates against the topic table, gaps, clock, CPU, disk, stuck loops."""

from __future__ import annotations

from edge import topics
from edge.service.health import HealthLimits, HealthMonitor, expected_rate_hz

S = 1_000_000_000


def monitor(**kw: float) -> HealthMonitor:
    rates = {"torso": expected_rate_hz("torso"), "camera": expected_rate_hz("camera", 25.0)}
    return HealthMonitor(rates, ("bus",), HealthLimits(**kw), start_ns=0)


def feed(m: HealthMonitor, source: str, hz: float, t0: float, t1: float) -> None:
    n = int((t1 - t0) * hz)
    for i in range(n):
        m.observe(source, int((t0 + i / hz) * S))


def test_expected_rates_come_from_the_topic_table() -> None:
    assert expected_rate_hz("left_forearm") == ("/imu/left_forearm", topics.IMU_RATE_HZ)
    assert expected_rate_hz("camera", 12.5) == ("/camera/image", 12.5)
    assert expected_rate_hz("fusion")[0] == "/fusion/pose"


def test_all_good_then_node_unplugged_is_a_warning_not_critical() -> None:
    m = monitor(min_free_mb=100)
    m.observe_disk(5000)
    m.observe_cpu(20)
    hz = topics.IMU_RATE_HZ
    feed(m, "torso", hz, 0, 6)
    feed(m, "camera", 25, 0, 6)
    m.progress("bus", 6 * S)
    r = m.evaluate(6 * S)
    assert r.ok and r.healthy, r.warnings
    assert "ok:" in r.summary()
    # torso goes silent for 2 s
    feed(m, "camera", 25, 6, 8)
    m.progress("bus", 8 * S)
    r = m.evaluate(8 * S)
    assert r.ok and not r.healthy
    assert any("torso: no data for" in w for w in r.warnings)
    assert any(w.startswith("torso at") for w in r.warnings)
    assert r.summary().startswith("degraded")


def test_stuck_loop_is_critical() -> None:
    m = monitor(stall_s=2.0)
    m.progress("bus", 1 * S)
    assert m.evaluate(2 * S).ok
    r = m.evaluate(int(3.5 * S))
    assert not r.ok and "bus loop stuck for 2.5 s" in r.warnings
    assert r.summary().startswith("STUCK")


def test_clock_cpu_disk_warnings() -> None:
    m = monitor(max_clock_residual_ms=1.0, max_cpu_pct=50, min_free_mb=500)
    m.observe_clock("torso", 3.2e6)
    m.observe_cpu(80)
    m.observe_disk(120)
    r = m.evaluate(1 * S)  # still warming up: no rate checks yet
    assert r.ok
    w = " | ".join(r.warnings)
    assert "torso clock residual 3.20 ms" in w and "cpu 80%" in w and "disk 120 MB free" in w
    assert not any(c.name.startswith("rate:") for c in r.checks)
