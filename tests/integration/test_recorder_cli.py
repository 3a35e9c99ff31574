"""kinefuse log info / recover / export, as a user runs them."""

from __future__ import annotations

import csv
import json
import time
from pathlib import Path

import pytest

from edge.cli import main
from edge.recorder import Recorder, RecorderConfig, SessionMetadata
from edge.recorder.synthetic import imu_sample
from edge.types import SEGMENTS


@pytest.fixture(scope="module")
def log_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("cli")
    rec = Recorder(RecorderConfig(directory=d, free_space_floor_bytes=0, chunk_size_bytes=10_000),
                   SessionMetadata(device_name="clibox", config_text="[a]\n"))
    rec.start()
    t0 = time.monotonic_ns()
    for i in range(450):
        t = t0 + int(i * 1e9 / 225)
        for n in SEGMENTS[:2]:
            rec.write_imu(imu_sample(n, i, t))
        if i % 9 == 0:
            rec.write_pose(t, {"torso": (1, 0, 0, 0)}, {"root": (0, 0, 1), "neck": (0, 0, 1.5)},
                           joints2d={"left_hand": (10.0, 20.0), "left_elbow": (12.0, 5.0)},
                           gates={"left_hand": {"accepted": True}})
    rec.write_dropout("/imu/torso", 7, t0, t0 + 1000, reason="device", source="torso")
    rec.stop()
    return d


def test_info_and_check(log_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["log", "info", str(log_dir), "--check"]) == 0
    out = capsys.readouterr().out
    assert "/imu/torso" in out and "kinefuse.ImuSample" in out and "clibox" in out
    assert "/imu/torso (device): 7" in out
    assert ": OK" in out and "PROBLEM" not in out
    assert main(["log", "info", str(log_dir), "--json"]) == 0
    js = json.loads(capsys.readouterr().out)
    assert js["topics"]["/imu/torso"]["count"] == 450
    assert abs(js["topics"]["/imu/torso"]["rate_hz"] - 225) < 5
    assert js["dropped"] == {"/imu/torso (device)": 7}


def test_info_on_a_broken_file_says_what_to_do(tmp_path: Path, log_dir: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    src = next(log_dir.glob("*.mcap"))
    active = tmp_path / "x.mcap.active"
    active.write_bytes(src.read_bytes()[:30_000])
    assert main(["log", "info", str(active)]) == 1
    assert "kinefuse log recover" in capsys.readouterr().err
    assert main(["log", "recover", str(active)]) == 0
    out = capsys.readouterr().out
    assert "kept" in out and "x.mcap" in out
    assert main(["log", "info", str(tmp_path / "x.mcap"), "--check"]) == 0
    bad = tmp_path / "junk.mcap"
    bad.write_bytes(b"not mcap at all")
    assert main(["log", "recover", str(bad)]) == 1
    assert "NOT recovered" in capsys.readouterr().err
    assert main(["log", "info", str(tmp_path / "missing.mcap")]) == 1
    assert "not found" in capsys.readouterr().err


def test_export_csv(log_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "csv"
    assert main(["log", "export", str(log_dir), "--csv", str(out)]) == 0
    with open(out / "imu_torso.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 450 and rows[0]["seq"] == "0" and float(rows[0]["acc_z_mps2"]) == 9.81
    with open(out / "joints2d.csv") as f:
        j2 = list(csv.DictReader(f))
    assert len(j2) == 100 and {r["joint"] for r in j2} == {"left_hand", "left_elbow"}
    assert {r["gate_accepted"] for r in j2 if r["joint"] == "left_hand"} == {"1"}
    assert (out / "joints3d.csv").exists() and (out / "orientations.csv").exists()
    assert "imu_left_upper_arm.csv: 450 rows" in capsys.readouterr().out


def test_timeline_png(log_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import cv2

    png = tmp_path / "timeline.png"
    assert main(["log", "info", str(log_dir), "--plot", str(png)]) == 0
    assert "timeline" in capsys.readouterr().out
    img = cv2.imread(str(png))
    assert img is not None and img.shape[1] == 1400
    assert (img[:, :, 1] > 150).sum() > 1000  # green bars: the IMU topics ran at their rate


def test_rate_bins() -> None:
    from edge.recorder.timeline import rate_bins

    t = [int(i * 1e9 / 225) for i in range(450)]  # 2 s at 225 Hz
    r = rate_bins(t, 0, t[-1])
    assert len(r) == 2 and r[0] == 225.0
    assert r[1] == pytest.approx(225 / (t[-1] / 1e9 - 1))  # partial bin: per its own width
    assert rate_bins([], 0, 0).size == 0


def test_rate_is_per_topic_span(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # Two nodes one after the other: each ran at 225 Hz over its own second, although the
    # session lasted two (the old session-span rate read 112 Hz for both).
    rec = Recorder(RecorderConfig(directory=tmp_path, free_space_floor_bytes=0),
                   SessionMetadata(device_name="spanbox"))
    rec.start()
    t0 = time.monotonic_ns()
    for k, node in enumerate(SEGMENTS[:2]):
        for i in range(226):
            rec.write_imu(imu_sample(node, i, t0 + k * 1_000_000_000 + int(i * 1e9 / 225)))
    rec.stop()
    assert main(["log", "info", str(tmp_path), "--json"]) == 0
    js = json.loads(capsys.readouterr().out)
    for node in SEGMENTS[:2]:
        assert js["topics"][f"/imu/{node}"]["rate_hz"] == pytest.approx(225.0, rel=1e-3)
