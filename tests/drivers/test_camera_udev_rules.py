"""systemd/99-kinefuse.rules: syntax, and that it names what the config and drivers expect."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

from edge.types import SEGMENTS

RULES = Path(__file__).resolve().parents[2] / "systemd" / "99-kinefuse.rules"
EXAMPLE = RULES.parent / "kinefuse.example.toml"
MATCH_KEYS = {"ACTION", "SUBSYSTEM", "KERNEL", "DRIVERS", "ENV", "ATTR", "ATTRS"}
ASSIGN_KEYS = {"GROUP", "MODE", "SYMLINK", "ATTR", "ENV", "OWNER"}
TOKEN = re.compile(r'\s*([A-Z_]+)(\{[^}]+\})?\s*(==|!=|\+=|=|:=)\s*"([^"]*)"\s*(,|$)')


def rules() -> list[list[tuple[str, str, str, str]]]:
    out = []
    for n, line in enumerate(RULES.read_text().splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        pos, toks = 0, []
        while pos < len(line):
            m = TOKEN.match(line, pos)
            assert m, f"line {n}: cannot parse at {line[pos:]!r}"
            toks.append((m.group(1), m.group(2) or "", m.group(3), m.group(4)))
            pos = m.end()
        out.append(toks)
    return out


def test_every_rule_parses_matches_and_assigns() -> None:
    parsed = rules()
    assert len(parsed) >= 10
    for toks in parsed:
        matches = [t for t in toks if t[2] in ("==", "!=")]
        assigns = [t for t in toks if t[2] in ("=", "+=", ":=")]
        assert matches and assigns, toks
        assert {t[0] for t in matches} <= MATCH_KEYS
        assert {t[0] for t in assigns} <= ASSIGN_KEYS
        for key, sub, _, _ in toks:
            if key in ("ENV", "ATTR", "ATTRS"):
                assert sub, f"{key} needs {{name}}"


def test_names_permissions_and_latency() -> None:
    text = RULES.read_text()
    links = re.findall(r'SYMLINK\+="([^"]+)"', text)
    for seg in SEGMENTS:
        assert f"kinefuse/{seg}" in links
        # the example configuration opens exactly these names
        assert f"/dev/kinefuse/{seg}" in EXAMPLE.read_text()
    assert "kinefuse/camera" in links
    assert 'DRIVERS=="ftdi_sio", ATTR{latency_timer}="1"' in text
    for group in ("dialout", "i2c", "video"):
        assert f'GROUP="{group}", MODE="0660"' in text
    # the i2c-mux core names channel adapters "i2c-<parent>-mux (chan_id <n>)"
    assert re.search(r'ATTR\{name\}=="i2c-1-mux \(chan_id 3\)"', text)
    # the camera rules pick the capture node, not the dongles' metadata node
    cam = [r for r in rules() if any(t[3] == "kinefuse/camera" for t in r)]
    assert cam and all(("ATTR", "{index}", "==", "0") in r for r in cam)


@pytest.mark.skipif(shutil.which("udevadm") is None, reason="udevadm is not installed here")
def test_udevadm_verify_accepts_the_file() -> None:
    proc = subprocess.run(["udevadm", "verify", str(RULES)], capture_output=True, text=True)
    if re.search(r"unknown command|unrecognized|invalid option", proc.stderr, re.I):
        pytest.skip(f"this udevadm has no 'verify': {proc.stderr.strip()}")
    assert proc.returncode == 0, proc.stdout + proc.stderr
