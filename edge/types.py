"""The values that cross layer boundaries: IMU samples, camera frames, driver events, body names.

Units are SI (DESIGN.md). Times are int64 nanoseconds on the host's ``time.monotonic_ns()`` clock
unless a field says it is a raw device time.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

# --- the body model (DESIGN.md "Names") ---------------------------------------------------------
SEGMENTS: tuple[str, ...] = (
    "torso",
    "left_upper_arm",
    "left_forearm",
    "right_upper_arm",
    "right_forearm",
)
JOINTS: tuple[str, ...] = (
    "left_shoulder",
    "left_elbow",
    "left_hand",
    "right_shoulder",
    "right_elbow",
    "right_hand",
)
#: Joints inside the model that are not tracked in the image.
MODEL_JOINTS: tuple[str, ...] = ("root", "neck") + JOINTS
#: Connected tracked parts (the paper's Fig. 2), used by the distance gate.
JOINT_LINKS: tuple[tuple[str, str], ...] = (
    ("left_shoulder", "right_shoulder"),
    ("left_shoulder", "left_elbow"),
    ("left_elbow", "left_hand"),
    ("right_shoulder", "right_elbow"),
    ("right_elbow", "right_hand"),
)
GRAVITY_MPS2: float = 9.81


class SampleFlags(enum.IntFlag):
    """Status bits carried with every IMU sample (mirrors the wire protocol's SAMPLE flags)."""

    NONE = 0
    ACC_CLIPPED = 1 << 0
    GYRO_CLIPPED = 1 << 1
    MAG_OVERFLOW = 1 << 2
    FIFO_OVERFLOW = 1 << 3
    MAG_STALE = 1 << 4


@dataclass(frozen=True, slots=True)
class ImuSample:
    """One 9-axis sample from one IMU node.

    ``acc_raw``/``gyro_raw``/``mag_raw`` are the chip's int16 counts; the ``*_mps2``, ``*_rps``,
    ``*_ut`` arrays are the same values scaled to SI with the scales the node announced (and in the
    sensor frame; no calibration applied). ``t_device_us`` is the node's raw u32 microsecond clock.
    """

    node: str
    seq: int
    t_device_us: int
    t_sample_ns: int
    t_recv_ns: int
    acc_raw: tuple[int, int, int]
    gyro_raw: tuple[int, int, int]
    mag_raw: tuple[int, int, int]
    acc_mps2: NDArray[np.float64]
    gyro_rps: NDArray[np.float64]
    mag_ut: NDArray[np.float64]
    temp_c: float = float("nan")
    flags: int = 0


@dataclass(frozen=True, slots=True)
class Frame:
    """One camera image (or one field of an interlaced frame).

    ``image`` is HxWx3 uint8 BGR (OpenCV order). ``t_sample_ns`` is the capture time on the host
    clock (the middle of the exposure where known), ``t_device_ns`` the driver's own timestamp.
    ``jpeg``: the compressed bytes exactly as the camera delivered them, when it delivered JPEG /
    MJPEG and ``image`` is that picture decoded unchanged (None otherwise: raw YUYV capture, RTSP,
    a deinterlaced field); the recorder stores them as they are instead of encoding ``image``.
    """

    camera: str
    seq: int
    t_sample_ns: int
    t_recv_ns: int
    t_device_ns: int
    image: NDArray[np.uint8]
    field: str = "frame"  # "frame", or "top"/"bottom" for a bob-deinterlaced field
    jpeg: bytes | None = None


class EventKind(enum.Enum):
    CONNECTED = "connected"
    DISCONNECTED = "disconnected"
    REBOOT = "reboot"
    DROPS = "drops"
    CLOCK_FIT = "clock_fit"
    STATUS = "status"
    ERROR = "error"
    INFO = "info"


@dataclass(frozen=True, slots=True)
class DriverEvent:
    """Something a driver wants the service, the log and the health monitor to know."""

    source: str
    kind: EventKind
    t_ns: int
    message: str
    data: dict[str, Any] = field(default_factory=dict)


# --- body frames and subject measurements --------------------------------------------------------
# Segment frame convention (every layer relies on it; the sim's ground truth is expressed in it).
# At the reference pose (N-pose: standing upright, arms hanging at the sides, palms facing the
# thighs) every segment frame is parallel to the torso frame, and the torso frame is
# x forward (out of the chest), y to the subject's left, z up. So in the reference pose a subject
# facing world +x (east) has every segment orientation equal to the identity quaternion.
# The model's points, with q_s the orientation of segment s (v_world = q_s v q_s*):
#   neck      = root + q_torso * (0, 0, torso_m)            root = base of the spine (pelvis top)
#   shoulder  = neck + q_torso * (0, +-shoulder_width_m/2, 0)   (+ left, - right)
#   elbow     = shoulder + q_upper_arm * (0, 0, -upper_arm_m)
#   hand      = elbow + q_forearm * (0, 0, -forearm_m)
# That is the paper's Eq. 6 body-segment vector V for each link.
BONE_DIRECTIONS: dict[str, tuple[float, float, float]] = {
    "torso": (0.0, 0.0, 1.0),
    "left_girdle": (0.0, 1.0, 0.0),
    "right_girdle": (0.0, -1.0, 0.0),
    "left_upper_arm": (0.0, 0.0, -1.0),
    "left_forearm": (0.0, 0.0, -1.0),
    "right_upper_arm": (0.0, 0.0, -1.0),
    "right_forearm": (0.0, 0.0, -1.0),
}


@dataclass(frozen=True, slots=True)
class SubjectMeasurements:
    """The paper's subject measurements, in metres (shoulder_width_m is shoulder to shoulder)."""

    shoulder_width_m: float
    upper_arm_m: float
    forearm_m: float
    torso_m: float


# --- raw chip output, as the simulated rig produces it for virtual nodes and fake chips ----------
@dataclass(frozen=True, slots=True)
class ImuScales:
    """Full-scale ranges and LSB-to-SI scales a node announces (HELLO) or a driver configures."""

    chip: str
    acc_fs_g: float
    gyro_fs_dps: float
    acc_mps2_per_lsb: float
    gyro_rps_per_lsb: float
    mag_ut_per_lsb: float
    odr_hz: float


@dataclass(frozen=True)
class RawImuBlock:
    """A block of N raw samples of one node, as its chip would produce them.

    ``t_true_ns`` is the true measurement time on the simulation's ideal clock (the virtual node
    or fake chip applies its own imperfect clock); the count arrays are int16 (N, 3) in the sensor
    frame; ``temp_c`` float (N,); ``flags`` uint8 (N,) of :class:`SampleFlags`.
    """

    t_true_ns: NDArray[np.int64]
    acc: NDArray[np.int16]
    gyro: NDArray[np.int16]
    mag: NDArray[np.int16]
    temp_c: NDArray[np.float64]
    flags: NDArray[np.uint8]
