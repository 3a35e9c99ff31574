"""Scenario files (TOML) -> frozen dataclasses, with validation that names the bad key.

See drivers/sim/README.md for every key; drivers/sim/scenarios/ holds the shipped ones. A motion
file path is relative to the scenario file (shipped clips live in drivers/sim/data/), or absolute.
"""

from __future__ import annotations

import dataclasses
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from drivers.sim.imu import ImuParams
from drivers.sim.room import Dipole, Furniture, Room, earth_field_ut
from drivers.sim.trajectory import Placement, Waypoint


class ScenarioError(ValueError):
    """A scenario file that cannot be used (names the file and the key)."""


@dataclass(frozen=True)
class MotionSpec:
    file: str
    start_s: float = 0.0
    lowpass_hz: float = 6.0
    unit: str = "auto"
    drop_first: bool | None = None
    repeat: str = "none"  # "pingpong": forwards/backwards to fill a longer duration_s


@dataclass(frozen=True)
class CameraSpec:
    """Ceiling CCTV: pose by position and look-at point, pinhole from the horizontal FOV."""

    position_m: tuple[float, float, float] = (0.4, 0.4, 2.7)
    look_at_m: tuple[float, float, float] = (3.0, 2.5, 0.9)
    width: int = 720
    height: int = 576
    fps: float = 25.0
    hfov_deg: float = 80.0
    pixel_aspect: float = 1.0  # fy / fx
    dist: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)  # OpenCV k1 k2 p1 p2 k3
    latency_ms: float = 0.0  # frame timestamp minus true capture time
    exposure_ms: float = 20.0  # motion blur length (0 = none)
    interlaced: bool = False  # 576i: two fields 20 ms apart in one frame
    jpeg_quality: int = 75  # 0 = no compression artefacts
    noise_sigma: float = 3.0  # sensor noise, grey levels at unit gain
    vignetting: float = 0.35
    osd: str = ""  # burnt-in on-screen display, e.g. "CAM 01": date/time + this text, top left


@dataclass(frozen=True)
class LightingSpec:
    """Room lamp state and the camera's automatic gain."""

    lamp_on: bool = True  # at t = 0
    switch_s: tuple[float, ...] = ()  # times the lamp toggles
    ambient: float = 0.55  # daylight level (relative)
    lamp: float = 0.65  # extra level when the lamp is on
    agc_time_s: float = 1.5  # auto-gain time constant
    gain_drift: float = 0.06  # slow random gain wander (relative, 1 sigma)


@dataclass(frozen=True)
class OccluderSpec:
    """Something that passes between the camera and the subject.

    ``kind`` = "person" (a second person walking along ``path``), "box" (a carried/rolled object
    of ``size_m``), or "panel" (a standing screen). ``path`` lists [t_s, x_m, y_m] points; the
    occluder is present only between the first and last time.
    """

    kind: str = "person"
    path: tuple[tuple[float, float, float], ...] = ()
    size_m: tuple[float, float, float] = (0.6, 0.4, 1.0)
    z0_m: float = 0.0
    color_bgr: tuple[int, int, int] = (60, 90, 150)


@dataclass(frozen=True)
class Scenario:
    name: str
    motion: MotionSpec
    source: str = "<scenario>"
    description: str = ""
    seed: int = 0
    duration_s: float | None = None
    subject: Placement = field(default_factory=Placement)
    room: Room = field(default_factory=Room)
    camera: CameraSpec = field(default_factory=CameraSpec)
    lighting: LightingSpec = field(default_factory=LightingSpec)
    occluders: tuple[OccluderSpec, ...] = ()
    imu: ImuParams = field(default_factory=ImuParams)
    base_dir: str = "."
    shirt_bgr: tuple[int, int, int] = (140, 80, 40)
    trousers_bgr: tuple[int, int, int] = (60, 50, 45)
    skin_bgr: tuple[int, int, int] = (120, 150, 200)

    def motion_path(self) -> Path:
        p = Path(self.motion.file).expanduser()
        return p if p.is_absolute() else Path(self.base_dir) / p

    def replace(self, **kw: Any) -> Scenario:
        return dataclasses.replace(self, **kw)


