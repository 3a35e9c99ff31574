"""``kinefuse log info|recover|export``: look into, repair and export recorded MCAP logs.

    kinefuse log info LOG [--check] [--json] [--plot PNG]   summary, doctor, timeline picture
    kinefuse log recover FILE...                 salvage interrupted .active segments in place
    kinefuse log export LOG --csv DIR            IMU samples, joints and orientations as CSV

LOG is one .mcap file or a directory of segments.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from collections import defaultdict
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from edge.recorder.errors import LogFormatError, SalvageError


def _utc(ns: int) -> str:
    return datetime.fromtimestamp(ns / 1e9, UTC).isoformat(timespec="milliseconds")


def log_summary(path: Path) -> dict[str, Any]:
    """Per-file and per-topic facts of a log (what ``log info`` prints). Raises LogFormatError."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    from edge import topics as T
    from edge.recorder import schemas as S
    from edge.recorder.reading import log_files

    files = log_files(path)
    per_topic: dict[str, dict[str, Any]] = {}
    out: dict[str, Any] = {"log": str(path), "segments": [], "topics": per_topic}
    t_min, t_max = None, None
    spans: dict[str, list[int]] = {}
    dropped: dict[str, int] = defaultdict(int)
    diag_levels: dict[str, int] = defaultdict(int)
    for f in files:
        try:
            with open(f, "rb") as fh:
                r = make_reader(fh)
                summ = r.get_summary()
                if summ is None or summ.statistics is None:
                    raise LogFormatError(f"{f}: no summary; is it finished? "
                                         "(`kinefuse log recover` salvages .active files)")
                st = summ.statistics
                meta = {m.name: dict(m.metadata) for m in r.iter_metadata()}
                atts = [a.name for a in summ.attachment_indexes]
                seg = {"file": str(f), "bytes": f.stat().st_size, "messages": st.message_count,
                       "chunks": st.chunk_count, "start_utc": _utc(st.message_start_time),
                       "end_utc": _utc(st.message_end_time), "metadata": sorted(meta),
                       "attachments": atts,
                       "session": meta.get("kinefuse.session", {})}
                out["segments"].append(seg)
                t_min = st.message_start_time if t_min is None else min(t_min,
                                                                        st.message_start_time)
                t_max = st.message_end_time if t_max is None else max(t_max, st.message_end_time)
                for cid, n in st.channel_message_counts.items():
                    ch = summ.channels[cid]
                    schema = summ.schemas[ch.schema_id].name if ch.schema_id else ""
                    d = per_topic.setdefault(ch.topic, {"schema": schema, "count": 0})
                    d["count"] += n
                # Each topic's own span of sample times, so a rate means samples per second of
                # that topic even when it started late or the session outlived it.
                for _s, ch, m in r.iter_messages(log_time_order=False):
                    sp = spans.setdefault(ch.topic, [m.publish_time, m.publish_time])
                    sp[0] = min(sp[0], m.publish_time)
                    sp[1] = max(sp[1], m.publish_time)
                # dropout records and diagnostics are few: read them all
                for _s, ch, m in r.iter_messages(topics=["/dropouts", "/diagnostics"]):
                    if ch.topic == "/dropouts":
                        dm = S.DropoutMsg.FromString(m.data)
                        dropped[f"{dm.topic} ({dm.reason})"] += dm.count
                    else:
                        from foxglove_schemas_protobuf.Log_pb2 import Log

                        lv = Log.FromString(m.data).level
                        diag_levels[Log.Level.Name(lv).lower()] += 1
        except (McapError, OSError, ValueError, KeyError) as exc:
            raise LogFormatError(f"{f}: cannot read: {exc}") from exc
    dur = ((t_max or 0) - (t_min or 0)) / 1e9
    out["duration_s"] = dur
    out["start_utc"] = _utc(t_min or 0)
    out["end_utc"] = _utc(t_max or 0)
    out["bytes"] = sum(s["bytes"] for s in out["segments"])
    out["dropped"] = dict(dropped)
    out["diagnostics"] = dict(diag_levels)
    out["unfinished"] = ([x.name for x in sorted(path.glob("*.mcap.active"))] if path.is_dir()
                         else [])
    for topic, d in per_topic.items():
        try:
            spec = T.lookup(topic)
            d["expected_hz"] = spec.rate_hz
        except KeyError:
            d["expected_hz"] = None
        first, last = spans.get(topic, (0, 0))
        d["rate_hz"] = (d["count"] - 1) / ((last - first) / 1e9) if last > first else 0.0
    return out


