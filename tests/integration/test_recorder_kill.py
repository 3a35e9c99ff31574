"""kill -9 of a recording process at random moments: after salvage at most ~1.5 s is missing and
everything before it is intact (counted against what the process reported as sent)."""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from edge.recorder import salvage
from edge.recorder.check import check_log
from edge.types import SEGMENTS

ROOT = Path(__file__).resolve().parents[2]
MAX_LOSS_NS = 1_500_000_000


def _record_and_kill(d: Path, delay_s: float) -> tuple[int, list[tuple[int, int, int]]]:
    err = open(d / "child.stderr", "w+")  # noqa: SIM115 (closed below)
    proc = subprocess.Popen([sys.executable, "-m", "edge.recorder.synthetic", str(d)],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=err, text=True)
    progress: list[tuple[int, int, int]] = []
    started = threading.Event()

    def read() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            _, t, n_imu, n_cam = line.split()
            progress.append((int(t), int(n_imu), int(n_cam)))
            started.set()

    th = threading.Thread(target=read, daemon=True)
    th.start()
    if not started.wait(60):
        proc.kill()
        proc.wait()
        err.seek(0)
        raise AssertionError(f"the recording child did not start: {err.read()}")
    time.sleep(delay_s)
    t_kill = time.monotonic_ns()  # CLOCK_MONOTONIC is system-wide: same clock as the child's
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    th.join(5)
    assert proc.stdout is not None
    proc.stdout.close()
    err.close()
    return t_kill, progress


def test_kill_9_at_random_moments_loses_at_most_1_5_s() -> None:
    seed = random.randrange(1 << 30)
    rng = random.Random(seed)
    import tempfile

    for trial, delay in enumerate([rng.uniform(0.2, 1.0), rng.uniform(1.0, 2.5),
                                   rng.uniform(2.5, 3.5)]):
        with tempfile.TemporaryDirectory() as tmp:
            d = Path(tmp)
            t_kill, progress = _record_and_kill(d, delay)
            active = list(d.glob("*.mcap.active"))
            assert len(active) == 1 and not list(d.glob("*.mcap"))
            res = salvage(active[0])
            assert check_log(res.path).ok, check_log(res.path).problems
            seqs: dict[str, list[int]] = {}
            last_recv = 0
            with open(res.path, "rb") as fh:
                for _s, ch, _m, dec in make_reader(
                        fh, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
                    if ch.topic.startswith("/imu/") or ch.topic == "/camera/frame_info":
                        seqs.setdefault(ch.topic, []).append(dec.seq)
                        if ch.topic.startswith("/imu/"):
                            last_recv = max(last_recv, dec.t_recv_ns)
            ctx = f"seed {seed} trial {trial} delay {delay:.2f} s"
            # everything before the loss is intact: each topic is a gap-free prefix
            for topic, s in seqs.items():
                assert s == list(range(len(s))), f"{ctx}: gap in {topic}"
            n_imu = sum(len(v) for k, v in seqs.items() if k.startswith("/imu/"))
            sent_before = max([n for t, n, _ in progress if t <= t_kill - MAX_LOSS_NS],
                              default=0)
            sent_total = progress[-1][1]
            assert n_imu >= sent_before, (
                f"{ctx}: recovered {n_imu} IMU samples, {sent_before} were sent more than "
                f"1.5 s before the kill")
            assert n_imu <= sent_total + len(SEGMENTS) * 20, ctx
            if sent_before:
                assert t_kill - last_recv <= MAX_LOSS_NS, (
                    f"{ctx}: last recovered sample {(t_kill - last_recv) / 1e9:.2f} s before the "
                    f"kill")
