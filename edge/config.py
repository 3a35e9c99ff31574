"""The service configuration: ONE TOML file parsed into frozen dataclasses.

Precedence (highest first), implemented in one place, :func:`resolve`:

1. the command line (``overrides``: dotted keys such as ``recorder.dir``),
2. the environment (``KINEFUSE_<SECTION>__<KEY>``, ``__`` separating levels, for example
   ``KINEFUSE_RECORDER__DIR=/mnt/ssd`` or ``KINEFUSE_IMU__LEFT_FOREARM__URI=imu+serial:///dev/ttyACM3``),
3. the TOML file,
4. the defaults declared on the dataclasses below.

Environment and command-line values are strings and are converted to the key's type (booleans
accept ``1/0 true/false yes/no on/off``). Every bad input raises :class:`ConfigError` whose message
names the key, where the value came from and the accepted values; all problems of a file are
reported at once, not one per run.

Sections::

    [device]           name
    [imu.<segment>]    uri                  segment in edge.types.SEGMENTS
    [camera]           uri fps width height deinterlace
    [recorder]         dir segment_max_mb segment_max_s keep_free_mb max_total_mb video jpeg_quality
    [fusion]           enabled tracker cpu_budget_pct background_solve_frames
                       learn_after_calibration appearance_threshold position_threshold
                       distance_threshold init_file camera_file
    [subject]          shoulder_width_m upper_arm_m forearm_m torso_m
    [service]          watchdog_s status_socket reorder_window_ms

The public API that other commands rely on (``kinefuse doctor`` among them)::

    cfg = load_config(path)          # -> Config, raises ConfigError
    cfg.imu["left_forearm"].uri      # str, a driver URI (drivers.registry)
    cfg.camera.uri                   # str; cfg.camera is None when no camera is configured
"""

from __future__ import annotations

import dataclasses
import math
import os
import tomllib
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from edge.fusion.gating import GateParams
from edge.types import SEGMENTS, SubjectMeasurements

_GATE = GateParams()

ENV_PREFIX = "KINEFUSE_"
ENV_SEPARATOR = "__"

#: Trackers named by the paper (Sec. I: IVT, MILTrack, LSST; LSST is the one it builds on).
TRACKERS: tuple[str, ...] = ("lsst", "ivt", "mil")
#: Ways to turn a 576i PAL frame into images: keep the woven frame, split it into two fields
#: (bob, 50 images/s at half height, line-doubled) or average the two fields (blend).
DEINTERLACE: tuple[str, ...] = ("none", "bob", "blend")


class ConfigError(Exception):
    """A configuration problem. ``errors`` holds one line per problem (key, value, accepted)."""

    def __init__(self, errors: list[str] | tuple[str, ...], source: str | None = None) -> None:
        self.errors: tuple[str, ...] = tuple(errors)
        self.source = source
        head = f"invalid configuration{f' in {source}' if source else ''}"
        if len(self.errors) == 1:
            super().__init__(f"{head}: {self.errors[0]}")
        else:
            super().__init__(head + ":\n  " + "\n  ".join(self.errors))


def _spec(default: Any, doc: str, **limits: Any) -> Any:
    """A dataclass field with its documentation and validation limits kept beside it.

    ``limits``: ``min``/``max`` (inclusive), ``gt`` (exclusive minimum), ``choices``.
    """
    return field(default=default, metadata={"doc": doc, **limits})


# --- the sections -------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class DeviceConfig:
    name: str = _spec("kinefuse", "board name, written into every log's metadata")


@dataclass(frozen=True, slots=True)
class ImuConfig:
    uri: str = _spec("", "IMU driver URI, e.g. imu+serial:///dev/ttyACM0?baud=921600")


@dataclass(frozen=True, slots=True)
class CameraConfig:
    uri: str = _spec("", "camera driver URI, e.g. cam+v4l2:///dev/video0")
    fps: float = _spec(25.0, "frame rate in frames/s (PAL: 25)", gt=0.0, max=240.0)
    width: int = _spec(720, "image width in px", min=16, max=8192)
    height: int = _spec(576, "image height in px", min=16, max=8192)
    deinterlace: str = _spec("none", "deinterlacing of interlaced sources", choices=DEINTERLACE)
    # Without a checkerboard calibration the camera is self-calibrated from the first seconds of
    # the subject moving, which pins the focal length poorly (edge/fusion/README.md, session 11:
    # 2-12 m from the subject against the rig's 3-4.5 m); the lens's horizontal field of view,
    # printed on its datasheet, is a soft prior on it (log-normal, sd a factor 1.4). 0 (the
    # default): unknown, no prior (a wrong one biases the camera). Not used with known intrinsics.
    hfov_deg: float = _spec(
        0.0, "the lens's horizontal field of view, deg, from its datasheet: a soft prior for the "
        "self-calibration; 0: unknown (none)", min=0.0, max=120.0)


