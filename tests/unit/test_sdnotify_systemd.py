"""The systemd unit (systemd-analyze verify where installed) and the board installer (dry run)."""

from __future__ import annotations

import configparser
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
UNIT = ROOT / "systemd" / "kinefuse.service"
INSTALL = ROOT / "systemd" / "install.sh"


def unit_entries() -> dict[str, dict[str, list[str]]]:
    """section -> key -> values (systemd keys may repeat, so configparser alone won't do)."""
    out: dict[str, dict[str, list[str]]] = {}
    section = ""
    for line in UNIT.read_text().splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        if line.startswith("["):
            section = line.strip("[]")
            out[section] = {}
            continue
        key, _, value = line.partition("=")
        out[section].setdefault(key, []).append(value)
    return out


def test_unit_has_the_required_settings() -> None:
    u = unit_entries()
    svc = u["Service"]
    assert svc["Type"] == ["notify"]
    assert float(svc["WatchdogSec"][0]) > 0
    assert svc["Restart"] == ["on-failure"]
    assert "StartLimitIntervalSec" in u["Unit"] and "StartLimitBurst" in u["Unit"]
    assert svc["User"] == ["kinefuse"]
    assert set(svc["SupplementaryGroups"][0].split()) == {"dialout", "i2c", "video"}
    assert svc["DevicePolicy"] == ["closed"]
    allowed = {v.split()[0] for v in svc["DeviceAllow"]}
    assert allowed == {"char-ttyACM", "char-ttyUSB", "char-i2c", "char-video4linux"}
    for key, value in [("ProtectSystem", "strict"), ("NoNewPrivileges", "yes"),
                       ("PrivateTmp", "yes"), ("ProtectHome", "yes")]:
        assert svc[key] == [value], key
    assert svc["StateDirectory"] == ["kinefuse"] and svc["LogsDirectory"] == ["kinefuse"]
    assert "ReadWritePaths" in svc
    assert "PrivateDevices" not in svc  # would hide the devices DeviceAllow grants
    assert u["Install"]["WantedBy"] == ["multi-user.target"]


def test_unit_watchdog_matches_example_config() -> None:
    from edge.config import load_config

    cfg = load_config(ROOT / "systemd" / "kinefuse.example.toml", env={})
    assert float(unit_entries()["Service"]["WatchdogSec"][0]) == cfg.service.watchdog_s


def test_systemd_analyze_verify(tmp_path: Path) -> None:
    exe = shutil.which("systemd-analyze")
    if exe is None:
        pytest.skip("systemd-analyze is not installed (Debian package 'systemd')")
    # The unit names the installed program (/opt/kinefuse); verify checks that ExecStart exists,
    # so point it at this checkout's entry point, exactly as install.sh does for --prefix.
    kinefuse = Path(sys.executable).with_name("kinefuse")
    if not kinefuse.exists():
        pytest.skip(f"no kinefuse entry point beside {sys.executable}")
    text = UNIT.read_text().replace("/opt/kinefuse/venv/bin/kinefuse", str(kinefuse))
    unit = tmp_path / "kinefuse.service"
    unit.write_text(text)
    r = subprocess.run([exe, "verify", str(unit)], capture_output=True, text=True, timeout=60)
    # verify exits 0 on unknown keys and bad values and only warns; any line naming our unit is
    # a problem in it (other lines are about the host's own units).
    ours = [ln for ln in (r.stdout + r.stderr).splitlines() if str(unit) in ln]
    assert r.returncode == 0 and not ours, r.stdout + r.stderr


def test_install_script_dry_run() -> None:
    bash = shutil.which("bash")
    assert bash is not None
    assert subprocess.run([bash, "-n", str(INSTALL)], timeout=30).returncode == 0
    r = subprocess.run([bash, str(INSTALL), "--dry-run", "--no-start"], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    cmds = r.stdout
    assert "useradd --system" in cmds or "kinefuse" in subprocess.run(
        ["id", "kinefuse"], capture_output=True, text=True).stdout
    assert "usermod --append --groups dialout,i2c,video kinefuse" in cmds
    assert "/etc/systemd/system/kinefuse.service" in cmds
    assert "config check --quiet /etc/kinefuse/kinefuse.toml" in cmds
    assert "systemctl enable kinefuse.service" in cmds
    bad = subprocess.run([bash, str(INSTALL), "--bogus"], capture_output=True, text=True,
                         timeout=30)
    assert bad.returncode == 2 and "unknown option --bogus" in bad.stderr


def test_unit_parses_as_ini() -> None:
    # A cheap structural check that also runs where systemd-analyze is absent.
    p = configparser.ConfigParser(strict=False, interpolation=None)
    p.read_string(UNIT.read_text())
    assert p.sections() == ["Unit", "Service", "Install"]
