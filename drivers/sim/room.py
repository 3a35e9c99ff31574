"""The clinic room: its size, furniture (for the camera) and magnetic field (for the IMUs).

World frame ENU, z up, metres; the floor is z = 0 and the room spans [0, size_x] x [0, size_y].
Furniture are axis-aligned boxes (optionally on legs) with a colour; steel ones carry magnetic
dipoles. The earth's field defaults to 49 uT with 65 deg inclination and no declination (north =
+y), about central Europe (the IGRF gives ~48-50 uT, 64-66 deg there).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]

MU0_OVER_4PI = 1e-7  # T m / A


@dataclass(frozen=True)
class Dipole:
    """A point magnetic dipole: position (m, world) and moment (A m^2, world)."""

    position_m: tuple[float, float, float]
    moment_am2: tuple[float, float, float]


@dataclass(frozen=True)
class Furniture:
    """An axis-aligned box: ``center_m`` is the centre of its footprint (x, y).

    ``size_m`` = (dx, dy, dz); the box spans z in [z0_m, z0_m + dz] (a bed's mattress on a frame:
    give ``legs=True`` and the box is drawn as a top slab of thickness ``slab_m`` on four legs).
    ``dipoles`` are its magnetic disturbances (a steel frame magnetised by the earth's field).
    """

    name: str
    center_m: tuple[float, float]
    size_m: tuple[float, float, float]
    color_bgr: tuple[int, int, int]
    z0_m: float = 0.0
    legs: bool = False
    slab_m: float = 0.12
    dipoles: tuple[Dipole, ...] = ()

    @property
    def lo(self) -> F64:
        c, s = self.center_m, self.size_m
        return np.array([c[0] - s[0] / 2, c[1] - s[1] / 2, self.z0_m])

    @property
    def hi(self) -> F64:
        c, s = self.center_m, self.size_m
        return np.array([c[0] + s[0] / 2, c[1] + s[1] / 2, self.z0_m + s[2]])

    def boxes(self) -> list[tuple[F64, F64]]:
        """The solid boxes (lo, hi) it is drawn as."""
        lo, hi = self.lo, self.hi
        if not self.legs:
            return [(lo, hi)]
        out = [(np.array([lo[0], lo[1], hi[2] - self.slab_m]), hi)]
        leg = 0.05
        for x in (lo[0], hi[0] - leg):
            for y in (lo[1], hi[1] - leg):
                out.append((np.array([x, y, lo[2]]),
                            np.array([x + leg, y + leg, hi[2] - self.slab_m])))
        return out


def earth_field_ut(total_ut: float = 49.0, inclination_deg: float = 65.0,
                   declination_deg: float = 0.0) -> F64:
    """Earth field vector in ENU (uT): horizontal part towards magnetic north, dipping down."""
    inc = np.radians(inclination_deg)
    dec = np.radians(declination_deg)
    h = total_ut * np.cos(inc)
    return np.array([h * np.sin(dec), h * np.cos(dec), -total_ut * np.sin(inc)])


@dataclass(frozen=True)
class Room:
    size_m: tuple[float, float, float] = (6.0, 5.0, 2.8)
    furniture: tuple[Furniture, ...] = ()
    earth_ut: tuple[float, float, float] = tuple(earth_field_ut())  # type: ignore[assignment]
    extra_dipoles: tuple[Dipole, ...] = field(default_factory=tuple)

    def dipoles(self) -> list[Dipole]:
        return [d for f in self.furniture for d in f.dipoles] + list(self.extra_dipoles)

    def field_ut(self, p_m: F64) -> F64:
        """Magnetic field (N, 3) in uT, world frame, at points ``p_m`` (N, 3)."""
        p = np.atleast_2d(np.asarray(p_m, dtype=np.float64))
        b = np.broadcast_to(np.asarray(self.earth_ut), p.shape).copy()
        for d in self.dipoles():
            b += dipole_field_ut(p, np.asarray(d.position_m), np.asarray(d.moment_am2))
        return b

    def disturbance_ut(self, p_m: F64) -> F64:
        """|B - B_earth| (N,) in uT: how disturbed the field is at each point."""
        return np.asarray(np.linalg.norm(self.field_ut(p_m) - np.asarray(self.earth_ut), axis=-1))


def dipole_field_ut(p: F64, at: F64, m: F64) -> F64:
    """Field of a point dipole ``m`` (A m^2) at ``at`` evaluated at points ``p`` (N,3), in uT:
    B = mu0/(4 pi) (3 (m.r^) r^ - m) / |r|^3 (clamped at 5 cm so it stays finite)."""
    r = p - at
    d = np.maximum(np.linalg.norm(r, axis=-1, keepdims=True), 0.05)
    rh = r / d
    b_t = MU0_OVER_4PI * (3.0 * np.sum(rh * m, axis=-1, keepdims=True) * rh - m) / d**3
    return np.asarray(b_t * 1e6)
