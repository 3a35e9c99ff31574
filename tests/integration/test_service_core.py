"""The service loop with small in-test drivers (drivers.base protocol) and the real MCAP recorder:
ordering, supervision with backoff, skipped frames, accounting, status socket, clean stop."""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from drivers.base import CameraDriver, ImuDriver
from drivers.camera.common import JpegFrame
from drivers.errors import DeviceNotFound
from edge.config import load_config
from edge.service.audit import audit_dir
from edge.service.bus import ReorderBuffer
from edge.service.core import FusionFeeder, Service, ServiceParts, status_from_socket
from edge.service.readers import Backoff
from edge.service.sdnotify import Notifier
from edge.types import SEGMENTS, DriverEvent, EventKind, Frame, ImuSample

Z3 = np.zeros(3)


def imu(node: str, seq: int, t: int) -> ImuSample:
    return ImuSample(node, seq, seq * 1000, t, t, (0, 0, 1), (0, 0, 0), (1, 0, 0),
                     np.array([0.0, 0.0, 9.81]), Z3, np.array([20.0, 0.0, -40.0]))


class FakeImu(ImuDriver):
    """Real-time samples at ``rate`` Hz in 10 ms batches; ``fail_after`` reads raise (unplug);
    ``absent_s`` makes open() fail for that long after a failure (node being replugged)."""

    schemes = ("imu+fake",)
    plan: dict[str, dict[str, Any]] = {}

    def __init__(self, uri: str) -> None:
        super().__init__(uri)
        self.node = uri.split("#")[-1]
        self.p = FakeImu.plan.setdefault(self.node, {})
        self.rate = 200.0

    def _open(self) -> None:
        if time.monotonic() < self.p.get("absent_until", 0.0):
            raise DeviceNotFound(f"{self.uri}: no such device")
        self.next_t = time.monotonic_ns()
        self.reads = 0
        self._emit(DriverEvent(self.node, EventKind.CONNECTED, time.monotonic_ns(), "hello"))

    def _read(self, timeout: float) -> list[ImuSample]:
        self.reads += 1
        fail = self.p.get("fail_after")
        if fail is not None and self.reads > fail:
            self.p["fail_after"] = None
            self.p["absent_until"] = time.monotonic() + self.p.get("absent_s", 0.0)
            raise DeviceNotFound(f"{self.uri}: device disappeared")
        lag = self.p.get("lag_s")
        if lag is None:
            time.sleep(0.01)
            now = time.monotonic_ns()
        else:
            # a link with this latency: a sample is there lag_s after its time, a read
            # returns at once what is there (as the serial driver's buffered bytes)
            now = time.monotonic_ns() - int(lag * 1e9)
            if self.next_t > now:
                time.sleep(min(timeout, (self.next_t - now) / 1e9))
                now = time.monotonic_ns() - int(lag * 1e9)
        out = []
        period = int(1e9 / self.rate)
        while self.next_t <= now:
            seq = self.p["seq"] = self.p.get("seq", -1) + 1
            out.append(imu(self.node, seq, self.next_t))
            self.next_t += period
        return out

    def _close(self) -> None:
        pass


class FakeCamera(CameraDriver):
    schemes = ("cam+fake",)
    #: the JPEG bytes every frame carries as Frame.jpeg (an MJPEG camera), None: a raw camera
    jpeg: bytes | None = None
    #: deliver drivers.camera.common.JpegFrame (decoded only when its image is read)
    lazy = False

    def _open(self) -> None:
        self.seq = 0
        self.next_t = time.monotonic_ns()

    def _read(self, timeout: float) -> Frame | None:
        now = time.monotonic_ns()
        wait = (self.next_t - now) / 1e9
        if wait > timeout:
            time.sleep(timeout)
            return None
        time.sleep(max(0.0, wait))
        t = self.next_t
        self.next_t += 40_000_000
        self.seq += 1
        if FakeCamera.lazy and FakeCamera.jpeg is not None:  # as the MJPEG V4L2 backend
            return JpegFrame.from_jpeg("camera", self.seq, t, time.monotonic_ns(), t,
                                       FakeCamera.jpeg)
        img = np.full((48, 64, 3), self.seq % 255, np.uint8)
        return Frame("camera", self.seq, t, time.monotonic_ns(), t, img, jpeg=FakeCamera.jpeg)

    def _close(self) -> None:
        pass