@dataclass(frozen=True, slots=True)
class RecorderConfig:
    dir: Path = _spec(Path("/var/lib/kinefuse/logs"), "folder for MCAP logs")
    segment_max_mb: float = _spec(512.0, "rotate a log segment after this many MB", gt=0.0)
    segment_max_s: float = _spec(600.0, "rotate a log segment after this many seconds", gt=0.0)
    keep_free_mb: float = _spec(
        1024.0, "stop writing video / delete oldest to keep MB free", min=0.0)
    max_total_mb: float = _spec(
        0.0, "delete the oldest logs above this total (0: no limit)", min=0.0)
    video: bool = _spec(True, "record camera frames (JPEG) as well as IMU and poses")
    jpeg_quality: int = _spec(85, "JPEG quality of recorded frames", min=1, max=100)


@dataclass(frozen=True, slots=True)
class FusionConfig:
    enabled: bool = _spec(True, "run the fusion live (kinefuse record turns it off)")
    tracker: str = _spec("lsst", "adaptive-appearance tracker", choices=TRACKERS)
    cpu_budget_pct: float = _spec(
        40.0, "max share of one core the per-frame fusion may take (duty cycle); 0: no cap; "
        "frames beyond it are recorded but not fused", min=0.0, max=100.0)
    # The first camera solve takes 1-4 s here and several times that on a small board; in the
    # fusion thread nothing would be published meanwhile (the recorder logs the silence). It
    # runs beside the loop instead and is taken when ready, at the latest this many frames after
    # it started (the calibration guide goes on; edge.pipeline.PipelineParams.solve_lag_frames).
    background_solve_frames: int = _spec(
        250, "the first camera solve runs beside the fusion and is taken when ready, waited for "
        "at most this many frames after it started (0: in the fusion thread, which then "
        "publishes nothing while it solves)", min=0)
    # Once the camera is calibrated the trackers' appearance learns from one accepted answer in
    # this many (edge.pipeline.PipelineParams.learn_after_calibration; measured in
    # edge/fusion/README.md): learning at every one let the templates drift with the answers
    # the gate lets through (those moving like the IMU prediction): 22.2 against 19.4 px over
    # forty simulated runs.
    # The default is PipelineParams' (a test holds them equal; this module stays light).
    learn_after_calibration: int = _spec(
        10, "once the camera is calibrated, the trackers' appearance learns "
        "from one accepted answer in this many (1: every one, the paper's; 0: none, the "
        "templates stay as they are once calibrated: the first frame's after a start from given "
        "boxes, else those learnt while calibrating)", min=0)
    # the hands measured by their skin colour (edge.vision.skin; PipelineParams.skin, on by
    # default): off for subjects it does not suit (edge/fusion/README.md: on the rig's
    # punch_walking with a lighter or darker skin than its default the fused joints were worse
    # with it)
    skin_hands: bool = _spec(
        True, "measure the hands by their skin colour (the skin blob at each predicted hand) "
        "instead of their trackers' answers; gloves, sleeves over the hands and grey cameras "
        "switch it off by themselves")
    # the elbows measured across their forearm's silhouette line (edge.fusion.arm_silhouette;
    # PipelineParams.arm_lines, on by default since session 15): off for clothing whose sleeves
    # are the room's colour, or to compare
    arm_lines: bool = _spec(
        True, "measure each elbow across the centre line of its forearm where the forearm is "
        "seen against the room (its edges on the subject's colours) instead of its tracker's "
        "answer")
    # The paper (Sec. II-C) gives the three gate conditions but not their values. The defaults
    # are the gate's own (edge.fusion.gating.GateParams, chosen on the training scenario), so
    # there is one source of truth; the pixel conditions are fractions of the subject's projected
    # shoulder width, because a fixed pixel threshold is only right for one camera distance.
    appearance_threshold: float = _spec(
        _GATE.appearance_threshold,
        "max chi-squared histogram change (paper Eq. 2) to keep a template", gt=0.0)
    position_threshold: float = _spec(
        _GATE.position_threshold,
        "max |tracked - IMU-predicted position change|, in projected shoulder widths", gt=0.0)
    distance_threshold: float = _spec(
        _GATE.distance_threshold,
        "max mean change of connected-part distances, in projected shoulder widths", gt=0.0)
    # The paper starts its trackers from given first-frame positions. This file gives them (and
    # optionally the sensor-to-segment mounting): an .npz with ``joints_2d`` (F, 6, 2) px in
    # JOINTS order per camera frame index and ``mount_quat`` (5, 4), the format of the simulated
    # rig's truth file. Without it the fusion publishes the IMU-only pose.
    init_file: Path | None = _spec(
        None, "first-frame joints (+ mounting) .npz for the trackers' start; empty: none")
    # A ceiling camera does not move: once a session has calibrated it (DLT or PnP), the
    # service keeps it here (JSON, edge.service.camera_store) and starts the trackers of later
    # sessions automatically from the projected IMU pose (edge.fusion.autostart).
    camera_file: Path | None = _spec(
        None, "calibrated camera kept between sessions (JSON); empty: camera.json in systemd's "
        "StateDirectory ($STATE_DIRECTORY) when set, else none")


