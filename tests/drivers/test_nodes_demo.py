"""``kinefuse nodes demo`` (and so ``kinefuse demo``) end to end, short and with its faults."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from edge.commands import nodes
from edge.types import SEGMENTS


def test_nodes_demo_runs_and_summarises(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert nodes.main(["nodes", "demo"], ["--seconds", "4", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    for seg in SEGMENTS:
        assert seg in out
    assert "skew ppm" in out and "reboot" in out
    summary = json.loads((tmp_path / "nodes_summary.json").read_text())
    rows = {r["node"]: r for r in summary["nodes"]}
    assert set(rows) == set(SEGMENTS)
    for r in rows.values():
        assert r["samples"] > 225  # at least a second's worth from every node
        assert r["skew_ppm"] is not None
        if r["skew_fitted"]:  # (a node rebooted late in a short run may not have it yet)
            assert abs(r["skew_ppm"] - r["true_skew_ppm"]) < 60
    assert all(r["skew_fitted"] for r in rows.values() if r["reboots"] == 0)
    assert rows["left_forearm"]["reboots"] == 1
    assert rows["right_forearm"]["truth"]["unplugs"] == 1
    assert any(e["node"] == "right_forearm" and e["kind"] == "disconnected"
               for e in summary["events"])
    # (frames the node could not write because the host fell behind are real losses too)
    assert rows["torso"]["frames_lost"] == rows["torso"]["truth"]["frames_lost_tx_full"]
    truth = rows["left_upper_arm"]["truth"]
    lost = truth["frames_lost_injected"] + truth["frames_lost_tx_full"]
    assert lost - 1 <= rows["left_upper_arm"]["frames_lost"] <= lost


def test_nodes_demo_rejects_bad_arguments(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        nodes.main(["nodes", "demo"], ["--seconds", "0.5"])
    assert "--seconds must be within" in capsys.readouterr().err
