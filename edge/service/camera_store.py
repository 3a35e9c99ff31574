"""The calibrated camera kept between sessions, and the service's automatic start from it.

A clinic's ceiling camera does not move. Once a session has calibrated it (the pipeline's
self-calibrated DLT, or PnP with known intrinsics), the service writes it to ``fusion.camera_file``
(default: ``camera.json`` in systemd's StateDirectory, ``$STATE_DIRECTORY``; none outside
systemd unless configured) and later sessions start their trackers from it automatically
(:mod:`edge.fusion.autostart`) instead of publishing the IMU-only pose.

The file (JSON, one object, written atomically: temporary file, fsync, rename)::

    {"format": "kinefuse-camera", "version": 1,
     "P": [[...4], [...4], [...4]],          3x4, world metres -> pixels (paper Eq. 1)
     "K": 3x3 or null, "dist": [k1, k2, p1, p2(, k3)] or null, "R": 3x3 or null, "t": [3] or null,
     "image_size": [width, height],          px: the frames it was calibrated on
     "rms_px": float, "n_points": int, "method": "pinhole" | "dlt" | "pnp" | ...,
     "created_utc": "2026-12-14T21:00:00Z", "camera_uri": "cam+v4l2:///dev/video0",
     "world": "ENU, z up, m; origin at the root of the first calibration frame",
     "root_z_m": 0.0,                        the calibration root's height in that world
     "calibration": {...}}                   the pipeline's calibration_info (frames, spread...)

A file that is corrupt, of another format version, made on frames of another size or for
another camera URI is refused (:class:`CameraStoreError`, a message naming the file and what is
wrong); the service then logs it and behaves as without a file. Nothing here ever stops the
recording.
"""

from __future__ import annotations

import json
import logging
import math
import os
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from edge.camera_model import CameraModel
from edge.types import DriverEvent, EventKind

F64 = NDArray[np.float64]
FORMAT = "kinefuse-camera"
VERSION = 1
WORLD = "ENU, z up, m; origin at the root of the first calibration frame"
DEFAULT_NAME = "camera.json"

log = logging.getLogger("kinefuse.fusion")


class CameraStoreError(ValueError):
    """A camera file that cannot be used (unreadable, corrupt, another image size or camera)."""


@dataclass(frozen=True)
class StoredCamera:
    """A calibrated camera and what it is valid for. ``image_size`` (width, height) px;
    ``root_z_m``: height of the calibration root in the camera's world (0 when self-calibrated:
    the world origin is that root)."""

    camera: CameraModel
    image_size: tuple[int, int]
    root_z_m: float = 0.0
    camera_uri: str = ""
    created_utc: str = ""
    world: str = WORLD
    calibration: dict[str, Any] = field(default_factory=dict)


def default_path(configured: Path | None, environ: dict[str, str] | None = None) -> Path | None:
    """``fusion.camera_file`` when set, else ``$STATE_DIRECTORY/camera.json`` (systemd sets the
    variable for ``StateDirectory=``; the first entry when it lists several), else None."""
    if configured is not None:
        return configured
    env = os.environ if environ is None else environ
    state = env.get("STATE_DIRECTORY", "")
    if not state:
        return None
    return Path(state.split(":")[0]) / DEFAULT_NAME


def _arr(v: F64 | None) -> Any:
    return None if v is None else np.asarray(v, dtype=np.float64).tolist()


def to_json(stored: StoredCamera) -> str:
    """The file's text for ``stored``."""
    c = stored.camera
    doc = {"format": FORMAT, "version": VERSION, "P": _arr(c.P), "K": _arr(c.K),
           "dist": _arr(c.dist), "R": _arr(c.R), "t": _arr(c.t),
           "image_size": [int(stored.image_size[0]), int(stored.image_size[1])],
           "rms_px": None if not math.isfinite(c.rms_px) else float(c.rms_px),
           "n_points": int(c.n_points), "method": str(c.method),
           "created_utc": stored.created_utc, "camera_uri": stored.camera_uri,
           "world": stored.world, "root_z_m": float(stored.root_z_m),
           "calibration": _jsonable(stored.calibration)}
    return json.dumps(doc, indent=1, allow_nan=False)


