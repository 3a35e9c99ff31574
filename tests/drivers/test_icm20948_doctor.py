"""``kinefuse doctor`` on a configuration of five I2C IMUs (the emulated rig) and a file camera."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from drivers.imu import i2c
from drivers.sim.fake_i2c import FakeIcm20948, SyntheticSource, make_icm_rig
from edge.commands import doctor
from edge.types import SEGMENTS, Frame


@pytest.fixture
def clip(tmp_path: Path) -> Path:
    path = tmp_path / "cctv.avi"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), 25.0, (160, 120))
    rng = np.random.default_rng(1)
    for _ in range(12):
        w.write(rng.integers(0, 255, (120, 160, 3), dtype=np.uint8))
    w.release()
    return path


def _config(tmp_path: Path, clip: Path) -> Path:
    lines = []
    for ch, seg in enumerate(SEGMENTS):
        lines += [f"[imu.{seg}]", f'uri = "imu+i2c://1/0x68?mux=0x70&channel={ch}#{seg}"', ""]
    lines += ["[camera]", f'uri = "cam+file://{clip}"', "fps = 25.0", "width = 160",
              "height = 120"]
    p = tmp_path / "kinefuse.toml"
    p.write_text("\n".join(lines) + "\n")
    return p


def test_doctor_all_well(tmp_path: Path, clip: Path, monkeypatch: pytest.MonkeyPatch,
                         capsys: pytest.CaptureFixture[str]) -> None:
    # A 4 KB FIFO (as some parts have): on this shared 2-core machine a reader thread can be
    # starved for longer than the 512-byte FIFO lasts (98 ms), and this test is about the
    # doctor's words, not about real-time scheduling (tests/hil checks that on the board).
    bus, mux, chips = make_icm_rig(5, fifo_size=4096)
    monkeypatch.setattr(i2c, "DEFAULT_BUS_FACTORY", lambda n: bus)
    rc = doctor.main(["doctor"], ["--config", str(_config(tmp_path, clip)), "--seconds", "0.6",
                                  "--sysfs", str(tmp_path)])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "All devices are fine." in out
    assert out.count("found ICM-20948") == 5
    assert "accelerometer reads 9.81 m/s^2 at rest" in out
    assert "pictures are 160x120 as configured" in out


def test_doctor_names_each_problem(tmp_path: Path, clip: Path, monkeypatch: pytest.MonkeyPatch,
                                   capsys: pytest.CaptureFixture[str]) -> None:
    tilted = SyntheticSource(gravity_mps2=(0.0, 0.0, 12.5))  # a wrong range would read so
    bus, mux, chips = make_icm_rig(5, sources=[SyntheticSource()] + [tilted] + [
        SyntheticSource()] * 3, fifo_size=4096)
    mux.channels[2][0x68] = FakeIcm20948(who_am_i=0x71)  # an MPU-9250 fitted by mistake
    del mux.channels[4][0x68]  # right_forearm unplugged
    monkeypatch.setattr(i2c, "DEFAULT_BUS_FACTORY", lambda n: bus)
    rc = doctor.main(["doctor"], ["--config", str(_config(tmp_path, clip)), "--seconds", "0.5",
                                  "--json", "--sysfs", str(tmp_path)])
    report = json.loads(capsys.readouterr().out)
    assert rc == 1 and report["ok"] is False
    by = {d["name"]: d for d in report["devices"]}
    assert by["torso"]["level"] == "ok"
    assert by["left_upper_arm"]["level"] == "warn"
    assert any("reads 12.50 m/s^2" in f["text"] for f in by["left_upper_arm"]["findings"])
    bad_chip = by["left_forearm"]["findings"][0]["text"]
    assert bad_chip.startswith("wrong device:")
    assert "I2C bus 1 address 0x68" in bad_chip and "read 0x71, expected 0xea" in bad_chip
    gone = by["right_forearm"]["findings"][0]["text"]
    assert gone.startswith("not found:") and "channel 4" in gone


def test_doctor_bad_config_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    p = tmp_path / "bad.toml"
    p.write_text('[imu.left_knee]\nuri = "imu+i2c://1/0x68"\n')
    assert doctor.main(["doctor"], ["--config", str(p)]) == 2
    assert "left_knee" in capsys.readouterr().err


def test_camera_assessment_words() -> None:
    flat = Frame("c", 0, 0, 0, 0, np.full((576, 720, 3), 16, np.uint8))
    findings, _ = doctor.assess_camera([flat], 1.0, 25.0, (640, 480), (),
                                       "cam+v4l2:///dev/video0")
    texts = " | ".join(f.text for f in findings)
    assert "/dev/video0 can become another number" in texts
    assert "pictures are 720x576, the configuration says 640x480" in texts
    assert "one flat colour" in texts
    none, _ = doctor.assess_camera([], 2.0, 25.0, None)
    assert none[0].level == "fail" and "no picture in 2 s" in none[0].text
    imu, _ = doctor.assess_imu([], 1.0, 225.0)
    assert imu[0].level == "fail" and "sends nothing" in imu[0].text


def test_board_checks_ftdi_latency_and_i2c_clock(tmp_path: Path) -> None:
    sysfs = tmp_path / "sys"
    (sysfs / "class" / "tty" / "ttyUSB0" / "device").mkdir(parents=True)
    (sysfs / "class" / "tty" / "ttyUSB0" / "device" / "latency_timer").write_text("16\n")
    dev = tmp_path / "ttyUSB0"
    dev.write_text("")
    f = doctor.serial_latency_finding(f"imu+serial://{dev}?baud=921600", str(sysfs))
    assert f is not None and f.level == "warn" and "16 ms" in f.text and "99-kinefuse" in f.text
    assert doctor.serial_latency_finding("imu+serial:///dev/ttyACM0", str(sysfs)) is None
    of = sysfs / "class" / "i2c-adapter" / "i2c-1" / "of_node"
    of.mkdir(parents=True)
    (of / "clock-frequency").write_bytes((100_000).to_bytes(4, "big"))
    uris = [f"imu+i2c://1/0x68?mux=0x70&channel={c}" for c in range(5)]
    slow = doctor.i2c_bus_findings(uris, str(sysfs))[1]
    assert slow.level == "warn" and "100 kHz" in slow.text
    assert "i2c_arm_baudrate=400000" in slow.text
    (of / "clock-frequency").write_bytes((400_000).to_bytes(4, "big"))
    fast = doctor.i2c_bus_findings(uris, str(sysfs))[1]
    assert fast.level == "ok" and "(67 %)" in fast.text
    assert doctor.i2c_bus_findings(uris, str(tmp_path / "none")) == {}
