"""The whole service against the simulated rig, with faults on a timeline.

Used by the fault integration test and by ``kinefuse bench service``:

* five virtual IMU nodes (:class:`drivers.sim.virtual_node.VirtualNode`) speaking the wire
  protocol over pseudo-terminals, read by the real serial driver (``imu+serial://``), streaming a
  scenario's synthesised ICM-20948 samples in a loop;
* the camera: the scenario's rendered frames as JPEG files played in real time and in a loop by
  the file camera (``cam+file://...?realtime=1&loop=1``), behind :class:`SwitchableCamera` so a
  test can pull the plug;
* the fusion started from the scenario's first-frame joints and mounting (``fusion.init_file``,
  the rig's truth file), behind :class:`StallableEngine` so a test can stall it;
* the recorder on a :class:`NearlyFullFs`, whose free space a test can make nearly exhausted.

Faults are ``(t_s, name, callable)`` entries run by :func:`run_service` from its monitor loop.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from drivers.base import CameraDriver
from drivers.camera.common import JpegError, JpegFrame, check_jpeg
from drivers.errors import DeviceNotFound
from edge.config import Config, load_config
from edge.recorder.segment import FileSystem
from edge.types import SEGMENTS, Frame, RawImuBlock

ROOT = Path(__file__).resolve().parents[2]
SCENARIO = ROOT / "drivers" / "sim" / "scenarios" / "short_test.toml"
NS = 1_000_000_000


# --- assets -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RigAssets:
    """Rendered frames (JPEG files), the truth/init file and the IMU blocks of one scenario."""

    frames_dir: Path
    n_frames: int
    fps: float
    init_file: Path
    blocks: dict[str, RawImuBlock]
    scales: Any
    period_ns: int
    subject: Any

    @property
    def camera_uri(self) -> str:
        # %25 is "%" URL-encoded (the driver unquotes the path)
        return (f"cam+file://{self.frames_dir}/%2504d.jpg?realtime=1&loop=1"
                f"&fps={self.fps:g}#camera")


def prepare_assets(workdir: Path, scenario: Path = SCENARIO, seconds: float = 4.0,
                   frames: bool = True) -> RigAssets:
    """Render ``seconds`` of ``scenario`` (frames as JPEG, truth as .npz) into ``workdir``
    (``frames=False``: only the IMU blocks, for a process that runs the nodes)."""
    import cv2

    from drivers.sim.rig import Rig

    rig = Rig.from_scenario(scenario)
    fps = float(rig.scenario.camera.fps)
    n = min(rig.n_frames, int(round(seconds * fps)))
    period_ns = int(round(n / fps * NS))
    frames_dir = workdir / "frames"
    init = workdir / "init.npz"
    if frames:
        frames_dir.mkdir(parents=True, exist_ok=True)
        joints = np.zeros((n, 6, 2))
        for frame, truth in rig.frames(0, n):
            cv2.imwrite(str(frames_dir / f"{frame.seq:04d}.jpg"), frame.image,
                        [cv2.IMWRITE_JPEG_QUALITY, 90])
            joints[frame.seq] = truth.joints_2d
        mount = np.array([rig.nodes[s].mount_quat for s in SEGMENTS])
        np.savez(init, joints_2d=joints, mount_quat=mount)
    blocks = {}
    for s, b in rig.imu_blocks().items():
        keep = b.t_true_ns < period_ns
        blocks[s] = RawImuBlock(b.t_true_ns[keep], b.acc[keep], b.gyro[keep], b.mag[keep],
                                b.temp_c[keep], b.flags[keep])
    return RigAssets(frames_dir, n, fps, init, blocks, rig.imu_scales, period_ns, rig.subject)


class RigCamera(CameraDriver):
    """The scenario's rendered frames as a camera in step with the virtual nodes: frame ``k``
    shows scene time ``k / fps`` (looping every ``n_frames``) and is delivered at host time
    ``epoch_ns + k / fps``, the same mapping the nodes use for their samples, so the IMU and
    the video agree. ``t_sample_ns`` is the capture time. ``mode`` is what the camera costs
    the service, as a real one would:

    * ``"mjpeg"``: an MJPEG camera (V4L2 ``fourcc=MJPG``): each frame is its JPEG bytes
      (:attr:`edge.types.Frame.jpeg`, recorded as they are) in a
      :class:`drivers.camera.common.JpegFrame`, decoded only when the fusion reads its image;
    * ``"raw"``: a raw YUYV capture (the analog USB dongle of the shipped example config):
      the frames are held as YUYV 4:2:2 and converted to BGR on read (what OpenCV's V4L2
      backend does), no JPEG bytes, so the recorder must encode every frame.
    """

    schemes = ("cam+rig",)

    def __init__(self, assets: RigAssets, epoch_ns: int, name: str = "camera",
                 mode: str = "mjpeg") -> None:
        super().__init__(f"cam+rig://{assets.frames_dir}")
        if mode not in CAMERA_MODES:
            raise ValueError(f"camera mode {mode!r}; accepted: {', '.join(CAMERA_MODES)}")
        self.assets = assets
        self.epoch_ns = int(epoch_ns)
        self.name = name
        self.mode = mode
        self._jpeg: list[bytes] = []
        self._yuyv: list[np.ndarray] = []
        self._hw: list[tuple[int, int]] = []
        self._k = 0

    def _open(self) -> None:
        files = sorted(self.assets.frames_dir.glob("*.jpg"))
        if not files:
            raise DeviceNotFound(f"{self.uri}: no frames")
        self._jpeg = [f.read_bytes() for f in files]
        try:
            self._hw = [check_jpeg(b) for b in self._jpeg]
        except JpegError as exc:
            raise DeviceNotFound(f"{self.uri}: {exc}") from exc
        if self.mode == "raw":
            import cv2

            self._yuyv = []
            for k, b in enumerate(self._jpeg):
                bgr = cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_COLOR)
                if bgr is None:
                    raise DeviceNotFound(f"{self.uri}: frame {k} does not decode")
                self._yuyv.append(bgr_to_yuyv(bgr))
        period = NS / self.assets.fps
        # start at the frame due now, as a camera that was already running would
        self._k = max(0, int((time.monotonic_ns() - self.epoch_ns) / period) + 1)

    def _read(self, timeout: float) -> Frame | None:
        import cv2

        due = self.epoch_ns + int(round(self._k * NS / self.assets.fps))
        wait = (due - time.monotonic_ns()) / NS
        if wait > timeout:
            time.sleep(max(timeout, 0.0))
            return None
        if wait > 0:
            time.sleep(wait)
        f: Frame
        if self.mode == "raw":
            image = cv2.cvtColor(self._yuyv[self._k % len(self._yuyv)], cv2.COLOR_YUV2BGR_YUYV)
            f = Frame(self.name, self._k, due, time.monotonic_ns(), due - self.epoch_ns,
                      np.asarray(image, dtype=np.uint8))
        else:
            # as the V4L2 backend delivers an MJPEG buffer: markers checked, decoded on demand
            jpeg = self._jpeg[self._k % len(self._jpeg)]
            f = JpegFrame.from_jpeg(self.name, self._k, due, time.monotonic_ns(),
                                    due - self.epoch_ns, jpeg, self._hw[self._k % len(self._hw)])
        self._k += 1
        return f

    def _close(self) -> None:
        self._jpeg = []
        self._yuyv = []


CAMERA_MODES = ("mjpeg", "raw")


def bgr_to_yuyv(image: np.ndarray) -> np.ndarray:
    """HxWx3 BGR (W even) -> HxWx2 YUYV 4:2:2 (Y0 U Y1 V), as a raw V4L2 capture delivers:
    BT.601 limited range (Y 16..235, Cb/Cr 16..240), the range OpenCV's YUV2BGR_YUYV expects;
    chroma of the even column."""
    import cv2

    ycc = cv2.cvtColor(image, cv2.COLOR_BGR2YCrCb).astype(np.float32)  # full range
    y = 16.0 + (219.0 / 255.0) * ycc[:, :, 0]
    cr = 128.0 + (224.0 / 255.0) * (ycc[:, 0::2, 1] - 128.0)
    cb = 128.0 + (224.0 / 255.0) * (ycc[:, 0::2, 2] - 128.0)
    out = np.empty(image.shape[:2] + (2,), np.uint8)
    out[:, :, 0] = np.rint(y)
    out[:, 0::2, 1] = np.rint(cb)
    out[:, 1::2, 1] = np.rint(cr)
    return out


class LoopedSource:
    """A virtual node's sample source repeating one block every ``period_ns`` for ever."""

    def __init__(self, block: RawImuBlock, period_ns: int) -> None:
        self.block = block
        self.period = int(period_ns)

    def __call__(self, t_from_ns: int, t_to_ns: int) -> RawImuBlock:
        b = self.block
        parts = []
        for loop in range(t_from_ns // self.period, (max(t_to_ns, 1) - 1) // self.period + 1):
            off = loop * self.period
            sel = (b.t_true_ns >= t_from_ns - off) & (b.t_true_ns < t_to_ns - off)
            if sel.any():
                parts.append(RawImuBlock(b.t_true_ns[sel] + off, b.acc[sel], b.gyro[sel],
                                         b.mag[sel], b.temp_c[sel], b.flags[sel]))
        if not parts:
            e = np.zeros(0, bool)
            return RawImuBlock(b.t_true_ns[e], b.acc[e], b.gyro[e], b.mag[e], b.temp_c[e],
                               b.flags[e])
        return RawImuBlock(*(np.concatenate([getattr(p, f) for p in parts]) for f in
                             ("t_true_ns", "acc", "gyro", "mag", "temp_c", "flags")))


def start_nodes(assets: RigAssets, link_dir: Path) -> tuple[dict[str, Any], int]:
    """Five started virtual nodes, one per segment, streaming the scenario in a loop, and the
    host time (ns) at which their scene time 0 was (for :class:`RigCamera`)."""
    from drivers.sim.virtual_node import VirtualNode, VirtualNodeParams

    epoch = time.monotonic_ns()
    nodes = {}
    for i, seg in enumerate(SEGMENTS):
        p = VirtualNodeParams(name=seg, node_id=i + 1, serial=0x4B460001 + i, seed=i)
        nodes[seg] = VirtualNode(p, LoopedSource(assets.blocks[seg], assets.period_ns),
                                 assets.scales, link_dir=link_dir).start()
    return nodes, epoch


def rig_open_driver(assets: RigAssets, epoch_ns: int, switch: CameraSwitch | None = None,
                    camera_mode: str = "mjpeg") -> Callable[[str, str], Any]:
    """``open_driver`` for :class:`edge.service.core.ServiceParts`: the IMUs by their URIs
    (the virtual nodes' ptys), the camera as a :class:`RigCamera` in step with the nodes (the
    configured ``cam+file`` URI names the same frames, for tools that read the config), behind
    a :class:`SwitchableCamera` when a ``switch`` is given."""
    from edge.service.core import default_open_driver

    def open_driver(name: str, uri: str) -> Any:
        if name != "camera":
            return default_open_driver(name, uri)
        cam = RigCamera(assets, epoch_ns, mode=camera_mode)
        return SwitchableCamera(cam, switch) if switch is not None else cam

    return open_driver


def rig_config(workdir: Path, imu_uris: dict[str, str], camera_uri: str, *, fuse: bool,
               init_file: Path | None, watchdog_s: float = 10.0) -> Config:
    """The service configuration for the rig run (written to ``workdir/kinefuse.toml``)."""
    lines = ['[device]\nname = "rig"']
    lines += [f'[imu.{s}]\nuri = "{u}"' for s, u in imu_uris.items()]
    lines.append(f'[camera]\nuri = "{camera_uri}"\nfps = 25.0')
    lines.append(f'[recorder]\ndir = "{workdir / "logs"}"\nkeep_free_mb = 100\n'
                 "segment_max_s = 10\njpeg_quality = 80")
    lines.append(f"[fusion]\nenabled = {'true' if fuse else 'false'}"
                 + (f'\ninit_file = "{init_file}"' if init_file else ""))
    lines.append(f'[service]\nstatus_socket = "{workdir / "status.sock"}"\n'
                 f"watchdog_s = {watchdog_s}")
    workdir.mkdir(parents=True, exist_ok=True)
    p = workdir / "kinefuse.toml"
    p.write_text("\n\n".join(lines) + "\n")
    return load_config(p, env={})


# --- fault injectors ----------------------------------------------------------------------------
class CameraSwitch:
    """Shared state of :class:`SwitchableCamera`: ``unplug(s)`` makes the camera vanish."""

    def __init__(self) -> None:
        self.unplugged_until = 0.0

    def unplug(self, seconds: float) -> None:
        self.unplugged_until = time.monotonic() + seconds

    @property
    def unplugged(self) -> bool:
        return time.monotonic() < self.unplugged_until


class SwitchableCamera(CameraDriver):
    """A camera driver in front of another one that fails like a pulled USB dongle: ``read``
    raises DeviceNotFound, and ``open`` too until the switch plugs it back."""

    def __init__(self, inner: CameraDriver, switch: CameraSwitch) -> None:
        super().__init__(inner.uri)
        self.inner = inner
        self.switch = switch

    @property
    def info(self) -> str:
        return self.inner.info

    def _open(self) -> None:
        if self.switch.unplugged:
            raise DeviceNotFound(f"{self.uri}: no such device (unplugged)")
        self.inner.open()

    def _read(self, timeout: float) -> Frame | None:
        if self.switch.unplugged:
            raise DeviceNotFound(f"{self.uri}: device disconnected")
        for ev in self.inner.poll_events():
            self._emit(ev)
        return self.inner.read(timeout)

    def _close(self) -> None:
        self.inner.close()


class StallableEngine:
    """A fusion engine in front of another one; ``stall(s)`` blocks its next frame for that
    long (as a stuck computation would)."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self._stall_s = 0.0
        self.step_ns: list[int] = []  # wall time of each on_frame
        self.step_cpu_ns: list[int] = []  # the fusion thread's CPU time of each on_frame

    def stall(self, seconds: float) -> None:
        self._stall_s = seconds

    @property
    def last_extrapolation_ns(self) -> Any:
        """The inner engine's (LiveFusion.last_extrapolation_ns), None when it has none."""
        return getattr(self.inner, "last_extrapolation_ns", None)

    def on_imu(self, sample: Any) -> None:
        self.inner.on_imu(sample)

    def on_frame(self, frame: Frame) -> Any:
        if self._stall_s:
            s, self._stall_s = self._stall_s, 0.0
            time.sleep(s)
        t0 = time.perf_counter_ns()
        c0 = time.thread_time_ns()
        out = self.inner.on_frame(frame)
        self.step_cpu_ns.append(time.thread_time_ns() - c0)
        self.step_ns.append(time.perf_counter_ns() - t0)
        return out


class NearlyFullFs(FileSystem):
    """The recorder's file system, whose free space can be made to look nearly exhausted.

    The recorder's retention deletes the oldest finished segments to keep its free-space floor;
    what they held is tallied in ``deleted`` (an audit) before they go, so a run can still
    account for every sample (logged, dropped with a record, or deleted by retention)."""

    def __init__(self) -> None:
        from edge.service.audit import SessionAudit

        self.fake_free: int | None = None
        self.deleted = SessionAudit()

    def free_bytes(self, directory: Path) -> int:
        if self.fake_free is not None:
            return self.fake_free
        return super().free_bytes(directory)

    def remove(self, path: Path) -> None:
        from edge.service.audit import audit_file

        if path.name.endswith(".mcap"):
            try:
                audit_file(path, self.deleted)
            except Exception as exc:  # noqa: BLE001 - an unreadable file is itself a finding
                self.deleted.invalid[str(path)] = f"{type(exc).__name__}: {exc}"
        super().remove(path)


# --- the run ------------------------------------------------------------------------------------
def rss_bytes() -> int:
    """Resident set size of this process (Linux /proc)."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


@dataclass
class RunReport:
    wall_s: float
    cpu_s: float
    ready_after_s: float | None
    rss: list[tuple[float, int]] = field(default_factory=list)  # (t_s, bytes)
    statuses: list[dict[str, Any]] = field(default_factory=list)  # one per second
    faults_done: list[tuple[float, str]] = field(default_factory=list)
    notify: list[bytes] = field(default_factory=list)
    service: Any = None

    def cpu_pct(self) -> float:
        return 100.0 * self.cpu_s / self.wall_s if self.wall_s > 0 else float("nan")


Fault = tuple[float, str, Callable[[], None]]


def run_service(svc: Any, duration_s: float, faults: list[Fault] = (),  # type: ignore[assignment]
                *, measure_from_s: float = 0.0, notify_sock: Any = None,
                status_every_s: float = 1.0) -> RunReport:
    """Run ``svc`` (an :class:`edge.service.core.Service`) for ``duration_s``, applying
    ``faults`` at their times; CPU is measured from ``measure_from_s`` to the end (process
    time, all threads), RSS sampled every second. Stops the service cleanly at the end."""
    pending = sorted(faults, key=lambda f: f[0])
    report = RunReport(0.0, 0.0, None, service=svc)
    t0 = time.monotonic()
    svc.start()
    cpu_mark: tuple[float, float] | None = None
    next_sample = 0.0
    try:
        while True:
            now = time.monotonic() - t0
            if now >= duration_s:
                break
            while pending and pending[0][0] <= now:
                t, name, fn = pending.pop(0)
                fn()
                report.faults_done.append((now, name))
            svc.poll()
            if report.ready_after_s is None and svc.ready:
                report.ready_after_s = now
            if cpu_mark is None and now >= measure_from_s:
                cpu_mark = (time.monotonic(), time.process_time())
            if now >= next_sample:
                next_sample += status_every_s
                report.rss.append((now, rss_bytes()))
                report.statuses.append(svc.status())
            if notify_sock is not None:
                try:
                    while True:
                        report.notify.append(notify_sock.recv(4096))
                except (BlockingIOError, TimeoutError):
                    pass
            time.sleep(0.05)
        if cpu_mark is not None:
            report.wall_s = time.monotonic() - cpu_mark[0]
            report.cpu_s = time.process_time() - cpu_mark[1]
    finally:
        svc.shutdown()
    return report


def latency_ms(svc: Any, skip_first: int = 0) -> NDArray[np.float64]:
    lat = np.asarray(list(svc.latencies_ns)[skip_first:], dtype=np.float64) / 1e6
    return lat


# --- the fault run (the integration test runs one cycle, ``kinefuse bench service --soak`` many)
CYCLE_S = 21.0  # one cycle of faults, from the disk filling up to the end of the fusion stall


def fault_cycle(t0: float, nodes: dict[str, Any], switch: CameraSwitch,
                engine: StallableEngine, fs: NearlyFullFs, floor_bytes: int) -> list[Fault]:
    """One cycle of every fault, starting at ``t0`` s: the disk nearly full (3 s), a node
    unplugged for 2 s, a node rebooted, a corrupt link (3 s, 5 % of frames), the camera pulled
    for 2.5 s, the fusion stalled for 3 s (ending at ``t0 + CYCLE_S``)."""
    from drivers.sim.virtual_node import NodeFaults

    def disk(free: int | None) -> Callable[[], None]:
        def f() -> None:
            fs.fake_free = free
        return f

    return [
        (t0 + 0.0, "disk nearly full", disk(int(0.6 * floor_bytes))),
        (t0 + 3.0, "disk space back", disk(None)),
        (t0 + 4.0, "unplug left_forearm 2 s", lambda: nodes["left_forearm"].unplug(2.0)),
        (t0 + 8.0, "reboot right_upper_arm", lambda: nodes["right_upper_arm"].reboot()),
        (t0 + 10.0, "corrupt torso link",
         lambda: nodes["torso"].set_faults(NodeFaults(corrupt_prob=0.05))),
        (t0 + 13.0, "torso link clean", lambda: nodes["torso"].set_faults(NodeFaults())),
        (t0 + 14.0, "camera unplugged 2.5 s", lambda: switch.unplug(2.5)),
        (t0 + 18.0, "fusion stalled 3 s", lambda: engine.stall(3.0)),
    ]


@dataclass
class FaultRun:
    """Everything a fault run leaves for its checks."""

    service: Any
    report: RunReport
    audit: Any
    sent: dict[str, int]
    work: Path
    deleted: Any = None  # SessionAudit of the segments retention deleted during the run


def fault_run(work: Path, duration_s: float, *, cycles_from_s: float = 3.0,
              frames_s: float = 2.0) -> FaultRun:
    """The whole service (record and fuse) on the virtual rig for ``duration_s`` with fault
    cycles every :data:`CYCLE_S` + 3 s from ``cycles_from_s``; returns the run and the audit of
    its logs. A datagram socket stands in for systemd's notify socket."""
    import socket

    from edge.recorder.recorder import Recorder
    from edge.service.assemble import recorder_config, session_metadata, write_dropout
    from edge.service.audit import audit_dir
    from edge.service.core import Service, ServiceParts
    from edge.service.fusion import LiveFusion, publish_result
    from edge.service.sdnotify import Notifier

    assets = prepare_assets(work, seconds=frames_s)
    nodes, epoch = start_nodes(assets, work)
    notify_path = work / "notify.sock"
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify.bind(str(notify_path))
    notify.setblocking(False)
    try:
        cfg = rig_config(work, {s: n.uri for s, n in nodes.items()}, assets.camera_uri,
                         fuse=True, init_file=assets.init_file, watchdog_s=10.0)
        fs = NearlyFullFs()
        switch = CameraSwitch()
        engine = StallableEngine(LiveFusion.from_config(cfg))
        rec = Recorder(recorder_config(cfg), session_metadata(cfg), fs=fs)
        svc = Service(cfg, ServiceParts(
            recorder=rec, open_driver=rig_open_driver(assets, epoch, switch), engine=engine,
            publish=publish_result, dropout=write_dropout,
            notifier=Notifier(env={"NOTIFY_SOCKET": str(notify_path)})))
        floor = int(cfg.recorder.keep_free_mb * 1e6)
        faults: list[Fault] = []
        t = cycles_from_s
        while t + CYCLE_S <= duration_s - 3.0 or not faults:
            faults += fault_cycle(t, nodes, switch, engine, fs, floor)
            t += CYCLE_S + 3.0
        report = run_service(svc, duration_s, faults, notify_sock=notify)
        sent = {s: n.counters.samples_sent for s, n in nodes.items()}
    finally:
        for n in nodes.values():
            n.stop()
        notify.close()
    return FaultRun(svc, report, audit_dir(work / "logs"), sent, work, fs.deleted)


def host_dropped(dropouts: dict[str, int]) -> int:
    """Dropped on the host (queues, disk), not lost before reaching it (``device`` reasons)."""
    return sum(n for reason, n in dropouts.items() if not reason.startswith("device"))


def accounting(run: FaultRun) -> dict[str, dict[str, int]]:
    """Per source: samples received by the host, logged (in the logs left at the end, plus in
    segments the recorder's retention deleted on the nearly full disk, ``retention``) and
    dropped on the host with a dropout record."""
    c = run.service.counters()
    gone = run.deleted
    out = {}
    for src in c.received:
        topic = "/camera/image" if src == "camera" else f"/imu/{src}"
        kept = run.audit.counts.get(topic, 0)
        deleted = gone.counts.get(topic, 0) if gone is not None else 0
        dropped = host_dropped(run.audit.dropouts.get(topic, {}))
        if gone is not None:
            dropped += host_dropped(gone.dropouts.get(topic, {}))
        out[src] = {"received": c.received[src], "logged": kept + deleted, "retention": deleted,
                    "dropped": dropped}
    return out


def rss_growth(report: RunReport, warm_s: float, window_s: float = 8.0) -> tuple[float, float,
                                                                                 float]:
    """(level after warm-up, level at the end, relative growth): medians of the 1 Hz RSS
    samples over ``window_s`` after ``warm_s`` and over the last ``window_s``."""
    rss = np.array(report.rss, dtype=np.float64)
    t = rss[:, 0]
    ref = float(np.median(rss[(t >= warm_s) & (t < warm_s + window_s), 1]))
    end = float(np.median(rss[t >= t[-1] - window_s, 1]))
    return ref, end, (end - ref) / ref
