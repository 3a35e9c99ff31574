"""A short ``kinefuse demo``: virtual nodes over ptys, the virtual camera, recorder and fusion."""

import json

import pytest

from edge.commands import demo


@pytest.mark.slow
def test_short_demo_writes_every_artefact(tmp_path, capsys):
    pytest.importorskip("drivers.sim.render", reason="the simulated rig's renderer is needed")
    out = tmp_path / "demo"
    (out / "logs").mkdir(parents=True)
    # a previous demo's log in the folder, named as the recorder names its segments
    (out / "logs" / "demo_20000101T000000Z_000.mcap").write_bytes(b"")
    rc = demo.main(["demo"], ["--out", str(out), "--seconds", "2.0", "--baselines", "lsst",
                              "--quiet"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "Table I" in text and "MCAP log" in text and "wall time" in text
    assert "demo_20000101T000000Z_000" not in text  # only this run's logs are reported
    logs = [p for p in (out / "logs").glob("*.mcap") if not p.name.startswith("demo_2000")]
    assert logs and all(p.stat().st_size > 10_000 for p in logs)
    for name in ("table1.txt", "fusion.json", "overlay.png", "nodes_summary.json",
                 "short_test_errors.png"):
        assert (out / name).is_file(), name
    doc = json.loads((out / "fusion.json").read_text())
    table = doc["scenarios"]["short_test"]
    assert set(table) == {"ours", "lsst", "imu_only"}
    assert set(table["ours"]) == {"left_shoulder", "left_elbow", "left_hand", "right_shoulder",
                                  "right_elbow", "right_hand"}
    nodes = json.loads((out / "nodes_summary.json").read_text())["nodes"]
    assert len(nodes) == 5 and all(n["samples"] > 300 for n in nodes)
    # the log holds the IMU samples, the frames, the fused poses
    from mcap.reader import make_reader

    topics = set()
    for path in logs:
        with open(path, "rb") as f:
            for _, ch, _ in make_reader(f).iter_messages():
                topics.add(ch.topic)
    assert "/camera/image" in topics
    assert any(t.startswith("/imu") for t in topics)
    assert "/fusion/pose" in topics
    # and the clock sync, raw exchanges included, so a reviewer can refit the clocks offline
    assert {"/clock/sync", "/clock/fit"} <= topics
    # the capture's end is said once, not reported as six silent topics
    from mcap_protobuf.decoder import DecoderFactory

    diags = []
    for path in logs:
        with open(path, "rb") as f:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            for _, _, _, msg in reader.iter_decoded_messages(topics=["/diagnostics"]):
                diags.append(msg.message)
    assert not any("[topic_silent]" in m for m in diags), diags
    assert sum("[sources_ended]" in m for m in diags) == 1
    # and the fusion's results, written at the offline fusion's pace, are said to be so once
    offline = [m for m in diags if "[offline_topics]" in m]
    assert len(offline) == 1 and "/fusion/pose" in offline[0], diags
