"""Published orientation filters, run the same way as ours for side-by-side evaluation.

These import the ``bench`` extras (``vqf``, ``ahrs``, ``imufusion``) lazily; the product never
imports this module at run time. Every runner takes (N, 3) arrays in SI units (rad/s, m/s^2, uT)
and the sampling rate in Hz, and returns (N, 4) sensor -> ENU quaternions, scalar first.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from edge import quat

F64 = NDArray[np.float64]

#: +90 deg about the vertical: turns a north-west-up earth frame into east-north-up
#: (v_enu = Rz(+90) v_nwu, since north = +x in NWU and +y in ENU).
NWU_TO_ENU: F64 = np.array([math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)])


def run_vqf(gyr: F64, acc: F64, mag: F64, rate_hz: float) -> F64:
    """VQF (Laidig & Seel 2023), online 9D with its default parameters (ENU already)."""
    from vqf import VQF

    f = VQF(1.0 / rate_hz)
    out = f.updateBatch(np.ascontiguousarray(gyr, dtype=np.float64),
                        np.ascontiguousarray(acc, dtype=np.float64),
                        np.ascontiguousarray(mag, dtype=np.float64))
    return np.asarray(out["quat9D"], dtype=np.float64)


def _ahrs_to_enu(q: F64) -> F64:
    return quat.mul(NWU_TO_ENU, q)


def run_madgwick(gyr: F64, acc: F64, mag: F64, rate_hz: float, beta: float = 0.12) -> F64:
    """Madgwick MARG (``ahrs`` package), gain beta 0.12 as in the BROAD paper; NWU -> ENU."""
    from ahrs.filters import Madgwick

    f = Madgwick(gyr=gyr, acc=acc, mag=mag, frequency=rate_hz, gain=beta)
    return _ahrs_to_enu(np.asarray(f.Q, dtype=np.float64))


def run_mahony(gyr: F64, acc: F64, mag: F64, rate_hz: float,
               k_p: float = 0.74, k_i: float = 0.0012) -> F64:
    """Mahony (``ahrs`` package) with the BROAD authors' parameters Kp 0.74, Ki 0.0012 (ENU)."""
    from ahrs.filters import Mahony

    f = Mahony(gyr=gyr, acc=acc, mag=mag, frequency=rate_hz, k_P=k_p, k_I=k_i)
    # ahrs.filters.Mahony already works in an east-north-up frame (checked on BROAD: turning
    # it by +90 deg like Madgwick gives ~88 deg heading error).
    return np.asarray(f.Q, dtype=np.float64)


def run_imufusion(gyr: F64, acc: F64, mag: F64, rate_hz: float) -> F64:
    """x-io Fusion (``imufusion``) with the settings of its own example script, ENU convention.

    The convention has to be set as an attribute after construction (the constructor argument is
    ignored by the binding). Fusion takes deg/s and g.
    """
    import imufusion

    settings = imufusion.AhrsSettings()
    settings.convention = imufusion.CONVENTION_ENU
    settings.gain = 0.5
    settings.gyroscope_range = 2000.0
    settings.acceleration_rejection = 10.0
    settings.magnetic_rejection = 10.0
    settings.rejection_timeout = int(5 * rate_hz)
    settings.sample_rate = float(rate_hz)
    ahrs = imufusion.Ahrs()
    ahrs.set_settings(settings)
    bias_settings = imufusion.BiasSettings()
    bias_settings.sample_rate = float(rate_hz)
    bias = imufusion.Bias()
    bias.set_settings(bias_settings)
    g_dps = np.degrees(np.asarray(gyr, dtype=np.float64))
    a_g = np.asarray(acc, dtype=np.float64) / 9.80665
    m = np.asarray(mag, dtype=np.float64)
    out = np.empty((g_dps.shape[0], 4))
    for i in range(g_dps.shape[0]):
        gi = bias.update(g_dps[i])
        ahrs.update(gi, a_g[i], m[i])
        out[i] = ahrs.get_quaternion()
    return out


PEERS: dict[str, Callable[[F64, F64, F64, float], F64]] = {
    "vqf": run_vqf,
    "madgwick": run_madgwick,
    "mahony": run_mahony,
    "imufusion": run_imufusion,
}