class FakeEngine:
    def __init__(self, stall: threading.Event | None = None) -> None:
        self.imu = 0
        self.frames: list[int] = []
        self.stall = stall
        self.last_t = 0
        self.out_of_order = 0

    def on_imu(self, s: ImuSample) -> None:
        self.imu += 1

    def on_frame(self, f: Frame) -> Any:
        if self.stall is not None and self.stall.is_set():
            time.sleep(1.5)
        self.frames.append(f.seq)
        return {"seq": f.seq}


def make_config(tmp_path: Path, fuse: bool) -> Any:
    lines = [f'[imu.{s}]\nuri = "imu+sim://fake#{s}"' for s in SEGMENTS[:2]]
    lines.append('[camera]\nuri = "cam+sim://fake"\nfps = 25.0')
    lines.append(f'[recorder]\ndir = "{tmp_path / "logs"}"\nkeep_free_mb = 0')
    lines.append(f'[service]\nstatus_socket = "{tmp_path / "status.sock"}"\n'
                 "reorder_window_ms = 50\nwatchdog_s = 5")
    p = tmp_path / "k.toml"
    p.write_text("\n".join(lines))
    # fusion is switched by Service(fuse=...) here: two segments are not a full rig
    return load_config(p, env={}, overrides={"fusion.enabled": "false"})


def open_fake(name: str, uri: str) -> Any:
    return FakeCamera(uri) if name == "camera" else FakeImu(uri)


def make_service(tmp_path: Path, fuse: bool, engine: FakeEngine | None = None,
                 notify_path: str | None = None) -> tuple[Service, list[tuple[Frame, Any]]]:
    from edge.service.assemble import make_recorder

    cfg = make_config(tmp_path, fuse)
    published: list[tuple[Frame, Any]] = []
    parts = ServiceParts(
        recorder=make_recorder(cfg),
        open_driver=open_fake,
        engine=engine,
        publish=lambda rec, f, r: published.append((f, r)),
        notifier=Notifier(env={"NOTIFY_SOCKET": notify_path} if notify_path else {}),
        backoff=Backoff(initial_s=0.2, max_s=1.0),
    )
    return Service(cfg, parts, fuse=fuse), published


def run_for(svc: Service, seconds: float, during: Any = None, until: Any = None,
            max_s: float = 20.0) -> None:
    """Run ``svc`` for ``seconds``; with ``until`` (a predicate on the service) go on, up to
    ``max_s`` in all, until it holds: a loaded machine fuses fewer frames per second."""
    svc.start()
    t0 = time.monotonic()
    try:
        while (time.monotonic() - t0 < seconds
               or (until is not None and not until(svc) and time.monotonic() - t0 < max_s)):
            svc.poll()
            if during is not None:
                during(time.monotonic() - t0)
            time.sleep(0.05)
    finally:
        svc.shutdown()


def test_reorder_buffer_orders_and_bounds() -> None:
    b: ReorderBuffer[str] = ReorderBuffer(window_ns=100)
    assert b.push(50, "a50", now_ns=60, source="a") == []
    assert b.push(20, "b20", now_ns=60, source="b") == []
    assert b.release(60) == ["b20"]  # every active source is past 20, not yet past 50
    assert b.push(70, "b70", now_ns=75, source="b") == []
    assert b.release(75) == ["a50"]
    assert b.push(10, "late", now_ns=80, source="a") == ["late"]  # after its slot: out at once
    assert b.stats().late == 1
    assert b.release(80) == []
    assert b.release(176) == ["b70"]  # window elapsed
    small: ReorderBuffer[int] = ReorderBuffer(window_ns=10**9, max_items=2)
    small.push(3, 3, 0, "x")
    small.push(1, 1, 0, "y")
    assert small.push(2, 2, 0, "z") == [1]
    assert small.stats().forced == 1
    assert small.drain() == [2, 3]
    with pytest.raises(ValueError):
        ReorderBuffer(window_ns=-1)


def test_feeder_skips_old_frames_keeps_imu_order() -> None:
    f = FusionFeeder(max_frames=1)
    fr = [Frame("camera", i, i * 10, i * 10, 0, np.zeros((2, 2, 3), np.uint8)) for i in range(3)]
    f.put(imu("torso", 0, 1))
    f.put(fr[0])
    f.put(imu("torso", 1, 11))
    f.put(fr[1])  # replaces fr[0]
    f.put(fr[2])  # replaces fr[1]
    got = [f.get(0.01) for _ in range(4)]
    assert [type(g).__name__ for g in got] == ["ImuSample", "ImuSample", "Frame", "NoneType"]
    assert isinstance(got[2], Frame) and got[2].seq == 2
    skipped, imu_skipped = f.take_skips()
    assert [s.seq for s in skipped] == [0, 1] and imu_skipped == 0


