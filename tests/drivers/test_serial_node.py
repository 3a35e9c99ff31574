"""The serial node driver end to end against the virtual node over a pty: streaming, scaling,
clock sync, corruption, loss, unplug, reboot, version mismatch, configuration, URIs.

Robust on a loaded 2-core machine: generous deadlines, assertions on counts and on ground truth,
never on timing."""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from drivers.errors import DeviceMismatch, DeviceNotFound, DriverError
from drivers.imu.serial_node import SerialNodeDriver, SerialNodeParams
from drivers.registry import open_imu
from drivers.sim.node_clock import NodeClockParams
from drivers.sim.virtual_node import NodeFaults, VirtualNode, VirtualNodeParams
from edge.types import EventKind, ImuSample
from firmware_proto.messages import PROTOCOL_VERSION

CLOCK = NodeClockParams(offset_us=(1 << 32) - 3_000_000, skew_ppm=-70.0, jitter_us=2.0)


@pytest.fixture
def make_node(tmp_path: Path) -> Iterator[Callable[..., VirtualNode]]:
    nodes: list[VirtualNode] = []

    def make(**kw: object) -> VirtualNode:
        params = VirtualNodeParams(**{"name": "left_forearm", "node_id": 3, "clock": CLOCK,
                                      "seed": 11, **kw})  # type: ignore[arg-type]
        node = VirtualNode(params, link_dir=tmp_path).start()
        nodes.append(node)
        return node

    yield make
    for n in nodes:
        n.stop()
        assert n.error is None, f"virtual node crashed: {n.error!r}"


def serial_driver(uri: str) -> SerialNodeDriver:
    """The registry's backend for ``uri`` (typed for the tests)."""
    drv = open_imu(uri)
    assert isinstance(drv, SerialNodeDriver)
    return drv


def collect(drv: SerialNodeDriver, until: Callable[[list[ImuSample]], bool],
            deadline_s: float = 30.0) -> list[ImuSample]:
    got: list[ImuSample] = []
    t_end = time.monotonic() + deadline_s
    while not until(got):
        assert time.monotonic() < t_end, f"only {len(got)} samples before the deadline"
        got += drv.read(0.1)
    return got


def test_streams_scaled_samples_with_synced_times(make_node: Callable[..., VirtualNode]) -> None:
    node = make_node()
    with (drv := serial_driver(node.uri)):
        assert isinstance(drv, SerialNodeDriver)
        assert "ICM-20948" in drv.info and "left_forearm" in drv.info
        got = collect(drv, lambda g: len(g) >= 900)  # 4 s at 225 Hz
        node.report_error(3, "AK09916 not found")
        events: list = []
        t_end = time.monotonic() + 30
        while not ({EventKind.ERROR, EventKind.STATUS} <= {e.kind for e in events}):
            assert time.monotonic() < t_end, [e.kind for e in events]
            got += drv.read(0.1)
            events += drv.poll_events()
        st = drv.stats()
    # the node's ERROR and 1 Hz STATUS messages become events
    err = next(e for e in events if e.kind == EventKind.ERROR)
    assert "AK09916 not found" in err.message and err.data["code"] == 3
    status = next(e for e in events if e.kind == EventKind.STATUS)
    assert status.data["battery_mv"] == 3900 and status.data["uptime_ms"] > 0
    assert st.node_status["rx_frames"] > 0
    assert st.frames_lost == 0 and st.samples_lost == 0 and st.decoder_errors["crc"] == 0
    info = st.info
    assert info is not None and info.node_id == 3 and info.odr_hz == 225.0
    s = got[-1]
    assert s.node == "left_forearm"
    np.testing.assert_allclose(s.acc_mps2, np.array(s.acc_raw) * info.acc_scale)
    np.testing.assert_allclose(s.gyro_rps, np.array(s.gyro_raw) * info.gyro_scale)
    np.testing.assert_allclose(s.mag_ut, np.array(s.mag_raw) * info.mag_scale)
    assert 25.0 < s.temp_c < 40.0
    # the synthetic motion has no linear acceleration: |acc| is gravity
    norms = [float(np.linalg.norm(x.acc_mps2)) for x in got]
    assert abs(np.median(norms) - 9.81) < 0.1
    # device clock wrapped during the run (offset 3 s before the wrap) and times stay monotonic
    assert min(x.t_device_us for x in got) < 1_000_000 < max(x.t_device_us for x in got)
    t = np.array([x.t_sample_ns for x in got])
    assert np.all(np.diff(t) > 0)
    assert [x.seq for x in got] == list(range(len(got)))  # nothing lost: consecutive
    assert drv.scales is not None and drv.scales.odr_hz == 225.0
    # against the node's true clock, after the first second of syncing
    err_us = np.array([x.t_sample_ns - node.true_host_ns(x.t_device_us) for x in got[225:]]) / 1e3
    assert np.sqrt(np.mean(err_us**2)) < 1000.0
    assert all(x.t_recv_ns >= x.t_sample_ns - 2_000_000 for x in got)
    assert st.fit is not None and st.sync_exchanges >= 20