def _print_summary(s: dict[str, Any]) -> None:
    print(f"log        {s['log']}")
    print(f"segments   {len(s['segments'])}, {s['bytes'] / 1e6:.1f} MB")
    print(f"time       {s['start_utc']} .. {s['end_utc']}  ({s['duration_s']:.1f} s)")
    if s["segments"]:
        sess = s["segments"][0]["session"]
        if sess:
            print(f"session    {sess.get('session_id', '?')} on {sess.get('device_name', '?')}, "
                  f"UTC anchor {sess.get('utc_anchor_iso', '?')}")
        print(f"metadata   {', '.join(s['segments'][0]['metadata'])}")
        atts = s["segments"][0]["attachments"]
        if atts:
            print(f"attached   {', '.join(atts)}")
    print()
    w = max([len(t) for t in s["topics"]] + [5])
    print(f"{'topic':<{w}}  {'schema':<27} {'messages':>9} {'rate Hz':>8} {'expected':>8}")
    for topic in sorted(s["topics"]):
        d = s["topics"][topic]
        exp = d["expected_hz"]
        exp_s = "-" if not exp else f"{exp:g}"
        rate = f"{d['rate_hz']:.1f}" if exp else ""
        flag = ""
        if exp and s["duration_s"] > 2 and abs(d["rate_hz"] - exp) > 0.1 * exp:
            flag = "  <- off by more than 10%"
        print(f"{topic:<{w}}  {d['schema']:<27} {d['count']:>9} {rate:>8} {exp_s:>8}{flag}")
    print()
    if s["dropped"]:
        print("DROPPED    " + "; ".join(f"{k}: {v}" for k, v in sorted(s["dropped"].items())))
    else:
        print("dropped    nothing (no dropout records)")
    if s["diagnostics"]:
        print("diagnostics " + ", ".join(f"{v} {k}" for k, v in sorted(s["diagnostics"].items())))
    if s["unfinished"]:
        print(f"unfinished {len(s['unfinished'])} .active segment(s) not included (recording in "
              f"progress, or interrupted: `kinefuse log recover` them): "
              f"{', '.join(s['unfinished'])}")


def _cmd_info(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="kinefuse log info",
                                description="Summarise an MCAP log (one file or a directory).")
    p.add_argument("log", type=Path, help="an .mcap file or a directory of segments")
    p.add_argument("--check", action="store_true",
                   help="also verify structure, chunk CRCs, summary, channels and schemas")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.add_argument("--plot", type=Path, default=None, metavar="PNG",
                   help="also draw a timeline (rates per topic, dropouts, warnings, segments)")
    a = p.parse_args(argv)
    try:
        s = log_summary(a.log)
    except LogFormatError as exc:
        print(f"kinefuse log info: {exc}", file=sys.stderr)
        return 1
    if a.plot is not None:
        from edge.recorder.timeline import write_timeline

        try:
            write_timeline([Path(x["file"]) for x in s["segments"]], a.plot)
        except OSError as exc:
            print(f"kinefuse log info: {exc}", file=sys.stderr)
            return 1
        s["plot"] = str(a.plot)
    rc = 0
    if a.check:
        from edge.recorder.check import check_log

        checks = []
        for seg in s["segments"]:
            r = check_log(Path(seg["file"]))
            checks.append({"file": seg["file"], "ok": r.ok, "passed": r.passed,
                           "problems": r.problems, "warnings": r.warnings})
            if not r.ok:
                rc = 1
        s["check"] = checks
    if a.json:
        print(json.dumps(s, indent=2, sort_keys=True))
        return rc
    _print_summary(s)
    if "plot" in s:
        print(f"timeline   {s['plot']}")
    for c in s.get("check", []):
        print(f"\ncheck {Path(c['file']).name}: {'OK' if c['ok'] else 'PROBLEMS'}")
        for line in c["passed"]:
            print(f"  ok       {line}")
        for line in c["warnings"]:
            print(f"  warning  {line}")
        for line in c["problems"]:
            print(f"  PROBLEM  {line}")
    return rc


def _cmd_recover(argv: list[str]) -> int:
    from edge.recorder.salvage import salvage

    p = argparse.ArgumentParser(
        prog="kinefuse log recover",
        description="Salvage interrupted segments in place: every complete chunk is kept, the "
                    "file gets a summary and X.mcap.active is renamed to X.mcap.")
    p.add_argument("files", type=Path, nargs="+", help="interrupted .mcap.active files")
    p.add_argument("--keep-name", action="store_true", help="do not rename .active files")
    a = p.parse_args(argv)
    rc = 0
    for f in a.files:
        try:
            r = salvage(f, rename=not a.keep_name)
        except (SalvageError, OSError) as exc:
            print(f"{f}: NOT recovered: {exc}", file=sys.stderr)
            rc = 1
            continue
        if r.already_finished:
            print(f"{f}: already a finished log ({r.messages} messages)"
                  + (f"; renamed to {r.path.name}" if r.path != f else ""))
        else:
            print(f"{f} -> {r.path}: kept {r.messages} messages in {r.chunks} chunks "
                  f"({r.kept_bytes / 1e6:.2f} MB); dropped {r.lost_bytes} bytes of an unfinished "
                  f"record ({r.stop_reason})")
    return rc