@dataclass(frozen=True, slots=True)
class SubjectConfig:
    shoulder_width_m: float = _spec(0.38, "shoulder to shoulder, m", gt=0.05, max=1.0)
    upper_arm_m: float = _spec(0.30, "shoulder to elbow, m", gt=0.05, max=1.0)
    forearm_m: float = _spec(0.27, "elbow to hand, m", gt=0.05, max=1.0)
    torso_m: float = _spec(0.50, "spine base to neck, m", gt=0.05, max=1.5)

    def measurements(self) -> SubjectMeasurements:
        return SubjectMeasurements(
            shoulder_width_m=self.shoulder_width_m,
            upper_arm_m=self.upper_arm_m,
            forearm_m=self.forearm_m,
            torso_m=self.torso_m,
        )


@dataclass(frozen=True, slots=True)
class ServiceConfig:
    watchdog_s: float = _spec(
        10.0, "systemd watchdog period, s (match WatchdogSec= in the unit)", gt=0.0)
    status_socket: Path = _spec(
        Path("/run/kinefuse/status.sock"), "UNIX socket answering kinefuse status")
    reorder_window_ms: float = _spec(
        100.0, "how long the bus holds samples to put them in time order, ms", min=0.0, max=5000.0)


SECTIONS: dict[str, type] = {
    "device": DeviceConfig,
    "camera": CameraConfig,
    "recorder": RecorderConfig,
    "fusion": FusionConfig,
    "subject": SubjectConfig,
    "service": ServiceConfig,
}


@dataclass(frozen=True)
class Config:
    """The resolved configuration. ``imu`` maps segment -> ImuConfig (only configured segments);
    ``camera`` is None when no camera is configured. ``origins`` maps each dotted key to where
    its value came from (``default``, ``file``, ``env KINEFUSE_...``, ``cli``)."""

    device: DeviceConfig = field(default_factory=DeviceConfig)
    imu: Mapping[str, ImuConfig] = field(default_factory=lambda: types.MappingProxyType({}))
    camera: CameraConfig | None = None
    recorder: RecorderConfig = field(default_factory=RecorderConfig)
    fusion: FusionConfig = field(default_factory=FusionConfig)
    subject: SubjectConfig = field(default_factory=SubjectConfig)
    service: ServiceConfig = field(default_factory=ServiceConfig)
    source: Path | None = field(default=None, compare=False)
    origins: Mapping[str, str] = field(
        default_factory=lambda: types.MappingProxyType({}), compare=False, repr=False)

    def device_uris(self) -> dict[str, str]:
        """Source name -> URI for every configured device (segments, then ``camera``)."""
        out = {seg: self.imu[seg].uri for seg in SEGMENTS if seg in self.imu}
        if self.camera is not None:
            out["camera"] = self.camera.uri
        return out

    def replace(self, **changes: Any) -> Config:
        return dataclasses.replace(self, **changes)


# --- parsing ------------------------------------------------------------------------------------
_Layer = dict[str, tuple[Any, str]]  # dotted key -> (value, origin)