def test_counts_loss_and_corruption_as_drops(make_node: Callable[..., VirtualNode]) -> None:
    node = make_node(faults=NodeFaults(loss_prob=0.05, corrupt_prob=0.05))
    params = SerialNodeParams(port=str(node.port), name="lf")
    with (drv := SerialNodeDriver(node.uri, params)):
        got = collect(drv, lambda g: len(g) >= 700)
        st = drv.stats()
        drops = [e for e in drv.poll_events() if e.kind == EventKind.DROPS]
    c = node.counters
    damaged = c.frames_lost_injected + c.frames_corrupted + c.frames_lost_tx_full
    assert damaged > 5
    # every lost or damaged frame is a sequence gap (the last few may not be seen yet)
    assert damaged - 3 <= st.frames_lost <= damaged
    assert st.decoder_errors["crc"] + st.decoder_errors["cobs"] + st.decoder_errors["short"] \
        + st.decoder_errors["payload"] + st.decoder_errors["too_long"] >= c.frames_corrupted - 3
    assert st.samples_lost > 0
    # every sample gap is reported with its size and host time span, as the service records it
    assert sum(e.data["samples_lost"] for e in drops) == st.samples_lost
    for e in drops:
        assert got[0].t_sample_ns < e.data["t_first_ns"] <= e.data["t_last_ns"] < e.t_ns


def test_unplug_reports_reconnects_and_keeps_samples(make_node: Callable[..., VirtualNode]) -> None:
    node = make_node()
    with (drv := serial_driver(node.uri)):
        first = collect(drv, lambda g: len(g) >= 300)
        drv.poll_events()
        before = drv.stats().samples
        node.unplug(1.0)
        # do not read for a while: samples already received must wait in the queue
        t_end = time.monotonic() + 30
        kinds: list[EventKind] = []
        while EventKind.CONNECTED not in kinds:
            assert time.monotonic() < t_end, "no reconnect"
            time.sleep(0.2)
            kinds += [e.kind for e in drv.poll_events()]
        assert kinds.index(EventKind.DISCONNECTED) < kinds.index(EventKind.CONNECTED)
        rest = collect(drv, lambda g: len(g) >= 300 + (before - len(first)))
        st = drv.stats()
    everything = first + rest
    seq = np.array([x.seq for x in everything])
    assert np.all(np.diff(seq) > 0) and np.max(np.diff(seq)) > 150  # the gap shows in seq
    assert st.reconnects == 1
    assert len(everything) >= before  # nothing received before the unplug was lost
    t = [x.t_device_us for x in everything]
    assert len(set(t)) == len(t)  # no duplicates
    assert st.samples_lost >= 150  # about 1 s of samples did not exist on the link


@pytest.mark.parametrize("counter", [True, False], ids=["boot-counter", "no-boot-counter"])
def test_reboot_is_detected_and_streaming_resumes(make_node: Callable[..., VirtualNode],
                                                  counter: bool) -> None:
    node = make_node(persistent_boot_count=counter)
    with (drv := serial_driver(node.uri)):
        collect(drv, lambda g: len(g) >= 200)
        node.reboot()
        t_end = time.monotonic() + 30
        events: list = []
        while not any(e.kind == EventKind.REBOOT for e in events):
            assert time.monotonic() < t_end, "reboot not detected"
            drv.read(0.1)
            events += drv.poll_events()
        after = collect(drv, lambda g: len(g) >= 450)
        st = drv.stats()
        assert node.streaming
    t_end = time.monotonic() + 10
    while node.streaming:  # close() stops the stream
        assert time.monotonic() < t_end, "close() did not stop the stream"
        time.sleep(0.05)
    assert st.reboots == 1 and st.info is not None
    assert st.info.boot_count == (2 if counter else 1)
    assert st.fit is not None and st.fit.boot == st.info.boot_count
    err_us = np.array([x.t_sample_ns - node.true_host_ns(x.t_device_us, boot=2)
                       for x in after[225:]]) / 1e3
    assert np.sqrt(np.mean(err_us**2)) < 1000.0
    assert st.frames_lost == 0