def test_record_only_accounts_for_every_sample(tmp_path: Path) -> None:
    FakeImu.plan = {}
    svc, _ = make_service(tmp_path, fuse=False)
    run_for(svc, 1.5)
    c = svc.counters()
    a = audit_dir(tmp_path / "logs", imu_seqs=True)
    assert a.valid, a.invalid
    for seg in SEGMENTS[:2]:
        assert c.received[seg] > 200
        assert a.counts.get(f"/imu/{seg}", 0) + a.dropped(f"/imu/{seg}") == c.received[seg]
        assert a.imu_seqs[seg] == sorted(a.imu_seqs[seg])  # the bus keeps each node in order
    assert a.counts["/camera/image"] + a.dropped("/camera/image") == c.received["camera"]
    # recording alone coalesces the IMU reads to ~0.1 s: the bus's window still orders them
    assert c.late == 0


def test_unplugged_reader_restarts_with_backoff_others_continue(tmp_path: Path) -> None:
    # unplugged after 3 reads: ~0.3 s, as record-only IMU reads are coalesced to ~0.1 s each
    FakeImu.plan = {"torso": {"fail_after": 3, "absent_s": 0.8}}
    svc, _ = make_service(tmp_path, fuse=False)
    run_for(svc, 3.0)
    st = {r.name: r for r in (r.stats() for r in svc.readers.values())}
    assert st["torso"].failures >= 2  # failed read, then at least one open while absent
    assert st["torso"].starts >= 3 and "DeviceNotFound" in st["torso"].last_error
    assert st["left_upper_arm"].failures == 0 and st["left_upper_arm"].starts == 1
    c = svc.counters()
    a = audit_dir(tmp_path / "logs", imu_seqs=True)
    assert a.valid
    assert a.counts["/imu/torso"] + a.dropped("/imu/torso") == c.received["torso"]
    assert any(src == "torso" and kind == "error" for src, kind, _ in a.events)
    # samples resumed after the replug
    assert a.imu_seqs["torso"][-1] > 200


def test_stalled_fusion_skips_frames_recording_untouched(tmp_path: Path) -> None:
    FakeImu.plan = {}
    stall = threading.Event()
    engine = FakeEngine(stall)
    svc, published = make_service(tmp_path, fuse=True, engine=engine)

    def during(t: float) -> None:
        if 0.6 < t < 1.9:
            stall.set()
        else:
            stall.clear()

    run_for(svc, 2.8, during)
    c = svc.counters()
    a = audit_dir(tmp_path / "logs")
    assert a.valid
    assert c.skipped_frames > 10
    assert len(engine.frames) + c.skipped_frames <= c.received["camera"]
    assert engine.frames == sorted(engine.frames)
    assert a.counts["/camera/image"] + a.dropped("/camera/image") == c.received["camera"]
    assert any(src == "fusion" and kind == "drops" for src, kind, _ in a.events)
    assert len(published) == len(engine.frames)
    assert engine.imu == sum(c.received[s] for s in SEGMENTS[:2])  # IMU never skipped
    assert len(svc.latencies_ns) == len(published)
    # the latency split per fused frame: bus release <= step start <= done = the latency
    parts = list(svc.latency_parts_ns)
    assert len(parts) == len(published)
    assert all(0 <= r <= s <= d for r, s, d in parts)
    assert [d for _, _, d in parts] == list(svc.latencies_ns)
    assert max(d - s for _, s, d in parts) > 1.0e9  # the stalled step (1.5 s)


def test_ready_watchdog_and_status_socket(tmp_path: Path) -> None:
    import socket

    FakeImu.plan = {}
    notify = tmp_path / "notify.sock"
    server = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    server.bind(str(notify))
    server.settimeout(0.05)
    svc, _ = make_service(tmp_path, fuse=False, notify_path=str(notify))
    got: list[bytes] = []
    status: dict[str, Any] = {}

    def during(t: float) -> None:
        while True:
            try:
                got.append(server.recv(4096))
            except TimeoutError:
                break
        if t > 1.5 and not status:
            status.update(status_from_socket(tmp_path / "status.sock"))

    try:
        run_for(svc, 2.0, during)
    finally:
        server.close()
    msgs = b"\n".join(got).decode()
    assert msgs.count("READY=1") == 1
    assert msgs.index("READY=1") < msgs.index("WATCHDOG=1")
    assert "STATUS=" in msgs
    assert status["state"] == "ready" and status["ok"] is True
    assert {r["name"] for r in status["readers"]} == {"torso", "left_upper_arm", "camera"}
    assert not (tmp_path / "status.sock").exists()  # removed at shutdown