def _jsonable(v: Any) -> Any:
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, np.ndarray):
        return _jsonable(v.tolist())
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        f = float(v)
        return f if math.isfinite(f) else None
    if v is None or isinstance(v, (bool, int, str)):
        return v
    return str(v)


def _matrix(doc: dict[str, Any], key: str, shape: tuple[int, ...], src: str,
            optional: bool = True) -> F64 | None:
    v = doc.get(key)
    if v is None:
        if optional:
            return None
        raise CameraStoreError(f"{src}: {key!r} is missing")
    try:
        a = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise CameraStoreError(f"{src}: {key!r} is not a numeric array ({exc})") from exc
    if shape and a.shape != shape:
        raise CameraStoreError(f"{src}: {key!r} has shape {a.shape}, expected {shape}")
    if not np.all(np.isfinite(a)):
        raise CameraStoreError(f"{src}: {key!r} has non-finite values")
    return a


def from_json(text: str, source: str = "camera file") -> StoredCamera:
    """Parse and validate a camera file's text. Raises CameraStoreError naming ``source``."""
    try:
        doc = json.loads(text)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CameraStoreError(f"{source}: not valid JSON ({exc}); delete it to recalibrate") \
            from exc
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise CameraStoreError(f"{source}: not a kinefuse camera file (no \"format\": "
                               f"\"{FORMAT}\")")
    if doc.get("version") != VERSION:
        raise CameraStoreError(f"{source}: format version {doc.get('version')!r}, this "
                               f"kinefuse reads version {VERSION}; delete it to recalibrate")
    P = _matrix(doc, "P", (3, 4), source, optional=False)
    assert P is not None
    if abs(np.linalg.det(P[:, :3])) < 1e-12 * max(1.0, float(np.abs(P).max()) ** 3):
        raise CameraStoreError(f"{source}: P's left 3x3 is singular (not a camera)")
    K = _matrix(doc, "K", (3, 3), source)
    R = _matrix(doc, "R", (3, 3), source)
    t = _matrix(doc, "t", (3,), source)
    dist = _matrix(doc, "dist", (), source)
    if dist is not None and (dist.ndim != 1 or dist.size not in (4, 5, 8)):
        raise CameraStoreError(f"{source}: 'dist' must hold 4, 5 or 8 coefficients, got "
                               f"shape {dist.shape}")
    size = doc.get("image_size")
    if (not isinstance(size, list) or len(size) != 2
            or not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in size)):
        raise CameraStoreError(f"{source}: 'image_size' must be [width, height] in px, got "
                               f"{size!r}")
    rms = doc.get("rms_px")
    root_z = doc.get("root_z_m", 0.0)
    if not isinstance(root_z, (int, float)) or isinstance(root_z, bool) \
            or not math.isfinite(root_z):
        raise CameraStoreError(f"{source}: 'root_z_m' must be a number, got {root_z!r}")
    cam = CameraModel(P=P, rms_px=float(rms) if isinstance(rms, (int, float)) else float("nan"),
                      n_points=int(doc.get("n_points") or 0), method=str(doc.get("method", "?")),
                      K=K, dist=dist, R=R, t=t)
    calib = doc.get("calibration")
    return StoredCamera(cam, (int(size[0]), int(size[1])), float(root_z),
                        str(doc.get("camera_uri", "")), str(doc.get("created_utc", "")),
                        str(doc.get("world", WORLD)), calib if isinstance(calib, dict) else {})