def test_other_protocol_version_tells_the_user_to_reflash(
        make_node: Callable[..., VirtualNode]) -> None:
    node = make_node(protocol_version=PROTOCOL_VERSION ^ 0x0101)
    drv = open_imu(node.uri)
    with pytest.raises(DeviceMismatch, match="Reflash the node") as exc:
        drv.open()
    assert f"{PROTOCOL_VERSION ^ 0x0101:#06x}" in str(exc.value)
    drv.close()


def test_configuration_ranges_and_refusal(make_node: Callable[..., VirtualNode]) -> None:
    node = make_node()
    with (drv := serial_driver(node.uri + "&acc_fs=16&gyro_fs=500&spf=5")):
        got = collect(drv, lambda g: len(g) >= 200)
        info = drv.stats().info
    assert info is not None and info.acc_fs_g == 16 and info.samples_per_frame == 5
    assert info.acc_scale == pytest.approx(9.80665 / 2048, rel=1e-6)
    assert abs(np.median([np.linalg.norm(x.acc_mps2) for x in got[50:]]) - 9.81) < 0.15
    drv2 = open_imu(node.uri + "&odr=100")
    with pytest.raises(DeviceMismatch, match="refused the configuration.*odr_hz"):
        drv2.open()
    drv2.close()


def test_a_node_that_already_streams_gets_clock_synced_times(
        make_node: Callable[..., VirtualNode]) -> None:
    """A host restart: the node streams before the handshake; those samples wait for a fit."""
    import serial

    from firmware_proto.codec import encode, make

    node = make_node()
    port = serial.serial_for_url(str(node.port), baudrate=921600, timeout=0.1)
    port.write(encode(make("CONFIG", node=0xFF, seq=0, odr_hz=0, acc_fs_g=0, gyro_fs_dps=0,
                           samples_per_frame=3, streaming=1)))
    t_end = time.monotonic() + 30
    while not node.streaming:
        assert time.monotonic() < t_end
        port.read(1000)
    port.close()
    with (drv := serial_driver(node.uri)):
        got = collect(drv, lambda g: len(g) >= 100)
        st = drv.stats()
    assert st.unsynced_samples == 0
    err_us = np.array([x.t_sample_ns - node.true_host_ns(x.t_device_us) for x in got]) / 1e3
    assert np.max(np.abs(err_us)) < 5000.0  # from the very first sample on


def test_samples_wait_for_the_first_clock_fit(make_node: Callable[..., VirtualNode]) -> None:
    """Slow SYNC responses: the first samples arrive before any fit and are held, not
    stamped with their receive time, and none is lost."""
    held = [0]

    class Probe(SerialNodeDriver):
        def _on_samples(self, m: object, t_recv: int) -> None:
            held[0] = max(held[0], len(self._held))
            super()._on_samples(m, t_recv)  # type: ignore[arg-type]

    node = make_node(faults=NodeFaults(sync_jitter_us=150_000.0))
    with (drv := Probe(node.uri)):
        got = collect(drv, lambda g: len(g) >= 200)
        st = drv.stats()
    assert held[0] > 0
    assert st.unsynced_samples == 0
    assert [x.seq for x in got] == list(range(len(got)))