def full_rig_config(tmp_path: Path) -> Any:
    lines = [f'[imu.{s}]\nuri = "imu+sim://fake#{s}"' for s in SEGMENTS]
    lines.append('[camera]\nuri = "cam+v4l2:///dev/fake"\nfps = 25.0')
    lines.append(f'[recorder]\ndir = "{tmp_path / "logs"}"\nkeep_free_mb = 0')
    lines.append(f'[service]\nstatus_socket = "{tmp_path / "status.sock"}"\n'
                 "reorder_window_ms = 50")
    p = tmp_path / "full.toml"
    p.write_text("\n".join(lines))
    return load_config(p, env={})


def test_record_and_fuse_then_replay_is_deterministic(tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    from edge.commands import replay as replay_cmd
    from edge.service.assemble import make_recorder
    from edge.service.fusion import LiveFusion, publish_result

    FakeImu.plan = {}
    cfg = full_rig_config(tmp_path)
    engine = LiveFusion.from_config(cfg)
    parts = ServiceParts(recorder=make_recorder(cfg), open_driver=open_fake, engine=engine,
                         publish=publish_result, notifier=Notifier(env={}))
    svc = Service(cfg, parts)
    assert svc.fuse
    # two seconds, longer when the machine is loaded (the fusion behind: 0 fused frames once
    # with three CPU-bound jobs on two cores)
    run_for(svc, 2.0, until=lambda s: s.counters().fused_frames > 10)
    c = svc.counters()
    live = audit_dir(tmp_path / "logs")
    assert live.valid and c.fused_frames > 10
    assert live.counts["/fusion/pose"] == c.fused_frames
    outs = []
    for k in range(2):
        out = tmp_path / f"replay{k}.mcap"
        rc = replay_cmd.main(["replay"], [str(tmp_path / "logs"), "--out", str(out)])
        assert rc == 0
        outs.append(out.read_bytes())
    err = capsys.readouterr().err
    assert "replay [" in err and "100.0%" in err  # the progress bar
    assert outs[0] == outs[1]  # same log, same output, byte for byte
    a = audit_dir(tmp_path, imu_seqs=False)  # the two replay files
    assert a.valid
    # offline nothing is skipped: every recorded frame from the end of the mounting second on
    # (25 frames, the 25th already fused) is fused, less a frame that came before every node's
    # first sample
    frames = live.counts["/camera/image"]
    per_file = a.counts["/fusion/pose"] / 2
    assert frames - 26 <= per_file <= frames - 24


def test_backoff_doubles_to_its_cap() -> None:
    b = Backoff(initial_s=0.2, max_s=1.0)
    assert [b.delay_s(n) for n in (1, 2, 3, 4, 9)] == [0.2, 0.4, 0.8, 1.0, 1.0]


def test_feeder_bounds_the_imu_backlog_of_a_stuck_fusion() -> None:
    f = FusionFeeder(max_frames=1, max_imu=100)
    for i in range(250):
        f.put(imu("torso", i, i))
    assert len(f) == 100 and f.skipped_imu == 150
    first = f.get(0.01)
    assert isinstance(first, ImuSample) and first.seq == 150  # the oldest went first
    assert f.take_skips() == ([], 150)


def test_clock_residual_from_driver_events() -> None:
    from edge.service.core import clock_residual_ns

    ev = DriverEvent("torso", EventKind.CLOCK_FIT, 0, "sync", {"fit": {"residual_rms_ns": 1500.0}})
    assert clock_residual_ns(ev) == 1500.0
    assert clock_residual_ns(DriverEvent("x", EventKind.CLOCK_FIT, 0, "", {"residual_ns": 7})) == 7
    assert clock_residual_ns(DriverEvent("x", EventKind.CLOCK_FIT, 0, "", {})) is None


def test_camera_jpeg_is_recorded_as_delivered_not_reencoded(tmp_path: Path,
                                                            monkeypatch: pytest.MonkeyPatch
                                                            ) -> None:
    """An MJPEG camera's own bytes (Frame.jpeg) reach the log byte for byte, and the recorder
    never calls the JPEG encoder for them."""
    import cv2
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    ok, buf = cv2.imencode(".jpg", np.full((48, 64, 3), 77, np.uint8))
    assert ok
    FakeCamera.jpeg = buf.tobytes() + b"camera-own"  # trailing bytes: no encoder makes these
    FakeImu.plan = {}
    encodes: list[int] = []
    real = cv2.imencode
    monkeypatch.setattr(cv2, "imencode", lambda *a, **k: (encodes.append(1), real(*a, **k))[1])
    try:
        svc, _ = make_service(tmp_path, fuse=False)
        run_for(svc, 1.2)
    finally:
        FakeCamera.jpeg = None
    images = []
    for f in sorted((tmp_path / "logs").glob("*.mcap")):
        with open(f, "rb") as fh:
            for _s, _ch, _m, dec in make_reader(
                    fh, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
                    topics=["/camera/image"]):
                images.append(bytes(dec.data))
    assert len(images) >= 10
    assert all(b == buf.tobytes() + b"camera-own" for b in images)
    assert encodes == []


def test_lazy_jpeg_frames_are_recorded_without_any_decode(tmp_path: Path,
                                                         monkeypatch: pytest.MonkeyPatch
                                                         ) -> None:
    """Recording an MJPEG camera whose frames decode lazily (JpegFrame) costs no JPEG decode and
    no encode: the bytes reach the log as delivered, /camera/frame_info has the header's size."""
    import cv2
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    data = _jpeg_bytes(np.full((48, 64, 3), 99, np.uint8))
    calls: list[str] = []
    real_dec, real_enc = cv2.imdecode, cv2.imencode
    monkeypatch.setattr(cv2, "imdecode", lambda *a, **k: (calls.append("dec"), real_dec(*a))[1])
    monkeypatch.setattr(cv2, "imencode", lambda *a, **k: (calls.append("enc"), real_enc(*a))[1])
    FakeCamera.jpeg, FakeCamera.lazy = data, True
    FakeImu.plan = {}
    try:
        svc, _ = make_service(tmp_path, fuse=False)
        run_for(svc, 1.2)
    finally:
        FakeCamera.jpeg, FakeCamera.lazy = None, False
    images, sizes = [], []
    for f in sorted((tmp_path / "logs").glob("*.mcap")):
        with open(f, "rb") as fh:
            for _s, ch, _m, dec in make_reader(
                    fh, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
                    topics=["/camera/image", "/camera/frame_info"]):
                if ch.topic == "/camera/image":
                    images.append(bytes(dec.data))
                else:
                    sizes.append((dec.width, dec.height))
    assert len(images) >= 10 and all(b == data for b in images)
    assert sizes and set(sizes) == {(64, 48)}
    assert calls == []


def _jpeg_bytes(img: np.ndarray) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".jpg", img)
    assert ok
    return bytes(buf.tobytes())


