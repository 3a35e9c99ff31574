"""Build the service's parts from a :class:`edge.config.Config`: the MCAP recorder, the fusion
engine and the glue that turns their outputs into log records."""

from __future__ import annotations

import platform
from typing import Any

from edge import __version__
from edge.config import Config, to_toml
from edge.recorder.recorder import Recorder, RecorderConfig, SessionMetadata
from edge.service.core import RecorderLike
from edge.topics import imu_topic

MB = 1_000_000  # the config's MB are SI megabytes, like df -H and the health monitor


def recorder_config(cfg: Config) -> RecorderConfig:
    r = cfg.recorder
    return RecorderConfig(
        directory=r.dir,
        name=cfg.device.name.replace("/", "_") or "kinefuse",
        segment_max_bytes=int(r.segment_max_mb * MB),
        segment_max_s=r.segment_max_s,
        free_space_floor_bytes=int(r.keep_free_mb * MB),
        total_size_cap_bytes=int(r.max_total_mb * MB),
        jpeg_quality=r.jpeg_quality,
        # about 2 s of raw 720x576 frames: a writer that falls behind (a slow card, a busy
        # CPU) drops video with dropout records before the board runs short of memory
        queue_max_bytes=48 << 20,
    )


def session_metadata(cfg: Config) -> SessionMetadata:
    rig: dict[str, Any] = {"devices": cfg.device_uris(), "fusion": cfg.fusion.enabled,
                           "tracker": cfg.fusion.tracker}
    if cfg.camera is not None:
        rig["camera"] = {"fps": cfg.camera.fps, "width": cfg.camera.width,
                         "height": cfg.camera.height, "deinterlace": cfg.camera.deinterlace}
    return SessionMetadata(
        device_name=cfg.device.name,
        rig=rig,
        subject=cfg.subject.measurements(),
        software={"kinefuse": __version__, "python": platform.python_version()},
        config_text=to_toml(cfg),
    )


def make_recorder(cfg: Config) -> Recorder:
    """An unstarted recorder for ``cfg`` (raises RecorderError on bad parameters)."""
    return Recorder(recorder_config(cfg), session_metadata(cfg))


def write_dropout(rec: RecorderLike, source: str, count: int, t_first_ns: int, t_last_ns: int,
                  reason: str) -> None:
    """Service-side losses (inbox overflow) as /dropouts records of the source's topic."""
    topic = "/camera/image" if source == "camera" else imu_topic(source)
    rec.write_dropout(topic, count, t_first_ns, t_last_ns, reason, source)  # type: ignore[attr-defined]


def make_engine(cfg: Config) -> Any:
    """The live fusion engine for ``cfg`` (:class:`edge.service.fusion.LiveFusion`)."""
    from edge.service.fusion import LiveFusion

    return LiveFusion.from_config(cfg)


def build_service(cfg: Config, *, fuse: bool, notifier: Any = None) -> Any:
    """The :class:`edge.service.core.Service` for ``cfg``: real drivers (by URI), the MCAP
    recorder and, with ``fuse``, the live fusion. Raises ServiceError/RecorderError."""
    from edge.service.core import Service, ServiceParts, default_open_driver
    from edge.service.sdnotify import Notifier

    engine = make_engine(cfg) if fuse else None
    publish = None
    if engine is not None:
        from edge.service.fusion import publish_result

        publish = publish_result
    parts = ServiceParts(recorder=make_recorder(cfg), open_driver=default_open_driver,
                         engine=engine, publish=publish, dropout=write_dropout,
                         notifier=notifier if notifier is not None else Notifier())
    return Service(cfg, parts, fuse=fuse)