def test_another_node_on_the_port_after_a_replug(make_node: Callable[..., VirtualNode],
                                                 tmp_path: Path) -> None:
    first = make_node()
    with (drv := serial_driver(first.uri)):
        collect(drv, lambda g: len(g) >= 100)
        first.stop()  # unplugged for good; another node appears behind the same path
        second = VirtualNode(VirtualNodeParams(
            name="left_forearm", node_id=9, serial=0x4B46FFFF, seed=5,
            clock=NodeClockParams(offset_us=77, skew_ppm=40.0)), link_dir=tmp_path).start()
        try:
            t_end = time.monotonic() + 30
            events: list = []
            while not any(e.kind == EventKind.INFO for e in events):
                assert time.monotonic() < t_end, "the new node was not noticed"
                drv.read(0.1)
                events += drv.poll_events()
            got = collect(drv, lambda g: len(g) >= 450)
            st = drv.stats()
        finally:
            second.stop()
    assert st.info is not None and st.info.serial == 0x4B46FFFF and st.reboots == 0
    err_us = np.array([x.t_sample_ns - second.true_host_ns(x.t_device_us)
                       for x in got[225:]]) / 1e3
    assert np.sqrt(np.mean(err_us**2)) < 1000.0


def test_a_second_reader_is_refused_clearly(make_node: Callable[..., VirtualNode]) -> None:
    node = make_node()
    with open_imu(node.uri):
        with pytest.raises(DeviceNotFound, match="another program"):
            open_imu(node.uri).open()


def test_missing_port_and_silent_port() -> None:
    with pytest.raises(DeviceNotFound, match="cannot open"):
        open_imu("imu+serial:///dev/does-not-exist-kinefuse").open()
    # loop:// works through serial_for_url: our own HELLO comes back, no node answers
    params = SerialNodeParams(port="loop://", name="loop", handshake_timeout_s=0.6)
    with pytest.raises(DeviceNotFound, match="no INFO"):
        SerialNodeDriver("imu+serial://loop://", params).open()


def test_spy_url_logs_the_traffic(make_node: Callable[..., VirtualNode],
                                  capsys: pytest.CaptureFixture[str]) -> None:
    node = make_node()
    # (spy's file= option leaves its log file open on close, a pyserial quirk: log to stderr)
    with (drv := serial_driver(f"imu+serial://spy://{node.port}?color&name=spied")):
        assert drv.params.port == f"spy://{node.port}?color="
        collect(drv, lambda g: len(g) >= 30)
    assert len(capsys.readouterr().err) > 100


def test_uri_options() -> None:
    p = SerialNodeParams.from_uri("imu+serial:///dev/ttyACM1?baud=115200&node=4&spf=2&sync=0.5")
    assert (p.port, p.name, p.baud, p.node_id, p.samples_per_frame, p.sync_period_s) == (
        "/dev/ttyACM1", "ttyACM1", 115200, 4, 2, 0.5)
    with pytest.raises(DriverError, match="spf=40"):
        SerialNodeParams.from_uri("imu+serial:///dev/ttyACM1?spf=40")
    with pytest.raises(DriverError, match="baud='fast'"):
        SerialNodeParams.from_uri("imu+serial:///dev/ttyACM1?baud=fast")
    with pytest.raises(DriverError, match="names no port"):
        SerialNodeParams.from_uri("imu+serial://?name=x")


def test_coalesced_reads_lose_nothing_and_keep_the_clock(
        make_node: Callable[..., VirtualNode]) -> None:
    """coalesce=0.03 (several SAMPLE frames per wake-up; SYNC answers still read promptly):
    every sample, in order, scaled, on the node's true clock as without it."""
    node = make_node()
    with (drv := serial_driver(node.uri + "&coalesce=0.03")):
        assert drv.params.coalesce_s == 0.03
        got = collect(drv, lambda g: len(g) >= 700)
        st = drv.stats()
    assert st.samples_lost == 0 and [x.seq for x in got] == list(range(len(got)))
    assert st.info is not None
    np.testing.assert_allclose(got[-1].acc_mps2, np.array(got[-1].acc_raw) * st.info.acc_scale)
    err_us = np.array([x.t_sample_ns - node.true_host_ns(x.t_device_us) for x in got[225:]]) / 1e3
    assert np.sqrt(np.mean(err_us**2)) < 1000.0
    assert st.fit is not None and st.fit.rtt_min_ns < 20_000_000  # t4 not delayed by coalescing
    with pytest.raises(DriverError, match="coalesce=1.0"):
        SerialNodeParams.from_uri("imu+serial:///dev/ttyACM1?coalesce=1")


