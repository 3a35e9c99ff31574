"""The simulated clinic rig: one scenario -> five virtual IMU nodes + one CCTV camera + truth.

    rig = Rig.from_scenario("drivers/sim/scenarios/wash_self.toml", seed=None)
    blocks = rig.imu_blocks()            # {segment: RawImuBlock}, int16 counts, true times
    rig.imu_scales, rig.subject          # ImuScales, SubjectMeasurements
    for frame, truth in rig.frames():    # rendered lazily, one at a time
        ...
    rig.truth                            # dict of arrays (see drivers/sim/README.md)

Sim time starts at 0 ns at the scenario's first motion frame; drivers add their host epoch.
Everything is deterministic for (scenario, seed).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from drivers.sim import bvh, motion
from drivers.sim import scenario as scn
from drivers.sim.camera import CameraModel
from drivers.sim.imu import (
    ImuTruth,
    NodeTruth,
    default_offset,
    draw_node,
    measure,
    sample_times_ns,
    true_motion,
)
from drivers.sim.trajectory import BodyTrajectory
from edge.types import (
    JOINTS,
    MODEL_JOINTS,
    SEGMENTS,
    Frame,
    ImuSample,
    ImuScales,
    RawImuBlock,
    SubjectMeasurements,
)

F64 = NDArray[np.float64]
JOINT_IDX = [MODEL_JOINTS.index(j) for j in JOINTS]


@dataclass(frozen=True)
class FrameTruth:
    """Ground truth of one camera frame (times in sim ns; pixels in the distorted image)."""

    index: int
    t_capture_ns: int  # true middle of the exposure (of the first field when interlaced)
    t_stamp_ns: int  # what the camera stamps: capture + latency
    joints_2d: F64  # (6, 2) JOINTS order
    visible: NDArray[np.bool_]  # (6,)
    occluded_by: tuple[str, ...]  # per joint: "", "self", "occluder", "furniture", "outside"
    joints_3d: F64  # (8, 3) MODEL_JOINTS order, world m
    seg_quat: F64  # (5, 4) SEGMENTS order
    lamp_level: float  # 0 = lamp off, 1 = on (between: switch-on flicker)
    # 576i only: the bottom field (odd rows) is captured half a frame later
    joints_2d_bottom: F64 | None = None  # (6, 2)
    visible_bottom: NDArray[np.bool_] | None = None  # (6,)


class Rig:
    """See the module docstring. Construct with :meth:`from_scenario`."""

    def __init__(self, sc: scn.Scenario, seed: int | None = None) -> None:
        self.scenario = sc
        self.seed = sc.seed if seed is None else int(seed)
        path = sc.motion_path()
        try:
            clip = bvh.load(path)
        except OSError as exc:
            raise scn.ScenarioError(
                f"{sc.source}: cannot read motion file {path}: {exc} (only two clips ship in "
                "drivers/sim/data; the others are read from ../shared/data/mocap/cmu)") from exc
        except bvh.BvhError as exc:
            raise scn.ScenarioError(f"{sc.source}: motion file: {exc}") from exc
        try:
            body = motion.from_clip(clip, lowpass_hz=sc.motion.lowpass_hz, unit=sc.motion.unit,
                                    drop_first=sc.motion.drop_first, start_s=sc.motion.start_s,
                                    duration_s=sc.duration_s, repeat=sc.motion.repeat)
        except motion.MotionError as exc:
            raise scn.ScenarioError(f"{sc.source}: {exc}") from exc
        self.body = body
        self.trajectory = BodyTrajectory(body, sc.subject)
        self.duration_s = self.trajectory.duration_s
        self.room = sc.room
        c = sc.camera
        self.camera = CameraModel.look_at(c.position_m, c.look_at_m, c.width, c.height, c.hfov_deg,
                                          c.pixel_aspect, c.dist)
        self.imu_params = sc.imu
        self.imu_scales: ImuScales = sc.imu.scales()
        sub = body.subject
        rng = np.random.default_rng([self.seed, 1])
        self.nodes: dict[str, NodeTruth] = {
            s: draw_node(rng, s, sc.imu, default_offset(s, sub.upper_arm_m, sub.forearm_m,
                                                         sub.torso_m))
            for s in SEGMENTS
        }
        self._renderer: Any = None

    @classmethod
    def from_scenario(cls, scenario: str | Path | scn.Scenario, seed: int | None = None) -> Rig:
        """Build the rig; raises ScenarioError (bad file, missing clip) with the reason."""
        sc = scenario if isinstance(scenario, scn.Scenario) else scn.load(scenario)
        return cls(sc, seed)

    @property
    def subject(self) -> SubjectMeasurements:
        return self.body.subject

    # --- IMUs ---------------------------------------------------------------------------------
    @cached_property
    def _imu(self) -> dict[str, tuple[RawImuBlock, ImuTruth]]:
        out = {}
        for i, s in enumerate(SEGMENTS):
            node = self.nodes[s]
            t = sample_times_ns(node, self.imu_params, self.duration_s)
            tr = true_motion(self.trajectory, self.room, node, self.imu_params, t)
            blk = measure(tr, node, self.imu_params, np.random.default_rng([self.seed, 2, i]))
            out[s] = (blk, tr)
        return out

    def imu_blocks(self) -> dict[str, RawImuBlock]:
        """Raw int16 samples of every node over the whole scenario (true times, sim ns)."""
        return {s: v[0] for s, v in self._imu.items()}

    def imu_truth(self) -> dict[str, ImuTruth]:
        """Noise-free readings, sensor and segment orientations at each node's sample times."""
        return {s: v[1] for s, v in self._imu.items()}

    def device_time_us(self, segment: str, t_true_ns: NDArray[np.int64]) -> NDArray[np.int64]:
        """The node's own microsecond clock (u32, wrapping) at true times: it runs
        ``clock_ppm`` fast and starts at a per-node offset (so samples are exactly 1/odr apart
        on it)."""
        node = self.nodes[segment]
        start = int(np.random.default_rng([self.seed, 3, SEGMENTS.index(segment)]).integers(
            0, 1 << 31))
        us = np.floor(start + t_true_ns.astype(np.float64) * 1e-3 * (1.0 + node.clock_ppm * 1e-6))
        return (us.astype(np.int64)) % (1 << 32)

    def imu_samples(self, segment: str, epoch_ns: int = 0,
                    transport_ns: int = 2_000_000) -> list[ImuSample]:
        """The node's samples as edge.types.ImuSample (SI from the announced scales), with
        ``t_sample_ns`` = epoch + true time (ideal clock sync) and a fixed transport delay."""
        blk = self.imu_blocks()[segment]
        sc = self.imu_scales
        dev = self.device_time_us(segment, blk.t_true_ns)
        out = []
        for k in range(blk.t_true_ns.shape[0]):
            a, g, m = blk.acc[k], blk.gyro[k], blk.mag[k]
            t = epoch_ns + int(blk.t_true_ns[k])
            out.append(ImuSample(
                node=segment, seq=k, t_device_us=int(dev[k]), t_sample_ns=t,
                t_recv_ns=t + transport_ns,
                acc_raw=(int(a[0]), int(a[1]), int(a[2])), gyro_raw=(int(g[0]), int(g[1]),
                                                                     int(g[2])),
                mag_raw=(int(m[0]), int(m[1]), int(m[2])),
                acc_mps2=a.astype(np.float64) * sc.acc_mps2_per_lsb,
                gyro_rps=g.astype(np.float64) * sc.gyro_rps_per_lsb,
                mag_ut=m.astype(np.float64) * sc.mag_ut_per_lsb,
                temp_c=float(blk.temp_c[k]), flags=int(blk.flags[k])))
        return out

    # --- camera -------------------------------------------------------------------------------
    @property
    def n_frames(self) -> int:
        return int(np.floor(self.duration_s * self.scenario.camera.fps + 1e-9)) + 1

    def frame_times_ns(self) -> NDArray[np.int64]:
        """True capture times (middle of exposure) of every frame, sim ns."""
        return np.round(np.arange(self.n_frames) / self.scenario.camera.fps * 1e9).astype(np.int64)

    @property
    def renderer(self) -> Any:
        if self._renderer is None:
            from drivers.sim.render import Renderer

            self._renderer = Renderer(self)
        return self._renderer

    @cached_property
    def geometry(self) -> Any:
        """Per-frame primitives and visibility (no pixels; cheap to build)."""
        from drivers.sim.render import Geometry

        return Geometry(self)

    def frame_truth(self, i: int) -> FrameTruth:
        """Ground truth of frame ``i`` without rendering it (visibility by ray casting)."""
        if not 0 <= i < self.n_frames:
            raise IndexError(f"frame {i} outside 0..{self.n_frames - 1}")
        return self.geometry.truth(i)  # type: ignore[no-any-return]

    def frame(self, i: int) -> tuple[Frame, FrameTruth]:
        """Render frame ``i`` (0 <= i < n_frames)."""
        if not 0 <= i < self.n_frames:
            raise IndexError(f"frame {i} outside 0..{self.n_frames - 1}")
        img, tr = self.renderer.render(i)
        f = Frame(camera="sim", seq=i, t_sample_ns=tr.t_stamp_ns, t_recv_ns=tr.t_stamp_ns,
                  t_device_ns=tr.t_stamp_ns, image=img)
        return f, tr

    def frames(self, start: int = 0, stop: int | None = None) -> Iterator[tuple[Frame, FrameTruth]]:
        """Rendered frames in order (lazy: each is rendered when the iterator reaches it)."""
        stop = self.n_frames if stop is None else min(stop, self.n_frames)
        for i in range(start, stop):
            yield self.frame(i)

    # --- ground truth -------------------------------------------------------------------------
    @cached_property
    def truth(self) -> dict[str, NDArray[Any]]:
        """All ground truth as arrays (keys documented in drivers/sim/README.md). Camera-frame
        entries are computed geometrically (no rendering)."""
        tf = self.frame_times_ns()
        fts = [self.frame_truth(i) for i in range(self.n_frames)]
        imu = self.imu_truth()
        ref = imu[SEGMENTS[0]].t_ns
        ref_s = ref.astype(np.float64) * 1e-9
        seg_q = self.trajectory.seg_quat(ref_s)
        cam = self.camera
        return {
            "t_ns": tf,
            "t_stamp_ns": np.array([f.t_stamp_ns for f in fts], dtype=np.int64),
            "joints_2d": np.stack([f.joints_2d for f in fts]),
            "visible": np.stack([f.visible for f in fts]),
            "joints_3d": np.stack([f.joints_3d for f in fts]),
            "seg_quat": np.stack([f.seg_quat for f in fts]),
            "lamp_level": np.array([f.lamp_level for f in fts]),
            **({"joints_2d_bottom": np.stack([f.joints_2d_bottom for f in fts]),  # type: ignore[misc]
                "visible_bottom": np.stack([f.visible_bottom for f in fts])}  # type: ignore[misc]
               if self.scenario.camera.interlaced else {}),
            "imu_t_ns": ref,
            "imu_joints_3d": self.trajectory.joints(ref_s),
            "seg_quat_imu": seg_q,
            "sensor_quat": np.stack(
                [true_motion(self.trajectory, self.room, self.nodes[s], self.imu_params,
                             ref).sensor_quat for s in SEGMENTS], 1),
            "mount_quat": np.array([self.nodes[s].mount_quat for s in SEGMENTS]),
            "sensor_offset_m": np.array([self.nodes[s].offset_m for s in SEGMENTS]),
            "P": cam.P, "K": cam.K, "dist": cam.dist, "rvec": cam.rvec, "tvec": cam.tvec,
            "image_size": np.array([cam.width, cam.height]),
            "subject": np.array([self.subject.shoulder_width_m, self.subject.upper_arm_m,
                                 self.subject.forearm_m, self.subject.torso_m]),
        }

    def save_truth(self, path: str | Path) -> None:
        np.savez_compressed(path, **self.truth)  # type: ignore[arg-type]