def _flatten(data: Mapping[str, Any], origin: str, errors: list[str]) -> _Layer:
    """TOML tables -> dotted keys. Unknown sections/keys/segments are reported in ``errors``."""
    out: _Layer = {}
    for section, body in data.items():
        if section == "imu":
            if not isinstance(body, Mapping):
                errors.append(f"imu: must be a table of [imu.<segment>] ({origin})")
                continue
            for seg, sub in body.items():
                if seg not in SEGMENTS:
                    errors.append(f"imu.{seg}: unknown segment ({origin}); accepted: "
                                  + ", ".join(SEGMENTS))
                    continue
                if not isinstance(sub, Mapping):
                    errors.append(f"imu.{seg}: must be a table with a uri ({origin})")
                    continue
                for key, value in sub.items():
                    _add(out, f"imu.{seg}", ImuConfig, key, value, origin, errors)
            continue
        cls = SECTIONS.get(section)
        if cls is None:
            errors.append(f"{section}: unknown section ({origin}); accepted: "
                          + ", ".join(["imu.<segment>", *SECTIONS]))
            continue
        if not isinstance(body, Mapping):
            errors.append(f"{section}: must be a table [{section}] ({origin})")
            continue
        for key, value in body.items():
            _add(out, section, cls, key, value, origin, errors)
    return out


def _add(out: _Layer, prefix: str, cls: type, key: str, value: Any, origin: str,
         errors: list[str]) -> None:
    names = [f.name for f in dataclasses.fields(cls)]
    if key not in names:
        errors.append(f"{prefix}.{key}: unknown key ({origin}); accepted keys: {', '.join(names)}")
        return
    out[f"{prefix}.{key}"] = (value, origin)


def env_layer(env: Mapping[str, str], errors: list[str]) -> _Layer:
    """``KINEFUSE_SECTION__KEY`` variables -> dotted keys. Variables without ``__`` are not
    configuration (``KINEFUSE_SHARED_DATA`` and the like) and are left alone."""
    nested: dict[str, Any] = {}
    origins: dict[str, str] = {}
    for name, value in sorted(env.items()):
        if not name.startswith(ENV_PREFIX) or ENV_SEPARATOR not in name:
            continue
        parts = [p.lower() for p in name[len(ENV_PREFIX):].split(ENV_SEPARATOR)]
        want = 3 if parts[0] == "imu" else 2
        if len(parts) != want or not all(parts):
            form = ("KINEFUSE_IMU__<SEGMENT>__URI" if parts[0] == "imu"
                    else "KINEFUSE_<SECTION>__<KEY>")
            errors.append(f"{name}: not a configuration variable; expected {form}")
            continue
        node = nested
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = value
        origins[".".join(parts)] = f"env {name}"
    flat = _flatten(nested, "environment", errors)
    return {k: (v, origins.get(k, "environment")) for k, (v, _) in flat.items()}


def cli_layer(overrides: Mapping[str, Any], errors: list[str]) -> _Layer:
    """Dotted keys from the command line (``--set recorder.dir=/x`` or specific flags)."""
    nested: dict[str, Any] = {}
    for key, value in overrides.items():
        parts = key.split(".")
        node = nested
        for p in parts[:-1]:
            nxt = node.setdefault(p, {})
            if not isinstance(nxt, dict):
                errors.append(f"{key}: conflicts with another command-line setting")
                break
            node = nxt
        else:
            node[parts[-1]] = value
    return {k: (v, "cli") for k, (v, _) in _flatten(nested, "command line", errors).items()}


