"""Synthetic IMU samples and CCTV-like frames for the recorder's benchmark, tests and fault runs.

Not a simulator of anything physical (that is drivers/sim): values are plausible but arbitrary;
what matters is that every field is filled and distinct per sample so round trips are checkable.
``python -m edge.recorder.synthetic DIR`` records a real-time synthetic session until killed (the
kill -9 fault test runs it as a subprocess) and prints ``sent T_NS N_IMU N_FRAMES`` progress lines.
"""

from __future__ import annotations

import sys
import time

import numpy as np
from numpy.typing import NDArray

from edge.types import SEGMENTS, Frame, ImuSample

W, H = 720, 576


def imu_sample(node: str, seq: int, t_ns: int) -> ImuSample:
    """A sample whose every field depends on (node, seq): checkable after a round trip."""
    k = sum(node.encode()) % 256 + seq
    ax, ay = 0.3 * np.sin(k * 0.01), 0.3 * np.cos(k * 0.013)
    return ImuSample(node=node, seq=seq, t_device_us=(seq * 4444 + 7) & 0xFFFFFFFF,
                     t_sample_ns=t_ns - 1_500_000, t_recv_ns=t_ns,
                     acc_raw=(int(ax * 1000), int(ay * 1000), 2048 - (seq % 7)),
                     gyro_raw=(seq % 300 - 150, -(seq % 17), 5), mag_raw=(120, -40, 300 + seq % 3),
                     acc_mps2=np.array((ax, ay, 9.81)),
                     gyro_rps=np.array((0.001 * (seq % 300 - 150), -0.01, 0.0025)),
                     mag_ut=np.array((18.0, -6.0, 45.0 + 0.1 * (seq % 3))),
                     temp_c=31.5 + 0.01 * (seq % 10), flags=seq % 4)


def cctv_frames(n: int, seed: int = 1, w: int = W, h: int = H) -> list[NDArray[np.uint8]]:
    """CCTV-like BGR frames: a lit room gradient, a moving figure, sensor noise, a caption."""
    import cv2

    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w]
    base = (90 + 60 * (xx / w) + 40 * (yy / h)).astype(np.float32)
    out = []
    for i in range(n):
        img = np.dstack([base * 0.9, base, base * 1.05])
        img += rng.normal(0, 4.0, img.shape).astype(np.float32)
        img = np.clip(img, 0, 255).astype(np.uint8)
        cx = (w // 4 + 40 * i) % max(1, w - 130)
        cv2.rectangle(img, (cx, h // 4), (cx + 120, 3 * h // 4), (60, 70, 160), -1)
        cv2.circle(img, (cx + 60, h // 5), max(5, h // 16), (120, 150, 200), -1)
        cv2.putText(img, f"CAM1 {i:04d}", (20, 40), cv2.FONT_HERSHEY_SIMPLEX, 1.0,
                    (255, 255, 255), 2)
        out.append(img)
    return out


def jpeg(img: NDArray[np.uint8], quality: int = 90) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return bytes(buf.tobytes())


def frame(camera: str, seq: int, t_ns: int, image: NDArray[np.uint8]) -> Frame:
    return Frame(camera=camera, seq=seq, t_sample_ns=t_ns - 20_000_000, t_recv_ns=t_ns,
                 t_device_ns=seq * 40_000_000, image=image)


def _record_until_killed(directory: str) -> int:
    """Record 5 x 225 Hz IMU + 25 fps 320x240 JPEG in real time; print progress every 50 ms."""
    from pathlib import Path

    from edge.recorder.recorder import Recorder, RecorderConfig, SessionMetadata

    imgs = cctv_frames(4, w=320, h=240)
    jpegs = [jpeg(i) for i in imgs]
    rec = Recorder(RecorderConfig(directory=Path(directory), free_space_floor_bytes=0,
                                  name="kill"), SessionMetadata(device_name="killtest"))
    rec.start()
    t0 = time.monotonic_ns()
    n_imu = n_cam = 0
    next_report = t0
    period_imu = 1e9 / 225.0
    while True:
        now = time.monotonic_ns()
        due = int((now - t0) / period_imu)
        while n_imu // len(SEGMENTS) <= due:
            seq = n_imu // len(SEGMENTS)
            node = SEGMENTS[n_imu % len(SEGMENTS)]
            rec.write_imu(imu_sample(node, seq, t0 + int(seq * period_imu)))
            n_imu += 1
        while n_cam * 40_000_000 <= now - t0:
            rec.write_frame(frame("ceiling", n_cam, t0 + n_cam * 40_000_000,
                                  imgs[n_cam % 4]), jpeg_bytes=jpegs[n_cam % 4])
            n_cam += 1
        if now >= next_report:
            # what has been handed to the recorder by host time `now`
            sys.stdout.write(f"sent {now} {n_imu} {n_cam}\n")
            sys.stdout.flush()
            next_report = now + 50_000_000
        time.sleep(0.005)


if __name__ == "__main__":
    sys.exit(_record_until_killed(sys.argv[1]))
