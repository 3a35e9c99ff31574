"""Our logs read by a reader nobody here wrote: npm @mcap/core (Foxglove's own MCAP library), with
every message decoded by protobufjs from the schema stored in the file.

Needs ``node``; the npm packages are installed once into tests/js/node_modules (gitignored) with
``npm install --prefix tests/js``. Skips, saying why, when node is missing or npm cannot install.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import time
from pathlib import Path
from typing import Any

import pytest

from edge.recorder import Recorder, RecorderConfig, SessionMetadata, salvage
from edge.recorder.synthetic import cctv_frames, frame, imu_sample, jpeg
from edge.types import SEGMENTS

JS = Path(__file__).resolve().parents[1] / "js"


@pytest.fixture(scope="module")
def node() -> str:
    exe = shutil.which("node")
    if exe is None:
        pytest.skip("node is not installed: the npm @mcap/core cross-check needs node + npm")
    if not (JS / "node_modules" / "@mcap" / "core").exists():
        npm = shutil.which("npm")
        if npm is None:
            pytest.skip("npm is not installed: cannot install @mcap/core into tests/js")
        try:
            r = subprocess.run([npm, "install", "--prefix", str(JS), "--no-audit", "--no-fund"],
                               capture_output=True, text=True, timeout=300)
        except subprocess.TimeoutExpired:
            pytest.skip("npm install of @mcap/core timed out (registry unreachable?)")
        if r.returncode != 0:
            pytest.skip(f"npm install of @mcap/core failed (offline?): {r.stderr[-400:]}")
    return exe


def _js_read(node: str, path: Path) -> dict[str, Any]:
    r = subprocess.run([node, str(JS / "read_mcap.cjs"), str(path)], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    out: dict[str, Any] = json.loads(r.stdout)
    return out


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Recorder]:
    d = tmp_path_factory.mktemp("js")
    rec = Recorder(RecorderConfig(directory=d, free_space_floor_bytes=0, chunk_size_bytes=20_000),
                   SessionMetadata(device_name="jsboard", config_text="[x]\n",
                                   camera_calibration={"K": [400.0, 0, 160, 0, 400, 120, 0, 0, 1],
                                                       "width": 320, "height": 240}))
    rec.start()
    img = cctv_frames(1, w=320, h=240)[0]
    jp = jpeg(img)
    t0 = time.monotonic_ns()
    for i in range(400):
        t = t0 + i * 4_444_444
        for n in SEGMENTS:
            rec.write_imu(imu_sample(n, i, t))
        if i % 9 == 0:
            rec.write_frame(frame("ceiling", i // 9, t, img), jpeg_bytes=jp)
            rec.write_pose(t, {"torso": (1, 0, 0, 0)}, {"root": (0, 0, 1), "neck": (0, 0, 1.5)},
                           joints2d={"left_hand": (100.0, 150.0)},
                           gates={"left_hand": {"accepted": True, "appearance_ok": True}})
    rec.write_log("warning", "from the test")
    rec.stop()
    return next(d.glob("*.mcap")), rec


def test_npm_mcap_reader_reads_everything(node: str, recorded: tuple[Path, Recorder]) -> None:
    path, rec = recorded
    js = _js_read(node, path)
    t = js["topics"]
    for n in SEGMENTS:
        assert t[f"/imu/{n}"]["count"] == 400
        assert t[f"/imu/{n}"]["seqs"] == list(range(400))
        assert t[f"/imu/{n}"]["schema"] == "kinefuse.ImuSample"
    first = t["/imu/torso"]["first"]
    v = first["value"]
    assert v["acc_mps2"]["z"] == 9.81 and v["node"] == "torso"
    assert int(first["logTime"]) == int(v["t_recv_ns"]) + rec.utc_offset_ns
    assert int(first["publishTime"]) == int(v["t_sample_ns"]) + rec.utc_offset_ns
    assert t["/camera/image"]["count"] == 45 and t["/camera/image"]["first"]["value"]["format"] \
        == "jpeg"
    assert t["/camera/calibration"]["count"] == 1
    assert t["/tf"]["count"] == t["/skeleton"]["count"] == t["/vision/joints2d"]["count"] == 45
    assert t["/vision/joints2d"]["first"]["value"]["joints"][0]["gate"]["accepted"] is True
    assert t["/log"]["first"]["value"]["message"] == "from the test"
    assert js["metadata"]["kinefuse.session"]["device_name"] == "jsboard"
    assert int(js["metadata"]["kinefuse.session"]["utc_offset_ns"]) == rec.utc_offset_ns
    assert js["attachments"] == ["kinefuse.toml"]
    assert js["messageCount"] == sum(x["count"] for x in t.values())


def test_npm_mcap_reader_reads_a_salvaged_file(node: str, recorded: tuple[Path, Recorder],
                                               tmp_path: Path) -> None:
    path, _ = recorded
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap.active"
    cut.write_bytes(data[: len(data) // 2 + 333])
    res = salvage(cut)
    js = _js_read(node, res.path)
    n = js["topics"]["/imu/torso"]["count"]
    assert 0 < n < 400 and js["topics"]["/imu/torso"]["seqs"] == list(range(n))
    assert js["messageCount"] == res.messages