def test_demand_coalesces_reads_until_newer_samples_are_needed(
        make_node: Callable[..., VirtualNode]) -> None:
    """set_demand(demand, 0.2): while nobody needs newer samples the driver handles several
    SAMPLE frames per wake-up (far fewer reads than frames); once demand.need(t) asks for
    samples up to t, one at least that recent is read within a SAMPLE frame's period or so,
    not after the 0.2 s coalescing wait; nothing is lost either way."""
    from edge.service.readers import ImuDemand

    node = make_node()
    demand = ImuDemand()
    drv = serial_driver(node.uri)
    drv.set_demand(demand, 0.2)
    pumps = [0]
    real_pump = drv._pump

    def counting_pump(wait_s: float = 0.01) -> bool:
        got = real_pump(wait_s)
        pumps[0] += got
        return got

    drv._pump = counting_pump  # type: ignore[method-assign]
    with drv:
        got = collect(drv, lambda g: len(g) >= 100)
        frames0, pumps0 = drv.stats().frames, pumps[0]
        got += collect(drv, lambda g: len(g) >= len(got) + 300)  # 1.3 s
        frames, reads = drv.stats().frames - frames0, pumps[0] - pumps0
        assert reads < 0.6 * frames, (reads, frames)
        waits, reads_per_need, node_lag_ms = [], [], []
        for _ in range(20):  # until seven needs whose frame the node wrote on time
            time.sleep(0.05)
            got += drv.read(0.0)
            t_need = time.monotonic_ns()
            pumps0 = pumps[0]
            demand.need(t_need)
            while not got or got[-1].t_sample_ns < t_need:
                got += drv.read(0.5)
            waits.append((time.monotonic_ns() - t_need) / 1e6)
            reads_per_need.append(pumps[0] - pumps0)
            # the node's own lateness: its covering frame's write after that frame's last sample
            node_lag_ms.append(next((w - ht for ht, w in tuple(node.sample_writes)
                                     if ht >= t_need), math.inf) / 1e6)
            if sum(lag <= 4.0 for lag in node_lag_ms) >= 7:
                break
        st = drv.stats()
    why = (reads_per_need, [round(x, 1) for x in node_lag_ms])
    assert sorted(waits)[len(waits) // 2] < 60.0, waits  # ms; a 3-sample frame is 13 ms at 225 Hz
    # the frames buffered while coalescing and the one holding the needed sample: one read
    # (the driver sleeps until that frame can have arrived instead of reading the others first),
    # judged where the node wrote that frame within 4 ms of its last sample (the driver's
    # margin learns up to 5 ms; a later node is not the driver's doing)
    on_time = [r for r, lag in zip(reads_per_need, node_lag_ms, strict=True) if lag <= 4.0]
    assert len(on_time) >= 7, ("the virtual node wrote late on most needs", why)
    assert sorted(on_time)[len(on_time) // 2] <= 1, why
    assert st.samples_lost == 0 and [x.seq for x in got] == list(range(len(got)))
    assert st.fit is not None and st.fit.rtt_min_ns < 20_000_000  # SYNC answers still prompt
    with pytest.raises(DriverError, match="coalesce"):
        drv.set_demand(demand, 0.6)  # accepted 0..0.5 s


def test_sink_gets_every_sample_from_the_driver_thread(
        make_node: Callable[..., VirtualNode]) -> None:
    """set_sink: each SAMPLE frame's samples go to the sink in order (read() gets none); a sink
    that raises is dropped: its samples and the later ones are queued for read(), with an ERROR
    event, so nothing is lost."""
    import threading

    node = make_node()
    got: list[ImuSample] = []
    threads: set[str] = set()
    fail = threading.Event()

    def sink(items: list[ImuSample]) -> None:
        if fail.is_set():
            raise RuntimeError("consumer bug")
        threads.add(threading.current_thread().name)
        got.extend(items)

    with (drv := serial_driver(node.uri)):
        drv.set_sink(sink)
        t_end = time.monotonic() + 30
        while len(got) < 300:
            assert drv.read(0.1) == []
            assert time.monotonic() < t_end
        fail.set()
        queued = collect(drv, lambda g: len(g) >= 100)
        events = drv.poll_events()
        st = drv.stats()
    both = got + queued
    assert threads == {"serial-node-left_forearm"}
    assert [x.seq for x in both] == list(range(len(both))) and st.samples_lost == 0
    assert any(e.kind is EventKind.ERROR and "sink failed" in e.message for e in events)


def test_batched_frames_give_the_scalar_values() -> None:
    """A run of SAMPLE frames handled in one pass gives exactly the per-sample arithmetic:
    fit.map_u32 host times (across the u32 wrap), float64 SI products, temperature, flags,
    raw tuples, sequence numbers, and the drop count of a timestamp gap inside the run."""
    from drivers.imu.serial_node import NodeInfo
    from edge.clock import ClockFit
    from firmware_proto.codec import make

    drv = SerialNodeDriver("imu+serial://loop://?name=t")
    info = NodeInfo(node_id=1, serial=7, firmware="1.0.0", boot_count=1, chip="icm20948",
                    acc_fs_g=8, gyro_fs_dps=2000, acc_scale=0.0023942, gyro_scale=0.00106526,
                    mag_scale=0.15, temp_scale=1 / 333.87, temp_offset=21.0, odr_hz=225.0,
                    samples_per_frame=3)
    fit = ClockFit(boot=1, node_ref_us=(1 << 32) - 3000, host_ref_ns=123_456_789_012,
                   slope_ns_per_us=1000.0123456789, residual_rms_ns=0.0, n_used=4, n_window=4,
                   rtt_min_ns=0, rtt_max_used_ns=0, t_fit_ns=0, skew_fitted=True)
    drv._info, drv.clock.fit = info, fit
    t0 = (1 << 32) - 6000
    ts = [(t0 + round(k * 1e6 / 225)) % (1 << 32) for k in range(9) if k != 4]  # one lost
    rng = np.random.default_rng(3)
    items = [(t, *rng.integers(-32768, 32767, 10).tolist(), k % 3) for k, t in enumerate(ts)]
    frames = [make("SAMPLE", node=1, seq=s, items=items[3 * s:3 * s + 3]) for s in range(3)]
    got: list[ImuSample] = []
    drv.set_sink(got.extend)
    drv._emit_samples(frames, 42)
    assert len(got) == len(items)
    assert [s.seq for s in got] == [0, 1, 2, 3, 5, 6, 7, 8]
    for s, it in zip(got, items, strict=True):
        assert s.t_device_us == it[0] and s.t_recv_ns == 42 and s.flags == it[11]
        assert s.t_sample_ns == fit.map_u32(it[0]) and type(s.t_sample_ns) is int
        assert (s.acc_raw, s.gyro_raw, s.mag_raw) == (it[1:4], it[4:7], it[7:10])
        assert s.acc_mps2.tolist() == [v * info.acc_scale for v in it[1:4]]
        assert s.gyro_rps.tolist() == [v * info.gyro_scale for v in it[4:7]]
        assert s.mag_ut.tolist() == [v * info.mag_scale for v in it[7:10]]
        assert s.temp_c == it[10] * info.temp_scale + info.temp_offset
    drops = [e for e in drv.poll_events() if e.kind is EventKind.DROPS]
    assert [e.data["samples_lost"] for e in drops] == [1]


def test_cover_margin_grows_after_an_early_wake_up_and_shrinks_back() -> None:
    """A covering-frame wake-up that missed its frame widens the margin by 1 ms (to 5 ms at
    most), and to the missed frame's measured lateness plus 0.5 ms once it is read; each
    wake-up that found its frame narrows it by 0.1 ms, back to the 1 ms floor."""
    from drivers.imu.serial_node import next_cover_margin_ns

    m = 1_000_000
    m = next_cover_margin_ns(m, covered=False)
    assert m == 2_000_000
    for _ in range(10):
        m = next_cover_margin_ns(m, covered=False)
    assert m == 5_000_000
    for _ in range(5):
        m = next_cover_margin_ns(m, covered=True)
    assert m == 4_500_000
    for _ in range(100):
        m = next_cover_margin_ns(m, covered=True)
    assert m == 1_000_000
    # the missed frame read 3.2 ms after its last sample: one miss learns it
    assert next_cover_margin_ns(2_000_000, True, late_ns=3_200_000) == 3_700_000
    assert next_cover_margin_ns(4_000_000, True, late_ns=1_000_000) == 4_000_000  # never less
    assert next_cover_margin_ns(2_000_000, True, late_ns=40_000_000) == 5_000_000