def load_camera(path: Path, image_size: tuple[int, int] | None = None,
                camera_uri: str | None = None) -> StoredCamera:
    """Read ``path`` and check it suits frames of ``image_size`` (width, height) from
    ``camera_uri`` (either None: not checked). Raises CameraStoreError (also when the file is
    missing or unreadable)."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError as exc:
        raise CameraStoreError(f"{path}: no saved camera yet") from exc
    except (OSError, UnicodeDecodeError) as exc:
        raise CameraStoreError(f"{path}: cannot read the camera file: {exc}") from exc
    stored = from_json(text, str(path))
    check_compatible(stored, image_size, camera_uri, str(path))
    return stored


def check_compatible(stored: StoredCamera, image_size: tuple[int, int] | None,
                     camera_uri: str | None, source: str = "camera file") -> None:
    """Raise CameraStoreError when ``stored`` was made on frames of another size or another
    camera URI (a changed capture dongle or camera needs a new calibration)."""
    if image_size is not None and tuple(int(v) for v in image_size) != stored.image_size:
        w, h = stored.image_size
        raise CameraStoreError(
            f"{source}: calibrated on {w}x{h} frames, this camera delivers "
            f"{image_size[0]}x{image_size[1]}; not used (delete the file to recalibrate)")
    if camera_uri and stored.camera_uri and camera_uri != stored.camera_uri:
        raise CameraStoreError(
            f"{source}: calibrated for camera {stored.camera_uri!r}, this session's camera is "
            f"{camera_uri!r}; not used (delete the file to recalibrate)")


def save_camera(path: Path, stored: StoredCamera) -> None:
    """Write ``stored`` to ``path`` atomically (the old file stays whole until the rename).
    Raises CameraStoreError when the folder cannot be written."""
    path = Path(path)
    text = to_json(stored)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=".camera-", suffix=".tmp", dir=path.parent)
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as f:
                f.write(text)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        except BaseException:
            try:
                os.unlink(tmp)
            except OSError:
                pass
            raise
    except OSError as exc:
        raise CameraStoreError(f"{path}: cannot save the camera: {exc}") from exc


def utc_now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


class CameraSession:
    """The live engine's camera between sessions (one per :class:`LiveFusion`; fusion thread).

    ``offer(pipeline, frame, q)`` before the trackers start: checks the saved camera against the
    first frame's size (refused: logged, and the engine goes on as without a file), feeds the
    pipeline's background model, runs :class:`edge.fusion.autostart.AutoStarter` and returns the
    root to start from once it is confirmed (the pipeline's camera is then set). ``after(pipeline)``
    after each fused frame: saves a camera the pipeline calibrated itself, once. Every decision
    is logged (``kinefuse.fusion``) and queued in :attr:`events` (``fusion`` INFO/ERROR events for
    /events: :meth:`drain_events`); :attr:`status` is the latest state for diagnostics.
    """

    def __init__(self, path: Path | None, skeleton: Any, camera_uri: str = "",
                 params: Any = None, load: bool = True,
                 clock: Any = time.monotonic_ns) -> None:
        self.path = path
        self.skeleton = skeleton
        self.camera_uri = camera_uri
        self.params = params
        self.stored: StoredCamera | None = None
        self.starter: Any = None
        self.events: list[DriverEvent] = []
        self.status: dict[str, Any] = {"state": "no camera file" if path is None else "idle"}
        self._clock = clock
        self._checked = False
        self._saved = False
        self._known_at_start = False
        self._last_reason_ns = 0
        self.started_from: dict[str, Any] | None = None
        if path is not None and load:
            try:
                text = Path(path).read_text(encoding="utf-8")
                self.stored = from_json(text, str(path))
                check_compatible(self.stored, None, camera_uri, str(path))
            except FileNotFoundError:
                self.stored = None
                self.status = {"state": "no saved camera yet", "path": str(path)}
            except (OSError, UnicodeDecodeError, CameraStoreError) as exc:
                self.stored = None
                self._event(EventKind.ERROR, f"saved camera refused: {exc}",
                            {"path": str(path)}, level=logging.WARNING)
                self.status = {"state": "refused", "reason": str(exc)}
            else:
                self.status = {"state": "loaded", "path": str(path),
                               "method": self.stored.camera.method,
                               "created_utc": self.stored.created_utc}
                log.info("saved camera loaded from %s (%s, %s, rms %.1f px)", path,
                         self.stored.camera.method, self.stored.created_utc,
                         self.stored.camera.rms_px)

    @property
    def camera(self) -> CameraModel | None:
        return None if self.stored is None else self.stored.camera

    def _event(self, kind: EventKind, message: str, data: dict[str, Any],
               level: int = logging.INFO) -> None:
        log.log(level, "%s", message)
        self.events.append(DriverEvent("fusion", kind, int(self._clock()), message,
                                       _jsonable(data)))

    def drain_events(self) -> list[DriverEvent]:
        out, self.events = self.events, []
        return out

    def offer(self, pipeline: Any, frame: Any, q: F64) -> Any:
        """One frame before the start: the confirmed :class:`edge.fusion.autostart.RootSearch`
        to start from (``root``, ``e0``), or None (not yet / no camera). Never raises for bad
        input from the camera file or the frame."""
        from edge.fusion.autostart import AutoStarter, AutoStartParams

        if self.stored is None:
            return None
        image = frame.image
        if not self._checked:
            self._checked = True
            size = (int(image.shape[1]), int(image.shape[0]))
            try:
                check_compatible(self.stored, size, None, str(self.path))
            except CameraStoreError as exc:
                self._event(EventKind.ERROR, f"saved camera refused: {exc}",
                            {"path": str(self.path)}, level=logging.WARNING)
                self.status = {"state": "refused", "reason": str(exc)}
                self.stored = None
                return None
            self.starter = AutoStarter(self.stored.camera, self.skeleton, self.stored.root_z_m,
                                       self.params or AutoStartParams())
            self.status = {"state": "searching", "frames": 0}
        mask = pipeline.learn_background(image)
        found = self.starter.offer(mask, q)
        last = self.starter.last
        if found is None:
            if last is not None:
                self.status = {"state": "searching", "frames": self.starter.frames,
                               "tries": self.starter.tries, **last.as_dict()}
                now = int(self._clock())
                if now - self._last_reason_ns >= 5_000_000_000:  # at most one line per 5 s
                    self._last_reason_ns = now
                    why = last.reason or "waiting for a second try to confirm"
                    self._event(EventKind.INFO,
                                f"automatic start not yet (frame {frame.seq}): {why}",
                                {"seq": frame.seq, **last.as_dict()})
            return None
        assert found.root is not None
        pipeline.camera = self.stored.camera
        self._known_at_start = True
        self.started_from = {"seq": frame.seq, "frames": self.starter.frames,
                             "tries": self.starter.tries, **found.as_dict()}
        self.status = {"state": "started", **self.started_from}
        r = found.root
        heading = ("" if found.heading_rad is None else ", heading offsets " + "/".join(
            f"{np.degrees(h):.0f}" for h in found.heading_rad) + " deg")
        self._event(EventKind.INFO,
                    f"trackers started automatically at frame {frame.seq} from the saved camera: "
                    f"root ({r[0]:.2f}, {r[1]:.2f}, {r[2]:.2f}) m{heading}, IoU "
                    f"{found.score:.2f} (next distinct placement {found.runner_up:.2f}), after "
                    f"{self.starter.frames} frames", self.started_from)
        return found

    def after(self, pipeline: Any, frame: Any) -> None:
        """After a frame: save the camera the pipeline calibrated itself, once."""
        if self._saved or self.path is None or self._known_at_start:
            return
        if not getattr(pipeline, "calibrated", False) or pipeline.camera is None:
            return
        self._saved = True
        image = frame.image
        info = dict(getattr(pipeline, "calibration_info", {}) or {})
        stored = StoredCamera(pipeline.camera, (int(image.shape[1]), int(image.shape[0])),
                              0.0, self.camera_uri, utc_now(), WORLD, info)
        try:
            save_camera(self.path, stored)
        except CameraStoreError as exc:
            self._event(EventKind.ERROR, f"calibrated camera not saved: {exc}",
                        {"path": str(self.path)}, level=logging.WARNING)
            return
        self._event(EventKind.INFO,
                    f"calibrated camera saved to {self.path} ({stored.camera.method}, rms "
                    f"{stored.camera.rms_px:.1f} px): later sessions start automatically",
                    {"path": str(self.path), "method": stored.camera.method,
                     "rms_px": stored.camera.rms_px})