def test_rig_camera_raw_mode_yuyv_round_trip() -> None:
    """The bench's raw camera holds YUYV 4:2:2 and converts it back to BGR per frame: the
    round trip keeps a smooth picture within a few levels (chroma is subsampled)."""
    import cv2

    from edge.service.rigrun import bgr_to_yuyv

    yy, xx = np.mgrid[0:64, 0:96]
    img = np.dstack([40 + xx, 60 + yy, 200 - xx]).astype(np.uint8)
    yuyv = bgr_to_yuyv(img)
    assert yuyv.shape == (64, 96, 2) and yuyv.dtype == np.uint8
    back = cv2.cvtColor(yuyv, cv2.COLOR_YUV2BGR_YUYV)
    assert back.shape == img.shape
    assert np.abs(back.astype(int) - img.astype(int)).max() <= 6


class FakeSyncImu(FakeImu):
    """FakeImu that also runs clock sync as the serial driver does: a CLOCK_FIT event per
    exchange with ``exchange`` (SyncExchange.to_dict) and ``fit`` (ClockFit.to_dict), from a
    real ClockSync over a node clock with offset, skew, wrap-around and link jitter."""

    def _open(self) -> None:
        from edge.clock import ClockSync

        super()._open()
        self.clock = ClockSync()
        self.rng = np.random.default_rng(5)
        self.sent: list[Any] = []

    def _read(self, timeout: float) -> list[ImuSample]:
        from edge.clock import SyncExchange

        out = super()._read(timeout)
        now = time.monotonic_ns()
        # one exchange every 25 ms of host time, however often read() is called (the service
        # coalesces reads), as the serial driver's own SYNC schedule does
        next_t1 = getattr(self, "next_t1", now)
        node = lambda t: int(((t * (1 + 40e-6)) // 1000 + (1 << 32) - 7_000_000) % (1 << 32))  # noqa: E731
        while next_t1 <= now:
            t1 = next_t1
            next_t1 += 25_000_000
            up, down = (int(x) for x in self.rng.uniform(100_000, 900_000, 2))  # delays, ns
            ex = SyncExchange(1, t1, node(t1 + up), node(t1 + up + 30_000),
                              t1 + up + 30_000 + down)
            fit = self.clock.add(ex)
            self.sent.append(ex)
            self._emit(DriverEvent(self.node, EventKind.CLOCK_FIT, ex.host_t4_ns,
                                   "sync exchange", {"exchange": ex.to_dict(),
                                                     "fit": fit.to_dict() if fit else None}))
        self.next_t1 = next_t1
        return out


def test_sync_exchanges_are_logged_and_refit_offline_matches_live(tmp_path: Path) -> None:
    """Every raw exchange of a CLOCK_FIT event lands in /clock/sync; edge.clock.refit over the
    log's exchanges gives exactly the driver's live fits (the last one, and every /clock/fit)."""
    from edge.clock import refit
    from edge.recorder import schemas as S
    from edge.recorder.reading import iter_messages, log_files, read_sync_exchanges
    from edge.service.assemble import make_recorder

    FakeImu.plan = {}
    drivers: dict[str, Any] = {}

    def open_driver(name: str, uri: str) -> Any:
        if name == "camera":
            return FakeCamera(uri)
        drivers[name] = (FakeSyncImu if name == SEGMENTS[0] else FakeImu)(uri)
        return drivers[name]

    cfg = make_config(tmp_path, fuse=False)
    svc = Service(cfg, ServiceParts(recorder=make_recorder(cfg), open_driver=open_driver,
                                    notifier=Notifier(env={})), fuse=False)
    run_for(svc, 2.6)
    node = SEGMENTS[0]
    live = drivers[node].clock
    logged = read_sync_exchanges(tmp_path / "logs")
    assert set(logged) == {node}
    assert logged[node] == drivers[node].sent  # every exchange, in order, bit for bit
    fits = refit(logged[node])
    assert fits[-1] is not None and fits[-1] == live.fit
    assert fits[-1].skew_fitted and abs(fits[-1].skew_ppm - 40.0) < 20.0
    recorded = [S.ClockFitMsg.FromString(m.data)
                for m in iter_messages(log_files(tmp_path / "logs"), topics=["/clock/fit"])]
    offline = [f for f in fits if f is not None]
    assert len(recorded) == len(offline) > 50
    assert [r.offset_ns for r in recorded] == [f.offset_ns for f in offline]
    assert [r.drift_ppm for r in recorded] == [f.skew_ppm for f in offline]


def test_imu_demand_wakes_waiters_only_for_newer_samples() -> None:
    """ImuDemand.wait returns at once when samples newer than the waiter's are needed, sleeps
    its timeout otherwise, and is woken by need() of a newer time or by release()."""
    from edge.service.readers import ImuDemand

    d = ImuDemand()
    t = time.monotonic()
    assert d.wait(0, 0.05) is False and time.monotonic() - t >= 0.045
    d.need(1_000)
    assert d.wait(999, 5.0) is True  # at once
    t = time.monotonic()
    assert d.wait(1_000, 0.05) is False  # has what is needed: sleeps
    woke: list[float] = []

    def waiter() -> None:
        t0 = time.monotonic()
        d.wait(1_000, 5.0)
        woke.append(time.monotonic() - t0)

    th = threading.Thread(target=waiter)
    th.start()
    time.sleep(0.05)
    d.need(500)  # older than what the waiter has: keeps sleeping
    time.sleep(0.05)
    assert not woke
    d.need(2_000)
    th.join(2.0)
    assert woke and woke[0] < 1.0
    d.release()
    assert d.wait(10**12, 5.0) is True


def test_reorder_buffer_push_many_equals_one_push_each() -> None:
    """push_many gives what the same pushes one by one give: released items, late and forced
    counts, and the later releases (random deliveries of 4 sources, some late, a tiny cap)."""
    rng = np.random.default_rng(3)
    a = ReorderBuffer[int](5_000_000, max_items=8)
    b = ReorderBuffer[int](5_000_000, max_items=8)
    now, n = 0, 0
    for _ in range(300):
        now += int(rng.integers(0, 3_000_000))
        batch = []
        for _ in range(int(rng.integers(0, 12))):
            src = f"s{int(rng.integers(0, 4))}"
            batch.append((now - int(rng.integers(-1_000_000, 9_000_000)), n, src))
            n += 1
        got_a = [x for t, i, src in batch for x in a.push(t, i, now, src)]
        assert b.push_many(batch, now) == got_a
        assert a.release(now) == b.release(now)
        assert a.stats() == b.stats()
    assert a.drain() == b.drain() and a.stats().late > 0 and a.stats().forced > 0


def test_camera_reader_decodes_ahead_only_the_frames_the_fusion_will_take(
        tmp_path: Path) -> None:
    """The camera reader decodes a lazily decoded JPEG frame after delivering it only when the
    fusion is on, idle and not resting for its CPU budget (the decode then overlaps the frame's
    wait for the IMUs); otherwise the frame stays undecoded (recording needs its bytes only)."""
    data = _jpeg_bytes(np.full((48, 64, 3), 40, np.uint8))

    def frame() -> JpegFrame:
        return JpegFrame.from_jpeg("camera", 1, 0, 0, 0, data)

    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    rec_only, _ = make_service(tmp_path / "a", fuse=False)
    f = frame()
    rec_only._decode_ahead([f])
    assert not f.decoded
    svc, _ = make_service(tmp_path / "b", fuse=True, engine=FakeEngine())
    f = frame()
    svc._decode_ahead([f])
    assert f.decoded
    svc._fusion_busy = True  # a step is running: this frame may be replaced before it is taken
    f = frame()
    svc._decode_ahead([f])
    assert not f.decoded
    svc._fusion_busy = False
    svc._next_frame_s = time.monotonic() + 60.0  # resting for the CPU budget: it will be skipped
    svc._decode_ahead([f])
    assert not f.decoded


PERIOD_NS = 5_000_000  # FakeImu's 200 Hz


class GapEngine(FakeEngine):
    """Notes, for every frame, how far each node's newest sample fed before it lies behind the
    frame's time (ns; > 0: the engine would extrapolate), and offers that as
    ``last_extrapolation_ns`` as LiveFusion does."""

    def __init__(self) -> None:
        super().__init__()
        self.newest: dict[str, int] = {}
        self.gaps: list[dict[str, int]] = []
        self.order_ok = True
        self.last_extrapolation_ns: dict[str, int] = {}
        # per frame, how long after its own time it reached the engine (ns): the bus held it
        # at least this long. Measured from the frame's time, not from its arrival at the host,
        # so a camera thread the scheduler woke late cannot shorten it
        self.held_ns: list[int] = []

    def on_imu(self, s: ImuSample) -> None:
        super().on_imu(s)
        if s.t_sample_ns <= self.newest.get(s.node, -1):
            self.order_ok = False
        self.newest[s.node] = s.t_sample_ns

    def on_frame(self, f: Frame) -> Any:
        gap = {n: f.t_sample_ns - t for n, t in self.newest.items()}
        self.gaps.append(gap)
        self.held_ns.append(time.monotonic_ns() - f.t_sample_ns)
        # as LiveFusion: the nodes with samples missing (more than 1.5 periods behind)
        self.last_extrapolation_ns = {n: g for n, g in gap.items() if g > 1.5 * PERIOD_NS}
        return super().on_frame(f)


@pytest.mark.parametrize("lead_ms", [0.0, 25.0])
def test_frames_go_to_the_fusion_once_the_imus_are_within_the_lead(
        tmp_path: Path, lead_ms: float) -> None:
    """A frame reaches the fusion once every IMU has delivered samples within
    ``fusion_imu_lead_ms`` of its time (lead 0: once every IMU passed it, the old rule), after
    all delivered samples measured before it; each node's samples in order, none lost, and the
    recorder's log still in time order per node. With a lead, frames are fused before some
    node passed their time (the engine extrapolates: logged as a fusion INFO event)."""
    from edge.service.assemble import make_recorder

    # samples reach the host 15 ms after they are measured (a 3-sample SAMPLE frame at 225 Hz
    # arrives ~14 ms after its first sample)
    FakeImu.plan = {s: {"lag_s": 0.015} for s in SEGMENTS[:2]}
    cfg = make_config(tmp_path, fuse=True)
    engine = GapEngine()
    parts = ServiceParts(recorder=make_recorder(cfg), open_driver=open_fake, engine=engine,
                         publish=lambda rec, f, r: None, notifier=Notifier(env={}))
    # a long wait: every release here is by the lead rule, none by the deadline
    svc = Service(cfg, parts, fuse=True, fusion_imu_lead_ms=lead_ms, fusion_imu_wait_ms=1000.0)
    svc._bus.window_ns = 10**9  # nor by a source that paused coalescing (a loaded machine)
    run_for(svc, 1.6)
    c = svc.counters()
    # both nodes heard from; the last frames are handed over at shutdown whatever the IMUs
    both = [i for i, g in enumerate(engine.gaps) if len(g) == 2][2:-3]
    gaps = [engine.gaps[i] for i in both]
    assert len(gaps) > 15
    worst = [max(g.values()) for g in gaps]
    bus_ms = sorted(r / 1e6 for r, _, _ in list(svc.latency_parts_ns)[2:-3])
    assert max(worst) <= max(lead_ms * 1e6, PERIOD_NS)
    assert engine.order_ok
    assert engine.imu == sum(c.received[s] for s in SEGMENTS[:2])
    a = audit_dir(tmp_path / "logs", imu_seqs=True)
    assert a.valid
    for seg in SEGMENTS[:2]:
        assert a.imu_seqs[seg] == sorted(a.imu_seqs[seg])
        assert a.counts[f"/imu/{seg}"] + a.dropped(f"/imu/{seg}") == c.received[seg]
    logged = [m for src, kind, m in a.events if src == "fusion" and kind == "info"]
    if lead_ms:
        # samples 15 ms late: the frames go on at once, a few samples before them missing
        assert sum(w > 1.5 * PERIOD_NS for w in worst) > len(worst) // 2
        assert bus_ms[len(bus_ms) // 2] < 10.0
        assert logged and "extrapolated" in logged[0]
    else:
        # each frame waited for the sample after it (15 ms late, less at most one period),
        # counted from the frame's own time (its arrival at the host may be late on a loaded
        # machine, which shortened the bus's share of the wait, never this)
        held_ms = min(engine.held_ns[i] for i in both) / 1e6
        assert held_ms >= 15.0 - PERIOD_NS / 1e6
        assert svc.extrapolated_frames <= 3  # only frames handed over at shutdown
    # every frame fused over missing samples is logged, and only those
    assert svc.extrapolated_frames == sum(1 for g in engine.gaps
                                         if any(v > 1.5 * PERIOD_NS for v in g.values()))


def test_fusion_deadline_releases_a_frame_a_silent_imu_holds(tmp_path: Path) -> None:
    """A node that stops delivering (but is still active in the bus's window) holds a frame
    from the fusion for at most fusion_imu_wait_ms after it reached the host."""
    from edge.service.assemble import make_recorder

    FakeImu.plan = {}
    cfg = make_config(tmp_path, fuse=True)
    engine = GapEngine()
    parts = ServiceParts(recorder=make_recorder(cfg), open_driver=open_fake, engine=engine,
                         publish=lambda rec, f, r: None, notifier=Notifier(env={}))
    svc = Service(cfg, parts, fuse=True, fusion_imu_lead_ms=0.0, fusion_imu_wait_ms=5.0)
    svc._bus.window_ns = 10**10  # a silent source stays active: only the deadline releases
    run_for(svc, 1.2)
    parts_ms = [r / 1e6 for r, _, _ in svc.latency_parts_ns]
    assert len(parts_ms) > 15
    # released by the deadline (5 ms) or earlier, never after a node's 10 ms batch plus a tick
    assert sorted(parts_ms)[len(parts_ms) // 2] < 9.0
    with pytest.raises(Exception, match="must be >= 0"):
        Service(cfg, parts, fuse=True, fusion_imu_wait_ms=-1.0)


class EventEngine(FakeEngine):
    """An engine with its own decisions to log (as LiveFusion's automatic start): one event
    queued per frame, and every third frame's step fails after queueing it."""

    def __init__(self) -> None:
        super().__init__()
        self.queued: list[DriverEvent] = []
        self.n = 0

    def on_frame(self, f: Frame) -> Any:
        self.n += 1
        self.queued.append(DriverEvent("fusion", EventKind.INFO, f.t_sample_ns,
                                       f"engine decision {self.n}"))
        if self.n % 3 == 0:
            raise RuntimeError("a failing step")
        return super().on_frame(f)

    def drain_events(self) -> list[DriverEvent]:
        out, self.queued = self.queued, []
        return out


def test_the_engines_own_events_are_logged_even_when_its_step_fails(tmp_path: Path) -> None:
    """Events an engine queues (drain_events: automatic start, saved or refused camera) reach
    /events once each, including those of a step that raised."""
    from edge.service.assemble import make_recorder

    FakeImu.plan = {}
    cfg = make_config(tmp_path, fuse=True)
    engine = EventEngine()
    parts = ServiceParts(recorder=make_recorder(cfg), open_driver=open_fake, engine=engine,
                         publish=lambda rec, f, r: None, notifier=Notifier(env={}))
    svc = Service(cfg, parts, fuse=True)
    run_for(svc, 1.2)
    a = audit_dir(tmp_path / "logs")
    assert a.valid
    logged = [m for src, kind, m in a.events
              if src == "fusion" and kind == "info" and m.startswith("engine decision")]
    assert engine.n >= 6
    assert sorted(logged, key=lambda m: int(m.split()[-1])) == [
        f"engine decision {i}" for i in range(1, engine.n + 1)]
    assert engine.queued == []
