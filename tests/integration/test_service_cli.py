"""``kinefuse record`` as a process on the simulated rig: status over its socket while it runs,
SIGTERM finishes the active segment (a valid .mcap, no .active left), exit status 0."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from edge.service.audit import audit_dir

ROOT = Path(__file__).resolve().parents[2]
SIM = ROOT / "systemd" / "kinefuse.sim.toml"


def kinefuse(*args: str) -> list[str]:
    return [sys.executable, "-m", "edge", *args]


def test_record_process_status_and_clean_stop(tmp_path: Path) -> None:
    pytest.importorskip("drivers.sim.sim_imu")
    logs, sock = tmp_path / "logs", tmp_path / "status.sock"
    proc = subprocess.Popen(
        kinefuse("record", "--config", str(SIM), "--set", f"recorder.dir={logs}",
                 "--set", f"service.status_socket={sock}"),
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        st: dict[str, object] = {}
        deadline = time.monotonic() + 40
        while time.monotonic() < deadline:
            time.sleep(0.5)
            if proc.poll() is not None:
                break
            r = subprocess.run(kinefuse("status", "--socket", str(sock), "--json"), cwd=ROOT,
                               capture_output=True, text=True, timeout=20)
            if r.returncode == 0:
                st = json.loads(r.stdout)
                if st.get("state") == "ready":
                    break
        assert st.get("state") == "ready", (st, proc.poll())
        assert st["fusion"] is False
        human = subprocess.run(kinefuse("status", "--socket", str(sock)), cwd=ROOT,
                               capture_output=True, text=True, timeout=20)
        assert human.returncode == 0 and "left_forearm" in human.stdout
        assert "recorder:" in human.stdout
        time.sleep(1.0)
        proc.send_signal(signal.SIGTERM)  # what systemctl stop sends
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err[-2000:]
    assert "stopped:" in err
    a = audit_dir(logs)
    assert a.valid, (a.invalid, a.active_left)
    assert a.counts.get("/imu/torso", 0) > 100
    # no service left answering
    gone = subprocess.run(kinefuse("status", "--socket", str(sock)), cwd=ROOT,
                          capture_output=True, text=True, timeout=20)
    assert gone.returncode == 1 and "no service answers" in gone.stderr


def test_bad_config_exits_2_with_the_key(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('[imu.torso]\nuri = "imu+serial:///dev/x"\n[recorder]\njpeg_quality = 0\n')
    r = subprocess.run(kinefuse("record", "--config", str(bad)), cwd=ROOT,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert "recorder.jpeg_quality: 0 is out of range" in r.stderr