def _convert(tp: Any, v: Any, where: str) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return v
    if origin in (typing.Union, types.UnionType):
        if v is None and type(None) in args:
            return None
        errs = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _convert(a, v, where)
            except ScenarioError as e:
                errs.append(str(e))
        raise ScenarioError(errs[0] if errs else f"{where}: bad value {v!r}")
    if dataclasses.is_dataclass(tp):
        if not isinstance(v, dict):
            raise ScenarioError(f"{where}: expected a table, got {v!r}")
        return _build(tp, v, where)  # type: ignore[arg-type]
    if origin is tuple:
        if not isinstance(v, list | tuple):
            raise ScenarioError(f"{where}: expected a list, got {v!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], x, f"{where}[{i}]") for i, x in enumerate(v))
        if len(args) != len(v):
            raise ScenarioError(f"{where}: expected {len(args)} values, got {len(v)}")
        return tuple(_convert(a, x, f"{where}[{i}]") for i, (a, x) in enumerate(zip(args, v,
                                                                                  strict=True)))
    if tp is float:
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise ScenarioError(f"{where}: expected a number, got {v!r}")
        return float(v)
    if tp is int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise ScenarioError(f"{where}: expected an integer, got {v!r}")
        return v
    if tp is bool:
        if not isinstance(v, bool):
            raise ScenarioError(f"{where}: expected true/false, got {v!r}")
        return v
    if tp is str:
        if not isinstance(v, str):
            raise ScenarioError(f"{where}: expected a string, got {v!r}")
        return v
    raise ScenarioError(f"{where}: unsupported type {tp}")


def _build(cls: type, d: dict[str, Any], where: str) -> Any:
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls) if f.init]
    for k in d:
        if k not in names:
            raise ScenarioError(f"{where}: unknown key {k!r}; accepted: {', '.join(names)}")
    kw = {k: _convert(hints[k], v, f"{where}.{k}" if where else k) for k, v in d.items()}
    try:
        return cls(**kw)
    except TypeError as exc:
        raise ScenarioError(f"{where}: {exc}") from exc


def from_dict(d: dict[str, Any], base_dir: str | Path = ".", source: str = "<dict>") -> Scenario:
    """Build and validate a Scenario from a parsed TOML table; raises ScenarioError."""
    d = dict(d)
    room = dict(d.pop("room", {}))
    if "earth_ut" in room or "inclination_deg" in room or "declination_deg" in room:
        tot = room.pop("earth_ut", 49.0)
        inc = room.pop("inclination_deg", 65.0)
        dec = room.pop("declination_deg", 0.0)
        room["earth_ut"] = list(earth_field_ut(float(tot), float(inc), float(dec)))
    subj = dict(d.pop("subject", {}))
    if "path" in subj:
        subj["path"] = [w if isinstance(w, dict) else dict(zip(("t_s", "x_m", "y_m",
                                                                  "heading_deg"), w, strict=False))
                        for w in subj["path"]]
    if "motion" not in d:
        raise ScenarioError(f"{source}: missing [motion] table (with file = ...)")
    try:
        sc: Scenario = _build(Scenario, {**d, "room": room, "subject": subj}, "")
    except ScenarioError as exc:
        raise ScenarioError(f"{source}: {exc}") from exc
    sc = dataclasses.replace(sc, base_dir=str(base_dir), source=source)
    _validate(sc)
    return sc


def _validate(sc: Scenario) -> None:
    c = sc.camera
    if not (16 <= c.width <= 4096 and 16 <= c.height <= 4096):
        raise ScenarioError(f"{sc.source}: camera.width/height {c.width}x{c.height} out of range")
    if not 5.0 <= c.hfov_deg <= 170.0:
        raise ScenarioError(f"{sc.source}: camera.hfov_deg {c.hfov_deg} must be in [5, 170]")
    if not 1.0 <= c.fps <= 240.0:
        raise ScenarioError(f"{sc.source}: camera.fps {c.fps} must be in [1, 240]")
    if len(c.dist) not in (4, 5, 8):
        raise ScenarioError(f"{sc.source}: camera.dist needs 4, 5 or 8 coefficients")
    if not 0 <= c.jpeg_quality <= 100:
        raise ScenarioError(f"{sc.source}: camera.jpeg_quality must be 0 (off) .. 100")
    if sc.duration_s is not None and sc.duration_s <= 0:
        raise ScenarioError(f"{sc.source}: duration_s must be positive")
    for o in sc.occluders:
        if o.kind not in ("person", "box", "panel"):
            raise ScenarioError(f"{sc.source}: occluder kind {o.kind!r}; accepted: person, box, "
                                "panel")
        if len(o.path) < 1:
            raise ScenarioError(f"{sc.source}: occluder needs a path of [t_s, x_m, y_m] points")
    if sc.imu.odr_hz <= 0 or sc.imu.acc_fs_g not in (2.0, 4.0, 8.0, 16.0) \
            or sc.imu.gyro_fs_dps not in (250.0, 500.0, 1000.0, 2000.0):
        raise ScenarioError(f"{sc.source}: imu.acc_fs_g must be 2/4/8/16 and imu.gyro_fs_dps "
                            "250/500/1000/2000")


def load(path: str | Path) -> Scenario:
    """Read a scenario TOML file; raises ScenarioError (bad content) or OSError (unreadable)."""
    p = Path(path)
    try:
        d = tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{p}: not valid TOML: {exc}") from exc
    return from_dict(d, base_dir=p.parent, source=str(p))


__all__ = ["CameraSpec", "Dipole", "Furniture", "LightingSpec", "MotionSpec", "OccluderSpec",
           "Scenario", "ScenarioError", "Waypoint", "from_dict", "load"]
