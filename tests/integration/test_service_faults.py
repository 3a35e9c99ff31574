"""The whole service against the simulated rig while things go wrong (about 40 s).

Five virtual nodes over ptys through the real serial driver, the rendered scenario through the
file camera, the real recorder and the real fusion. Injected, one after the other: the disk
nearly full, a node unplugged and replugged, a node rebooted, corrupt bytes on a link, the camera
pulled, the fusion stalled. Afterwards: no crash, every log segment valid, every sample that
reached the host in the log or in a dropout record, memory flat, the watchdog fed throughout.
"""

from __future__ import annotations

import socket
from typing import Any

import numpy as np
import pytest

pytest.importorskip("drivers.sim.virtual_node")
pytest.importorskip("drivers.imu.serial_node")

from drivers.sim.virtual_node import NodeFaults  # noqa: E402
from edge.recorder.recorder import Recorder  # noqa: E402
from edge.service import rigrun as R  # noqa: E402
from edge.service.assemble import recorder_config, session_metadata, write_dropout  # noqa: E402
from edge.service.audit import audit_dir  # noqa: E402
from edge.service.core import Service, ServiceParts  # noqa: E402
from edge.service.fusion import LiveFusion, publish_result  # noqa: E402
from edge.service.memory import tune_malloc  # noqa: E402
from edge.service.sdnotify import Notifier  # noqa: E402
from edge.types import SEGMENTS  # noqa: E402

DURATION_S = 30.0
WARM_S = 8.0  # RSS reference: after start-up and the first faults
STALL_AT_S, STALL_S = 21.0, 3.0

pytestmark = pytest.mark.slow


def host_side(dropouts: dict[str, int]) -> int:
    """Dropped on the host (queues, disk), not lost before reaching it (device gaps)."""
    return sum(n for reason, n in dropouts.items() if not reason.startswith("device"))


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    work = tmp_path_factory.mktemp("faults")
    assert tune_malloc()  # what kinefuse run/record do at start-up
    assets = R.prepare_assets(work, seconds=2.0)  # 50 frames, looped (rendering costs time)
    nodes, epoch = R.start_nodes(assets, work)
    notify_path = work / "notify.sock"
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify.bind(str(notify_path))
    notify.setblocking(False)
    try:
        cfg = R.rig_config(work, {s: n.uri for s, n in nodes.items()}, assets.camera_uri,
                           fuse=True, init_file=assets.init_file, watchdog_s=10.0)
        fs = R.NearlyFullFs()
        switch = R.CameraSwitch()
        engine = R.StallableEngine(LiveFusion.from_config(cfg))

        open_driver = R.rig_open_driver(assets, epoch, switch)
        rec = Recorder(recorder_config(cfg), session_metadata(cfg), fs=fs)
        svc = Service(cfg, ServiceParts(recorder=rec, open_driver=open_driver, engine=engine,
                                        publish=publish_result, dropout=write_dropout,
                                        notifier=Notifier(env={"NOTIFY_SOCKET": str(notify_path)})))
        floor = int(cfg.recorder.keep_free_mb * 1e6)

        def disk(free: int | None) -> None:
            fs.fake_free = free

        faults: list[R.Fault] = [
            (3.0, "disk nearly full", lambda: disk(int(0.6 * floor))),
            (6.0, "disk space back", lambda: disk(None)),
            (7.0, "unplug left_forearm 2 s", lambda: nodes["left_forearm"].unplug(2.0)),
            (11.0, "reboot right_upper_arm", lambda: nodes["right_upper_arm"].reboot()),
            (13.0, "corrupt torso link",
             lambda: nodes["torso"].set_faults(NodeFaults(corrupt_prob=0.05))),
            (16.0, "torso link clean", lambda: nodes["torso"].set_faults(NodeFaults())),
            (17.0, "camera unplugged 2.5 s", lambda: switch.unplug(2.5)),
            (STALL_AT_S, "fusion stalled 3 s", lambda: engine.stall(STALL_S)),
        ]
        report = R.run_service(svc, DURATION_S, faults, notify_sock=notify)
        sent = {s: n.counters.samples_sent for s, n in nodes.items()}
    finally:
        for n in nodes.values():
            n.stop()
        notify.close()
    audit = audit_dir(work / "logs")
    return {"svc": svc, "report": report, "audit": audit, "sent": sent, "work": work}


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
    a, c = run["audit"], run["svc"].counters()
    for seg in SEGMENTS:
        topic = f"/imu/{seg}"
        logged = a.counts.get(topic, 0)
        dropped = host_side(a.dropouts.get(topic, {}))
        assert logged + dropped == c.received[seg], (seg, logged, dropped, c.received[seg])
        assert dropped == 0  # IMU is the last thing a full disk stops
    logged = a.counts["/camera/image"]
    dropped = host_side(a.dropouts.get("/camera/image", {}))
    assert logged + dropped == c.received["camera"]
    # the nearly full disk stopped video for a while, recorded as such
    assert a.dropouts["/camera/image"].get("disk_full", 0) > 25
    # and every sample the nodes sent is either received or reported lost by the driver
    for seg in SEGMENTS:
        assert c.received[seg] <= run["sent"][seg]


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
    # Level after warm-up vs level at the end, each the median over a window of 1 Hz samples
    # (the bounded queues breathe with the load: a transient is not a leak; a leak moves the
    # level). Limit: 5 % (the bound).
    rss = np.array(run["report"].rss, dtype=np.float64)
    t = rss[:, 0]
    ref = float(np.median(rss[(t >= WARM_S) & (t < WARM_S + 8), 1]))
    end = float(np.median(rss[t >= DURATION_S - 8, 1]))
    growth = (end - ref) / ref
    series = " ".join(f"{v / 1e6:.0f}" for v in rss[:, 1])
    assert growth < 0.05, f"RSS {ref / 1e6:.0f} MB -> {end / 1e6:.0f} MB; series (MB): {series}"
