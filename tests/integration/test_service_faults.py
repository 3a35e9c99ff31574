"""The whole service against the simulated rig while things go wrong (about 40 s).

Five virtual nodes over ptys through the real serial driver, the rendered scenario through the
file camera, the real recorder and the real fusion. Injected, one after the other: the disk
nearly full, a node unplugged and replugged, a node rebooted, corrupt bytes on a link, the camera
pulled, the fusion stalled. Afterwards: no crash, every log segment valid, every sample that
reached the host in the log or in a dropout record, memory flat, the watchdog fed throughout.
"""

from __future__ import annotations

from typing import Any

import pytest

pytest.importorskip("drivers.sim.virtual_node")
pytest.importorskip("drivers.imu.serial_node")

from edge.service import rigrun as R  # noqa: E402
from edge.service.memory import tune_malloc  # noqa: E402
from edge.types import SEGMENTS  # noqa: E402

DURATION_S = 30.0  # one cycle of faults (R.fault_cycle) from 3 s to 24 s, then 6 s of calm
WARM_S = 8.0  # RSS reference: after start-up and the first faults
STALL_AT_S, STALL_S = 21.0, 3.0

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    work = tmp_path_factory.mktemp("faults")
    assert tune_malloc()  # what kinefuse run/record do at start-up
    fr = R.fault_run(work, DURATION_S, cycles_from_s=3.0, frames_s=2.0)
    return {"svc": fr.service, "report": fr.report, "audit": fr.audit, "sent": fr.sent,
            "work": work, "fr": fr}


def test_no_crash_and_ready(run: dict[str, Any]) -> None:
    rep, svc = run["report"], run["svc"]
    assert [name for _, name in rep.faults_done][-1] == "fusion stalled 3 s"
    assert rep.ready_after_s is not None and rep.ready_after_s < 8.0
    st = {r.name: r for r in (r.stats() for r in svc.readers.values())}
    assert st["camera"].failures >= 1  # the pulled camera ended its reader...
    assert st["camera"].received > 20 * 25  # ...which was restarted and went on
    for seg in SEGMENTS:  # the serial driver rides out unplugs and reboots by itself
        assert st[seg].failures == 0, st[seg]
        assert st[seg].received > 0.8 * 225 * DURATION_S
    # the fusion ran, and went on after its stall (how many frames it fuses depends on the
    # machine: the pipeline's cost is its own; the service only must not block on it)
    fused = [(st["uptime_s"], st["counters"]["fused_frames"]) for st in rep.statuses
             if "counters" in st]
    assert fused[-1][1] > 10
    at_stall = max(n for t, n in fused if t <= STALL_AT_S + STALL_S)
    assert fused[-1][1] > at_stall


def test_every_log_valid_and_rotated(run: dict[str, Any]) -> None:
    a = run["audit"]
    assert a.valid, (a.invalid, a.active_left)
    assert len(a.files) >= 3  # segment_max_s = 10 over 30 s


def test_every_sample_that_reached_the_host_is_accounted_for(run: dict[str, Any]) -> None:
    acc = R.accounting(run["fr"])
    for src, n in acc.items():
        assert n["logged"] + n["dropped"] == n["received"], (src, n)
    for seg in SEGMENTS:
        assert acc[seg]["dropped"] == 0  # IMU is the last thing a full disk stops
        # every sample the node sent was received or reported lost by the driver
        assert acc[seg]["received"] <= run["sent"][seg]
    # the nearly full disk stopped video for a while, recorded as such
    assert run["audit"].dropouts["/camera/image"].get("disk_full", 0) > 25


def test_faults_are_in_the_log(run: dict[str, Any]) -> None:
    ev = run["audit"].events
    kinds = {(src, kind) for src, kind, _ in ev}
    assert ("left_forearm", "disconnected") in kinds
    assert sum(1 for src, kind, _ in ev if src == "left_forearm" and kind == "connected") >= 2
    assert ("right_upper_arm", "reboot") in kinds
    assert ("torso", "drops") in kinds  # corrupt frames fail their CRC and are counted lost
    assert ("camera", "error") in kinds
    assert ("fusion", "drops") in kinds  # the stalled fusion skipped frames
    c = run["svc"].counters()
    assert c.skipped_frames >= 25 * 2  # a 3 s stall at 25 fps
    assert run["audit"].counts["/clock/fit"] > 100


def test_watchdog_fed_throughout_and_status(run: dict[str, Any]) -> None:
    msgs = b"\n".join(run["report"].notify).decode()
    assert msgs.count("READY=1") == 1
    # health is judged once a second: no critical failure while the room misbehaved
    assert msgs.count("WATCHDOG=1") >= DURATION_S - 10
    statuses = run["report"].statuses
    assert all(s.get("ok", True) for s in statuses)
    texts = " | ".join(" ".join(s.get("warnings", [])) for s in statuses)
    assert "camera: no data" in texts or "camera at" in texts
    assert "left_forearm" in texts


def test_memory_flat(run: dict[str, Any]) -> None:
    # Level after warm-up vs level at the end, each the median over 8 s of 1 Hz samples (the
    # bounded queues breathe with the load: a transient is not a leak; a leak moves the level).
    # Limit: 5 % (the bound).
    ref, end, growth = R.rss_growth(run["report"], WARM_S)
    series = " ".join(f"{v / 1e6:.0f}" for _, v in run["report"].rss)
    assert growth < 0.05, f"RSS {ref / 1e6:.0f} MB -> {end / 1e6:.0f} MB; series (MB): {series}"
