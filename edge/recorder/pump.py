"""A guarded device-reader loop that feeds the recorder (the service may run one per device).

The service owns its reader threads; this is the recorder's half of the contract: a reader that
dies (an exception from ``read()``) ends only its own loop, and its death is written to the log
(``/log`` error line and an ERROR ``/events`` record) instead of vanishing. The recorder itself
also notices the silence of any topic with an expected rate (``topic_silent`` diagnostic).
"""

from __future__ import annotations

import threading
import time
import traceback

from drivers.base import CameraDriver, ImuDriver
from edge.recorder.recorder import Recorder
from edge.types import DriverEvent, EventKind


def pump(driver: ImuDriver | CameraDriver, recorder: Recorder, stop: threading.Event,
         timeout: float = 0.1) -> BaseException | None:
    """Read ``driver`` into ``recorder`` until ``stop`` is set or the driver fails.

    Returns the exception that ended the loop (None after a clean stop); never raises, so it can
    be a thread target. Driver events are forwarded to ``/events``.
    """
    name = driver.info
    try:
        while not stop.is_set():
            got = driver.read(timeout)
            if isinstance(driver, ImuDriver):
                recorder.write_imus(got)  # type: ignore[arg-type]
            elif got is not None:
                recorder.write_frame(got)  # type: ignore[arg-type]
            for ev in driver.poll_events():
                recorder.write_event(ev)
        return None
    except BaseException as exc:  # the reader's death must be recorded, whatever it was
        t = time.monotonic_ns()
        tb = traceback.format_exception_only(type(exc), exc)[-1].strip()
        recorder.write_log("error", f"reader of {name} died: {tb}", name="pump", t_ns=t)
        recorder.write_event(DriverEvent(name, EventKind.ERROR, t, f"reader died: {tb}",
                                         {"exception": type(exc).__name__}))
        return exc