def parse_toml(text: str, source: str = "<string>") -> dict[str, Any]:
    """TOML text -> dict; raises ConfigError naming the file and tomllib's line/column."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError([f"not valid TOML: {exc}"], source) from exc


_TRUE = {"1", "true", "yes", "on"}
_FALSE = {"0", "false", "no", "off"}


def _convert(key: str, raw: Any, typ: Any, origin: str, meta: Mapping[str, Any],
             base: Path | None) -> Any:
    """Convert and check one value; raises ValueError with the message for ConfigError."""
    from_text = isinstance(raw, str) and origin != "file"
    where = f"({origin})"
    if typ == (Path | None):
        # an optional path: "" (or "none" from the environment) means not set
        if isinstance(raw, str) and (raw == "" or (from_text and raw.lower() == "none")):
            return None
        typ = Path
    if typ is bool:
        if isinstance(raw, bool):
            return raw
        if from_text and raw.strip().lower() in _TRUE | _FALSE:
            return raw.strip().lower() in _TRUE
        raise ValueError(f"{key}: {raw!r} is not a boolean {where}; accepted: true, false")
    if typ is int:
        if isinstance(raw, bool):
            raise ValueError(f"{key}: {raw!r} is not an integer {where}")
        if from_text:
            try:
                raw = int(raw.strip())
            except ValueError:
                raise ValueError(f"{key}: {raw!r} is not an integer {where}") from None
        if not isinstance(raw, int):
            raise ValueError(f"{key}: {raw!r} is not an integer {where}")
        value: Any = raw
    elif typ is float:
        if isinstance(raw, bool):
            raise ValueError(f"{key}: {raw!r} is not a number {where}")
        if from_text:
            try:
                raw = float(raw.strip())
            except ValueError:
                raise ValueError(f"{key}: {raw!r} is not a number {where}") from None
        if not isinstance(raw, (int, float)) or not math.isfinite(raw):
            raise ValueError(f"{key}: {raw!r} is not a finite number {where}")
        value = float(raw)
    elif typ is str:
        if not isinstance(raw, str):
            raise ValueError(f"{key}: {raw!r} is not a string {where}")
        value = raw
    elif typ is Path:
        if not isinstance(raw, (str, Path)) or not str(raw):
            raise ValueError(f"{key}: {raw!r} is not a path {where}")
        p = Path(raw).expanduser()
        # Paths in a file are relative to that file, so a config and its log folder travel together.
        if origin == "file" and base is not None and not p.is_absolute():
            p = base / p
        value = p
    else:  # pragma: no cover - a new field type without a converter is a programming error
        raise TypeError(f"no converter for {typ!r}")
    choices = meta.get("choices")
    if choices is not None and value not in choices:
        raise ValueError(
            f"{key}: {value!r} is not accepted {where}; accepted: {', '.join(choices)}")
    lo, hi, gt = meta.get("min"), meta.get("max"), meta.get("gt")
    too_low = (lo is not None and value < lo) or (gt is not None and value <= gt)
    if too_low or (hi is not None and value > hi):
        lo_txt = f"> {gt}" if gt is not None else f">= {lo}" if lo is not None else ""
        rng = " and ".join(s for s in (lo_txt, f"<= {hi}" if hi is not None else "") if s)
        raise ValueError(f"{key}: {value!r} is out of range {where}; accepted: {rng}")
    return value


def _build(cls: type, prefix: str, merged: _Layer, base: Path | None, errors: list[str],
           origins: dict[str, str]) -> Any:
    hints = typing.get_type_hints(cls)
    kwargs: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        key = f"{prefix}.{f.name}"
        if key not in merged:
            origins[key] = "default"
            continue
        raw, origin = merged[key]
        try:
            kwargs[f.name] = _convert(key, raw, hints[f.name], origin, f.metadata, base)
            origins[key] = origin
        except ValueError as exc:
            errors.append(str(exc))
    return cls(**kwargs)


def _check_uri(key: str, uri: str, kind: str, origin: str, errors: list[str]) -> None:
    from drivers.registry import known_schemes, scheme_of

    known = known_schemes()[kind]
    if not uri:
        errors.append(f"{key}: missing ({origin}); a {kind} driver URI with a scheme among: "
                      + ", ".join(known))
    elif scheme_of(uri) not in known:
        errors.append(f"{key}: unknown scheme {scheme_of(uri)!r} in {uri!r} ({origin}); "
                      "accepted: " + ", ".join(known))


def resolve(file_data: Mapping[str, Any] | None = None, env: Mapping[str, str] | None = None,
            overrides: Mapping[str, Any] | None = None, *, source: Path | None = None) -> Config:
    """THE precedence rule: defaults < file < environment < command line. Raises ConfigError."""
    errors: list[str] = []
    merged: _Layer = {}
    merged.update(_flatten(file_data or {}, "file", errors))
    merged.update(env_layer(env if env is not None else {}, errors))
    merged.update(cli_layer(overrides or {}, errors))
    base = source.parent if source is not None else None
    origins: dict[str, str] = {}

    sections = {name: _build(cls, name, merged, base, errors, origins)
                for name, cls in SECTIONS.items()}
    imu: dict[str, ImuConfig] = {}
    for seg in SEGMENTS:
        key = f"imu.{seg}.uri"
        if key in merged:
            cfg = _build(ImuConfig, f"imu.{seg}", merged, base, errors, origins)
            _check_uri(key, cfg.uri, "imu", origins.get(key, "file"), errors)
            imu[seg] = cfg
    camera: CameraConfig | None = None
    if any(k.startswith("camera.") for k in merged):
        camera = sections.pop("camera")
        _check_uri("camera.uri", camera.uri, "camera", origins.get("camera.uri", "default"),
                   errors)
        if 0.0 < camera.hfov_deg < 30.0:
            errors.append(f"camera.hfov_deg = {camera.hfov_deg:g} "
                          f"({origins.get('camera.hfov_deg', 'file')}): the lens's horizontal "
                          "field of view must be 30-120 deg (the self-calibration's bounds), "
                          "or 0 for no prior")
    else:
        sections.pop("camera")
        for k in [k for k in origins if k.startswith("camera.")]:
            del origins[k]

    if not imu and camera is None:
        errors.append("no devices configured; add [imu.<segment>] uri = ... (segments: "
                      + ", ".join(SEGMENTS) + ") and/or [camera] uri = ...")
    fusion: FusionConfig = sections["fusion"]
    if fusion.enabled and not errors:
        missing = [s for s in SEGMENTS if s not in imu]
        if missing or camera is None:
            need = [f"imu.{s}" for s in missing] + ([] if camera else ["camera"])
            errors.append("fusion.enabled = true needs every segment and the camera; missing: "
                          + ", ".join(need) + " (set fusion.enabled = false to record only)")
    if errors:
        raise ConfigError(errors, str(source) if source else None)
    return Config(imu=types.MappingProxyType(imu), camera=camera, source=source,
                  origins=types.MappingProxyType(origins), **sections)


def load_config(path: str | os.PathLike[str] | None = None, *, env: Mapping[str, str] | None = None,
                overrides: Mapping[str, Any] | None = None) -> Config:
    """Read the TOML file at ``path`` (None: defaults only) and resolve it with the environment
    (``os.environ`` unless ``env`` is given) and command-line ``overrides`` (dotted keys).

    Raises ConfigError (unreadable file, bad TOML, unknown key, bad value, no device).
    """
    data: dict[str, Any] = {}
    source: Path | None = None
    if path is not None:
        source = Path(path)
        try:
            text = source.read_text(encoding="utf-8")
        except FileNotFoundError:
            raise ConfigError([f"file not found: {source}"], str(source)) from None
        except (OSError, UnicodeDecodeError) as exc:
            raise ConfigError([f"cannot read {source}: {exc}"], str(source)) from exc
        data = parse_toml(text, str(source))
    return resolve(data, os.environ if env is None else env, overrides, source=source)


def parse_set(items: list[str]) -> dict[str, str]:
    """``["recorder.dir=/x", ...]`` (``--set`` arguments) -> overrides; raises ConfigError."""
    out: dict[str, str] = {}
    bad = [s for s in items if "=" not in s or not s.partition("=")[0].strip()]
    if bad:
        raise ConfigError([f"--set {s!r}: expected KEY=VALUE, e.g. recorder.dir=/mnt/logs"
                           for s in bad])
    for s in items:
        key, _, value = s.partition("=")
        out[key.strip()] = value
    return out


# --- output -------------------------------------------------------------------------------------
def _toml_value(v: Any) -> str:
    if v is None:
        return '""'
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    s = str(v).replace("\\", "\\\\").replace('"', '\\"')
    return f'"{s}"'


def to_toml(cfg: Config, *, with_origins: bool = False) -> str:
    """The resolved configuration as TOML (which :func:`load_config` reads back to the same
    Config); with ``with_origins`` each value not from the defaults carries a comment saying
    where it came from."""
    lines: list[str] = []

    def section(header: str, prefix: str, obj: Any) -> None:
        lines.append(f"[{header}]")
        for f in dataclasses.fields(obj):
            text = f"{f.name} = {_toml_value(getattr(obj, f.name))}"
            origin = cfg.origins.get(f"{prefix}.{f.name}", "default")
            if with_origins and origin != "default":
                text += f"  # {origin}"
            lines.append(text)
        lines.append("")

    section("device", "device", cfg.device)
    for seg in SEGMENTS:
        if seg in cfg.imu:
            section(f"imu.{seg}", f"imu.{seg}", cfg.imu[seg])
    if cfg.camera is not None:
        section("camera", "camera", cfg.camera)
    for name in ("recorder", "fusion", "subject", "service"):
        section(name, name, getattr(cfg, name))
    return "\n".join(lines)