def export_csv(path: Path, out: Path) -> dict[str, int]:
    """Write imu_<node>.csv, orientations.csv, joints3d.csv, joints2d.csv; returns rows per file.

    Raises LogFormatError.
    """
    from edge.recorder import encode as E
    from edge.recorder import schemas as S
    from edge.recorder.reading import iter_messages, log_files

    files = log_files(path)
    out.mkdir(parents=True, exist_ok=True)
    rows: dict[str, int] = defaultdict(int)
    handles: dict[str, Any] = {}
    writers: dict[str, Any] = {}

    def writer(name: str, header: list[str]) -> Any:
        if name not in writers:
            fh = open(out / name, "w", newline="")
            handles[name] = fh
            writers[name] = csv.writer(fh)
            writers[name].writerow(header)
        return writers[name]

    imu_header = ["t_sample_ns", "t_recv_ns", "utc_ns", "seq", "t_device_us",
                  "acc_raw_x", "acc_raw_y", "acc_raw_z", "gyro_raw_x", "gyro_raw_y", "gyro_raw_z",
                  "mag_raw_x", "mag_raw_y", "mag_raw_z", "acc_x_mps2", "acc_y_mps2", "acc_z_mps2",
                  "gyro_x_rps", "gyro_y_rps", "gyro_z_rps", "mag_x_ut", "mag_y_ut", "mag_z_ut",
                  "temp_c", "flags"]
    try:
        for m in iter_messages(files, topics=None):
            if m.schema == "kinefuse.ImuSample":
                s = E.decode_imu(m.data)
                writer(f"imu_{s.node}.csv", imu_header).writerow(
                    [s.t_sample_ns, s.t_recv_ns, m.publish_time, s.seq, s.t_device_us,
                     *s.acc_raw, *s.gyro_raw, *s.mag_raw, *s.acc_mps2.tolist(),
                     *s.gyro_rps.tolist(), *s.mag_ut.tolist(), s.temp_c, s.flags])
                rows[f"imu_{s.node}.csv"] += 1
            elif m.schema == "kinefuse.FusedPose":
                fp = S.FusedPoseMsg.FromString(m.data)
                wo = writer("orientations.csv", ["t_ns", "utc_ns", "segment", "qw", "qx", "qy",
                                                 "qz"])
                for so in fp.segments:
                    q = so.orientation
                    wo.writerow([fp.t_ns, m.publish_time, so.segment, q.w, q.x, q.y, q.z])
                    rows["orientations.csv"] += 1
                wj = writer("joints3d.csv", ["t_ns", "utc_ns", "joint", "x_m", "y_m", "z_m"])
                for j in fp.joints:
                    wj.writerow([fp.t_ns, m.publish_time, j.joint, j.position.x, j.position.y,
                                 j.position.z])
                    rows["joints3d.csv"] += 1
            elif m.schema == "kinefuse.Joints2D":
                jm = S.Joints2DMsg.FromString(m.data)
                w2 = writer("joints2d.csv", ["t_ns", "utc_ns", "camera", "joint", "u_px", "v_px",
                                             "confidence", "predicted_u_px", "predicted_v_px",
                                             "gate_accepted", "appearance_ok", "position_ok",
                                             "distances_ok"])
                for j in jm.joints:
                    g = j.gate
                    w2.writerow([jm.t_ns, m.publish_time, jm.camera, j.joint, j.u, j.v,
                                 j.confidence, j.predicted_u, j.predicted_v, int(g.accepted),
                                 int(g.appearance_ok), int(g.position_ok), int(g.distances_ok)])
                    rows["joints2d.csv"] += 1
    finally:
        for fh in handles.values():
            fh.close()
    return dict(rows)


def _cmd_export(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="kinefuse log export",
                                description="Export IMU samples, orientations and joints as CSV.")
    p.add_argument("log", type=Path, help="an .mcap file or a directory of segments")
    p.add_argument("--csv", type=Path, required=True, metavar="DIR", help="output directory")
    a = p.parse_args(argv)
    try:
        rows = export_csv(a.log, a.csv)
    except (LogFormatError, OSError) as exc:
        print(f"kinefuse log export: {exc}", file=sys.stderr)
        return 1
    if not rows:
        print(f"{a.log}: no IMU samples or joints to export", file=sys.stderr)
        return 1
    for name, n in sorted(rows.items()):
        print(f"{a.csv / name}: {n} rows")
    return 0


def main(words: list[str], argv: list[str]) -> int:
    sub = words[1] if len(words) > 1 else ""
    if sub == "info":
        return _cmd_info(argv)
    if sub == "recover":
        return _cmd_recover(argv)
    if sub == "export":
        return _cmd_export(argv)
    print("usage: kinefuse log info|recover|export ...", file=sys.stderr)
    return 2
