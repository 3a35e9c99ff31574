"""``imu+sim://`` and ``cam+sim://`` URIs, and the rig/epoch the sim drivers of one process share.

    imu+sim://drivers/sim/scenarios/wash_self.toml#left_forearm   one node, real time
    imu+sim://wash_self?realtime=0               all five nodes, as fast as possible
    cam+sim:///abs/path/scenario.toml?realtime=1&seed=3

The path is a scenario file (relative to the working directory, or absolute), or the name of a
shipped scenario in drivers/sim/scenarios/. Query keys: ``realtime`` (1 = deliver at the samples'
times, the default; 0 = as fast as the reader reads), ``seed`` (default: the scenario's),
``loop`` (1 = start over at the end; default 0). Drivers of one process opened with the same
scenario and seed share one rig and one epoch (the host time of sim time 0), so IMU samples and
camera frames are on one clock.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

from drivers.errors import DeviceNotFound, DriverError
from drivers.sim.rig import Rig
from drivers.sim.scenario import ScenarioError

SCENARIO_DIR = Path(__file__).resolve().parent / "scenarios"
_KEYS = ("realtime", "seed", "loop")


@dataclass(frozen=True)
class SimUri:
    path: Path
    fragment: str
    realtime: bool
    seed: int | None
    loop: bool


def parse(uri: str) -> SimUri:
    """Parse a sim URI; raises DriverError naming the bad part."""
    u = urlsplit(uri)
    raw = (u.netloc + u.path) if u.netloc else u.path
    if not raw:
        raise DriverError(f"{uri!r}: no scenario given (e.g. imu+sim://wash_self)")
    p = Path(raw)
    if not p.exists():
        for cand in (SCENARIO_DIR / raw, SCENARIO_DIR / f"{raw}.toml"):
            if cand.exists():
                p = cand
                break
        else:
            known = ", ".join(sorted(x.stem for x in SCENARIO_DIR.glob("*.toml")))
            raise DeviceNotFound(f"{uri!r}: no scenario file {raw!r} (shipped: {known})")
    q = parse_qs(u.query, keep_blank_values=True)
    for k in q:
        if k not in _KEYS:
            raise DriverError(f"{uri!r}: unknown query key {k!r}; accepted: {', '.join(_KEYS)}")

    def flag(k: str, default: bool) -> bool:
        v = q.get(k, [None])[-1]
        if v is None:
            return default
        if v.lower() in ("1", "true", "yes", "on", ""):
            return True
        if v.lower() in ("0", "false", "no", "off"):
            return False
        raise DriverError(f"{uri!r}: {k}={v!r} must be 0 or 1")

    seed = None
    if "seed" in q:
        try:
            seed = int(q["seed"][-1])
        except ValueError as exc:
            raise DriverError(f"{uri!r}: seed={q['seed'][-1]!r} is not an integer") from exc
    return SimUri(path=p.resolve(), fragment=u.fragment, realtime=flag("realtime", True),
                  seed=seed, loop=flag("loop", False))


_LOCK = threading.Lock()
_RIGS: dict[tuple[str, int | None], Rig] = {}
_SESSIONS: dict[tuple[str, int | None], list[int]] = {}  # key -> [epoch_ns, open drivers]


def shared_rig(su: SimUri) -> tuple[Rig, int]:
    """(rig, epoch_ns) for a driver being opened. Drivers of this process open at the same time
    with the same scenario and seed share the epoch (the host monotonic time of sim time 0, set
    0.2 s ahead by the first opener); call :func:`release` on close. Rigs are cached."""
    key = (str(su.path), su.seed)
    with _LOCK:
        rig = _RIGS.get(key)
        if rig is None:
            try:
                rig = Rig.from_scenario(su.path, seed=su.seed)
            except (ScenarioError, OSError) as exc:
                raise DriverError(str(exc)) from exc
            if len(_RIGS) >= 4:
                _RIGS.pop(next(iter(_RIGS)))
            _RIGS[key] = rig
        sess = _SESSIONS.get(key)
        if sess is None:
            sess = [time.monotonic_ns() + 200_000_000, 0]
            _SESSIONS[key] = sess
        sess[1] += 1
        return rig, sess[0]


def release(su: SimUri) -> None:
    """A driver closed: the epoch ends when no driver of the session is open any more."""
    key = (str(su.path), su.seed)
    with _LOCK:
        sess = _SESSIONS.get(key)
        if sess is not None:
            sess[1] -= 1
            if sess[1] <= 0:
                del _SESSIONS[key]
