"""``kinefuse doctor --config FILE``: open every configured device, listen to it for a few seconds,
and say in plain words what was found and what is wrong.

    kinefuse doctor --config /etc/kinefuse/kinefuse.toml [--seconds 3] [--json]

Exit status: 0 when every check passed, 1 when anything needs attention (a warning or a
failure), 2 when the configuration itself cannot be read. Every device is probed at the same
time (one thread each), so the check takes about ``--seconds`` however many devices there are.

The assessments are pure functions of what was received (:func:`assess_imu`,
:func:`assess_camera`), so they are tested without hardware; the probes are thin shells over
the drivers named by the config's URIs. The IMU checks assume the nodes lie still during the
check (the at-rest accelerometer norm is the quickest test that the range and the axes are right).
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import re
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import numpy as np

from drivers.errors import DeviceMismatch, DeviceNotFound, DriverError, UnknownScheme
from edge.topics import CAMERA_RATE_HZ, IMU_RATE_HZ
from edge.types import GRAVITY_MPS2, DriverEvent, EventKind, Frame, ImuSample, SampleFlags

OK, WARN, FAIL = "ok", "warn", "fail"
#: Earth's field is 25..65 uT at the surface; a little margin for indoor disturbance.
EARTH_FIELD_UT = (20.0, 70.0)
REST_ACC_TOL_MPS2 = 0.6
REST_GYRO_RPS = 0.1


@dataclass(frozen=True, slots=True)
class Finding:
    level: str  # ok | warn | fail
    text: str


@dataclass(frozen=True)
class DeviceReport:
    """What the doctor found for one configured device."""

    name: str
    uri: str
    kind: str  # imu | camera
    info: str
    findings: tuple[Finding, ...]
    stats: dict[str, Any] = field(default_factory=dict)

    @property
    def level(self) -> str:
        levels = {f.level for f in self.findings}
        return FAIL if FAIL in levels else WARN if WARN in levels else OK


# --- pure assessments ----------------------------------------------------------------------------
def assess_imu(samples: Sequence[ImuSample], seconds: float, expected_hz: float,
               events: Sequence[DriverEvent] = ()) -> tuple[list[Finding], dict[str, Any]]:
    """Findings and numbers for ``samples`` received in ``seconds`` from a node that should
    deliver ``expected_hz`` and lies still."""
    out: list[Finding] = []
    n = len(samples)
    if n == 0:
        return [Finding(FAIL, f"no samples in {seconds:g} s: the device answers but sends "
                              f"nothing (is the node powered and its firmware running?)")], {}
    t = np.array([s.t_sample_ns for s in samples], dtype=np.int64)
    stats: dict[str, Any] = {"samples": n}
    if n >= 2 and t[-1] > t[0]:
        rate = (n - 1) / ((t[-1] - t[0]) / 1e9)
        stats["rate_hz"] = round(rate, 2)
        err = rate / expected_hz - 1.0
        text = f"{rate:.1f} samples/s (expected {expected_hz:g})"
        if abs(err) > 0.2:
            out.append(Finding(FAIL, f"{text}: far off; the node or the bus cannot keep up"))
        elif abs(err) > 0.05:
            out.append(Finding(WARN, f"{text}: more than 5 % off"))
        else:
            out.append(Finding(OK, text))
    if np.any(np.diff(t) <= 0):
        out.append(Finding(FAIL, "sample times go backwards or repeat: a clock or driver fault"))
    acc = np.linalg.norm(np.array([s.acc_mps2 for s in samples]), axis=1)
    gyro = np.linalg.norm(np.array([s.gyro_rps for s in samples]), axis=1)
    a, g = float(np.median(acc)), float(np.median(gyro))
    stats.update(acc_norm_mps2=round(a, 3), gyro_norm_dps=round(float(np.degrees(g)), 2))
    if abs(a - GRAVITY_MPS2) <= REST_ACC_TOL_MPS2:
        out.append(Finding(OK, f"accelerometer reads {a:.2f} m/s^2 at rest (gravity 9.81)"))
    else:
        out.append(Finding(WARN, f"accelerometer reads {a:.2f} m/s^2, expected 9.81 at rest: "
                                 f"keep the node still during the check; if it was still, its "
                                 f"range setting or calibration is wrong"))
    if g > REST_GYRO_RPS:
        out.append(Finding(WARN, f"gyroscope reads {np.degrees(g):.1f} deg/s: the node was "
                                 f"moving, or the gyroscope has a large offset"))
    flags = np.array([s.flags for s in samples], dtype=np.int64)
    fresh = (flags & int(SampleFlags.MAG_STALE)) == 0
    if not fresh.any():
        out.append(Finding(WARN, "the magnetometer never delivered fresh data (heading will "
                                 "drift); check the magnetometer wiring or its set-up"))
    else:
        mag = np.linalg.norm(np.array([s.mag_ut for s in samples])[fresh], axis=1)
        m = float(np.median(mag))
        stats["mag_norm_ut"] = round(m, 2)
        lo, hi = EARTH_FIELD_UT
        if lo <= m <= hi:
            out.append(Finding(OK, f"magnetic field {m:.1f} uT (Earth: 25..65 uT)"))
        else:
            out.append(Finding(WARN, f"magnetic field {m:.1f} uT is not the Earth's (25..65 uT): "
                                     f"metal, a magnet or a motor near the node"))
    clipped = int(np.count_nonzero(flags & int(SampleFlags.ACC_CLIPPED | SampleFlags.GYRO_CLIPPED)))
    if clipped:
        out.append(Finding(WARN, f"{clipped} sample(s) at the end of the measuring range"))
    drops = [e for e in events if e.kind is EventKind.DROPS]
    if drops:
        out.append(Finding(WARN, f"samples were lost {len(drops)} time(s): {drops[0].message}"))
    for e in events:
        if e.kind in (EventKind.DISCONNECTED, EventKind.ERROR):
            out.append(Finding(FAIL, f"connection trouble during the check: {e.message}"))
    return out, stats


def assess_camera(frames: Sequence[Frame], seconds: float, expected_fps: float,
                  size: tuple[int, int] | None, events: Sequence[DriverEvent] = (),
                  uri: str = "") -> tuple[list[Finding], dict[str, Any]]:
    """Findings for ``frames`` received in ``seconds``; ``size`` is (width, height) expected."""
    out: list[Finding] = []
    scheme = urlsplit(uri).scheme
    path = urlsplit(uri).netloc + urlsplit(uri).path
    if scheme == "cam+v4l2" and re.fullmatch(r"/dev/video\d+", path):
        out.append(Finding(WARN, f"{path} can become another number after a replug or reboot; "
                                 f"use /dev/kinefuse/camera (udev rules) or /dev/v4l/by-id/..."))
    if not frames:
        out.append(Finding(FAIL, f"no picture in {seconds:g} s: check the camera's power and "
                                 f"cable, and that the dongle gets a video signal"))
        return out, {}
    full = [f for f in frames if f.field in ("frame", "top")]
    h, w = frames[0].image.shape[:2]
    stats: dict[str, Any] = {"frames": len(full), "width": w, "height": h}
    if size is not None and (w, h) != size:
        out.append(Finding(FAIL, f"pictures are {w}x{h}, the configuration says "
                                 f"{size[0]}x{size[1]}: the camera calibration would not fit"))
    elif size is not None:
        out.append(Finding(OK, f"pictures are {w}x{h} as configured"))
    t = np.array([f.t_sample_ns for f in full], dtype=np.int64)
    if len(full) >= 2 and t[-1] > t[0]:
        fps = (len(full) - 1) / ((t[-1] - t[0]) / 1e9)
        stats["fps"] = round(fps, 2)
        text = f"{fps:.1f} frames/s (expected {expected_fps:g})"
        if abs(fps / expected_fps - 1) > 0.1:
            out.append(Finding(WARN, f"{text}: the camera or the dongle runs at another rate"))
        else:
            out.append(Finding(OK, text))
    img = frames[-1].image.astype(np.float32)
    mean, std = float(img.mean()), float(img.std())
    stats.update(mean=round(mean, 1), std=round(std, 1))
    if std < 2.0:
        out.append(Finding(WARN, f"the picture is one flat colour (mean {mean:.0f}): no video "
                                 f"signal at the dongle's input, or the lens is covered"))
    drops = [e for e in events if e.kind is EventKind.DROPS]
    if drops:
        n = sum(int(e.data.get("dropped", 1)) for e in drops)
        out.append(Finding(WARN, f"{n} frame(s) dropped during the check (USB bandwidth or a "
                                 f"busy CPU)"))
    for e in events:
        if e.kind is EventKind.STATUS:
            out.append(Finding(WARN, e.message))
        if e.kind in (EventKind.DISCONNECTED, EventKind.ERROR):
            out.append(Finding(FAIL, f"connection trouble during the check: {e.message}"))
    return out, stats


def explain(exc: BaseException) -> Finding:
    """An exception from opening a device, in words."""
    if isinstance(exc, DeviceNotFound):
        return Finding(FAIL, f"not found: {exc}")
    if isinstance(exc, DeviceMismatch):
        return Finding(FAIL, f"wrong device: {exc}")
    if isinstance(exc, UnknownScheme):
        return Finding(FAIL, f"the URI names no known driver: {exc}")
    if isinstance(exc, DriverError):
        return Finding(FAIL, str(exc))
    if isinstance(exc, ModuleNotFoundError):
        return Finding(FAIL, f"this build has no driver for it ({exc})")
    return Finding(FAIL, f"unexpected error {type(exc).__name__}: {exc}")


# --- probes (I/O shells) -------------------------------------------------------------------------
def probe_imu(name: str, uri: str, seconds: float,
              opener: Callable[[str], Any] | None = None) -> DeviceReport:
    from drivers.registry import open_imu

    try:
        drv = (opener or open_imu)(uri)
        drv.open()
    except Exception as exc:  # every failure becomes a finding, never a traceback
        return DeviceReport(name, uri, "imu", "", (explain(exc),))
    samples: list[ImuSample] = []
    try:
        info = drv.info
        drv.read(0.2)  # what piled up during set-up is not what the node does when running
        events = list(drv.poll_events())
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            samples += drv.read(min(0.2, max(end - time.monotonic(), 0.0)))
        events += drv.poll_events()
        scales = getattr(drv, "scales", None)
        expected = float(getattr(scales, "odr_hz", 0.0) or IMU_RATE_HZ)
        findings, stats = assess_imu(samples, seconds, expected, events)
        findings.insert(0, Finding(OK, f"found {info}"))
    except Exception as exc:
        return DeviceReport(name, uri, "imu", "", (explain(exc),))
    finally:
        drv.close()
    return DeviceReport(name, uri, "imu", info, tuple(findings), stats)


def probe_camera(name: str, uri: str, seconds: float, expected_fps: float,
                 size: tuple[int, int] | None,
                 opener: Callable[[str], Any] | None = None) -> DeviceReport:
    from drivers.registry import open_camera

    try:
        drv = (opener or open_camera)(uri)
        drv.open()
    except Exception as exc:
        return DeviceReport(name, uri, "camera", "", (explain(exc),))
    frames: list[Frame] = []
    try:
        info = drv.info
        events = list(drv.poll_events())
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            f = drv.read(min(0.5, max(end - time.monotonic(), 0.0)))
            if f is not None:
                frames.append(f)
            elif getattr(drv, "eof", False):
                break
        events += drv.poll_events()
        findings, stats = assess_camera(frames, seconds, expected_fps, size, events, uri)
        findings.insert(0, Finding(OK, f"found {info}"))
    except Exception as exc:
        return DeviceReport(name, uri, "camera", "", (explain(exc),))
    finally:
        drv.close()
    return DeviceReport(name, uri, "camera", info, tuple(findings), stats)


#: SCL clocks one ICM-20948 record costs on the bus with the default drains (23 bytes x 9 clocks
#: plus the per-drain mux selection, status and count reads): five chips at 225 Hz measured at
#: 67 % of 400 kHz on the emulated bus (tests/drivers/test_icm20948.py).
SCL_CLOCKS_PER_SAMPLE = 0.67 * 400e3 / (5 * IMU_RATE_HZ)


def serial_latency_finding(uri: str, sysfs: str = "/sys") -> Finding | None:
    """For a node on an FTDI USB-serial adapter: is its latency timer 1 ms (udev rules)?"""
    parts = urlsplit(uri)
    if parts.scheme != "imu+serial" or not parts.path:
        return None
    name = Path(os.path.realpath(parts.path)).name
    lt = Path(sysfs) / "class" / "tty" / name / "device" / "latency_timer"
    try:
        ms = int(lt.read_text().strip())
    except (OSError, ValueError):
        return None  # not an FTDI adapter (CDC-ACM nodes have no latency timer)
    if ms <= 1:
        return Finding(OK, f"FTDI latency timer of {name} is {ms} ms")
    return Finding(WARN, f"the FTDI adapter {name} holds data back up to {ms} ms (latency timer; "
                         f"kinefuse wants 1 ms): install systemd/99-kinefuse.rules and replug")


def i2c_clock_hz(bus: int, sysfs: str = "/sys") -> int | None:
    """The bus clock from the device tree (Raspberry Pi: dtparam=i2c_arm_baudrate), if known."""
    node = Path(sysfs) / "class" / "i2c-adapter" / f"i2c-{bus}" / "of_node" / "clock-frequency"
    try:
        raw = node.read_bytes()
    except OSError:
        return None
    return int.from_bytes(raw[:4], "big") if len(raw) >= 4 else None


def i2c_bus_findings(uris: Sequence[str], sysfs: str = "/sys") -> dict[int, Finding]:
    """Per I2C bus: can its clock carry the configured IMUs (ICM-20948 figures)?"""
    per_bus: dict[int, float] = {}
    for uri in uris:
        parts = urlsplit(uri)
        if parts.scheme != "imu+i2c" or not parts.netloc.isdigit():
            continue
        per_bus[int(parts.netloc)] = per_bus.get(int(parts.netloc), 0.0) + IMU_RATE_HZ
    out: dict[int, Finding] = {}
    for bus, rate in per_bus.items():
        hz = i2c_clock_hz(bus, sysfs)
        if hz is None:
            continue
        need = rate * SCL_CLOCKS_PER_SAMPLE
        n = round(rate / IMU_RATE_HZ)
        text = (f"I2C bus {bus} runs at {hz / 1e3:g} kHz; its {n} IMU(s) need about "
                f"{need / 1e3:.0f} kHz of it ({100 * need / hz:.0f} %)")
        if need > 0.8 * hz:
            out[bus] = Finding(WARN, f"{text}: too slow, samples will be lost; set "
                                     f"dtparam=i2c_arm_baudrate=400000 in /boot/config.txt")
        else:
            out[bus] = Finding(OK, text)
    return out


def _with(report: DeviceReport, extra: Sequence[Finding]) -> DeviceReport:
    if not extra:
        return report
    return DeviceReport(report.name, report.uri, report.kind, report.info,
                        report.findings + tuple(extra), report.stats)


def run_all(cfg: Any, seconds: float, sysfs: str = "/sys") -> list[DeviceReport]:
    """Probe every device of a loaded :class:`edge.config.Config` at once, then add the checks
    of the board around them (FTDI latency timers, I2C bus clocks) read from ``sysfs``."""
    jobs: list[tuple[str, Callable[[], DeviceReport]]] = []
    for name, uri in cfg.device_uris().items():
        if name == "camera":
            cam = cfg.camera
            fps = float(getattr(cam, "fps", CAMERA_RATE_HZ) or CAMERA_RATE_HZ)
            w, h = getattr(cam, "width", None), getattr(cam, "height", None)
            size = (int(w), int(h)) if w and h else None
            jobs.append((name, functools.partial(probe_camera, name, uri, seconds, fps, size)))
        else:
            jobs.append((name, functools.partial(probe_imu, name, uri, seconds)))
    results: dict[str, DeviceReport] = {}

    def work(name: str, job: Callable[[], DeviceReport]) -> None:
        results[name] = job()

    threads = [threading.Thread(target=work, args=j, daemon=True) for j in jobs]
    for th in threads:
        th.start()
    for th in threads:
        th.join(timeout=seconds + 30.0)
    reports = [results.get(name) or DeviceReport(name, "", "?", "", (Finding(
        FAIL, "the check did not finish (the device hangs the driver)"),)) for name, _ in jobs]
    uris = cfg.device_uris()
    buses = i2c_bus_findings(list(uris.values()), sysfs)
    out = []
    for r in reports:
        extra = []
        lat = serial_latency_finding(uris.get(r.name, ""), sysfs)
        if lat is not None:
            extra.append(lat)
        parts = urlsplit(uris.get(r.name, ""))
        if parts.scheme == "imu+i2c" and parts.netloc.isdigit() and int(parts.netloc) in buses:
            extra.append(buses[int(parts.netloc)])
        out.append(_with(r, extra))
    return out


# --- the command ---------------------------------------------------------------------------------
_MARK = {OK: "OK  ", WARN: "WARN", FAIL: "FAIL"}


def render(reports: Sequence[DeviceReport], source: str, seconds: float) -> str:
    lines = [f"kinefuse doctor: {source} ({len(reports)} device(s), listened {seconds:g} s each)",
             ""]
    for r in reports:
        lines.append(f"{r.name}: {r.uri}")
        for f in r.findings:
            lines.append(f"  {_MARK[f.level]}  {f.text}")
        lines.append("")
    bad = [r for r in reports if r.level != OK]
    if not bad:
        lines.append("All devices are fine.")
    else:
        worst = [r.name for r in reports if r.level == FAIL]
        lines.append(f"{len(bad)} of {len(reports)} device(s) need attention"
                     + (f"; not working: {', '.join(worst)}" if worst else "") + ".")
    return "\n".join(lines)


def main(words: list[str], argv: list[str]) -> int:
    ap = argparse.ArgumentParser(
        prog="kinefuse doctor",
        description="Open every device of the configuration, listen to it for a few seconds and "
                    "say in plain words what was found and what is wrong. Lay the IMU nodes "
                    "still on a table first.",
        epilog="exit status: 0 all is well, 1 something needs attention, 2 the configuration "
               "cannot be read")
    ap.add_argument("--config", required=True, help="the kinefuse TOML file")
    ap.add_argument("--seconds", type=float, default=3.0,
                    help="how long to listen to each device (default 3)")
    ap.add_argument("--json", action="store_true", help="machine-readable output on stdout")
    ap.add_argument("--sysfs", default="/sys", help=argparse.SUPPRESS)  # tests point it elsewhere
    args = ap.parse_args(argv)
    if args.seconds <= 0:
        ap.error("--seconds must be positive")
    from edge.config import ConfigError, load_config

    try:  # OpenCV's own warnings would only repeat what the findings say, less clearly
        import cv2

        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)
    except (ImportError, AttributeError):
        pass

    try:
        cfg = load_config(args.config)
    except ConfigError as exc:
        print(f"kinefuse doctor: the configuration cannot be used:\n{exc}", file=sys.stderr)
        return 2
    reports = run_all(cfg, args.seconds, args.sysfs)
    if args.json:
        print(json.dumps({
            "config": str(args.config),
            "ok": all(r.level == OK for r in reports),
            "devices": [dict(asdict(r), level=r.level) for r in reports],
        }, indent=2))
    else:
        print(render(reports, str(args.config), args.seconds))
    return 0 if all(r.level == OK for r in reports) else 1
