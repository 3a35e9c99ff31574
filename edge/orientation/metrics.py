"""The BROAD benchmark's error metric and trial reader (Laidig et al., Data 6(7):72, 2021).

``q_err = q_est * conj(q_gt)`` (earth frame); total = 2 acos(|w|), heading = 2 atan(|z / w|),
inclination = 2 acos(sqrt(w^2 + z^2)); per trial the RMSE in degrees over the samples where
``movement`` is true, NaN ground truth skipped.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from edge import quat

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class BroadTrial:
    """One BROAD-format recording (arrays (N, 3) SI, ``opt_quat`` (N, 4) sensor -> ENU)."""

    name: str
    rate_hz: float
    gyr: F64
    acc: F64
    mag: F64
    opt_quat: F64
    movement: NDArray[np.bool_]


@dataclass(frozen=True)
class ErrorRmse:
    """RMSE in degrees of the three BROAD error angles."""

    total: float
    heading: float
    inclination: float

    def as_dict(self) -> dict[str, float]:
        return {"total": self.total, "heading": self.heading, "inclination": self.inclination}


def load_broad(path: Path) -> BroadTrial:
    """Read a BROAD HDF5 trial; raises ValueError naming the file and the missing dataset."""
    import h5py

    with h5py.File(path, "r") as f:
        names = ("imu_gyr", "imu_acc", "imu_mag", "opt_quat", "movement")
        missing = [k for k in names if k not in f]
        if missing or "sampling_rate" not in f.attrs:
            raise ValueError(f"{path}: not a BROAD trial (missing {missing or ['sampling_rate']})")
        return BroadTrial(
            name=path.stem,
            rate_hz=float(f.attrs["sampling_rate"]),
            gyr=np.asarray(f["imu_gyr"][:], dtype=np.float64),
            acc=np.asarray(f["imu_acc"][:], dtype=np.float64),
            mag=np.asarray(f["imu_mag"][:], dtype=np.float64),
            opt_quat=np.asarray(f["opt_quat"][:], dtype=np.float64),
            movement=np.asarray(f["movement"][:], dtype=bool),
        )


def error_angles(q_est: F64, q_gt: F64) -> tuple[F64, F64, F64]:
    """Per-sample (total, heading, inclination) error in rad, NaN where the truth is NaN."""
    e = quat.mul(np.asarray(q_est, dtype=np.float64), quat.conj(q_gt))
    w = np.abs(e[..., 0])
    z = e[..., 3]
    with np.errstate(invalid="ignore", divide="ignore"):
        total = 2.0 * np.arccos(np.clip(w, 0.0, 1.0))
        heading = 2.0 * np.arctan(np.abs(z / w))
        incl = 2.0 * np.arccos(np.clip(np.sqrt(w * w + z * z), 0.0, 1.0))
    return total, heading, incl


def broad_rmse(q_est: F64, q_gt: F64, movement: NDArray[np.bool_]) -> ErrorRmse:
    """The official per-trial RMSE (degrees) over movement samples with valid ground truth."""
    total, heading, incl = error_angles(q_est, q_gt)
    ok = np.asarray(movement, dtype=bool) & np.all(np.isfinite(q_gt), axis=-1)
    if not np.any(ok):
        raise ValueError("no movement samples with valid ground truth")

    def rmse(x: F64) -> float:
        return float(np.degrees(np.sqrt(np.mean(x[ok] ** 2))))

    return ErrorRmse(rmse(total), rmse(heading), rmse(incl))
