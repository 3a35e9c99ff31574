"""Process memory settings for the service (glibc only; a no-op elsewhere).

The service moves a camera frame of 1.2 MB (720x576 BGR) through several queues 25 times a
second, and the fusion step makes a dozen frame-sized temporaries per frame (grey float32
copies, integral images, masks: 0.4-3.3 MB each). glibc's malloc serves allocations above
``M_MMAP_THRESHOLD`` with a fresh ``mmap`` and unmaps them on free; every page of such a block is
then a page fault (and a zeroing) on first touch. An earlier setting pinned that threshold at
256 KB so frames stayed on mmap; it made every temporary of the fusion step an mmap/munmap pair
and the step 1.8-2.4x slower (measured here: the standalone pipeline 18.7 -> 34.1 ms a frame
with that setting alone; inside the service 16 -> 38 ms). A freed block at the top of a heap is
likewise given back (and re-faulted by the next allocation) above ``M_TRIM_THRESHOLD``, 128 KB
when set explicitly (mallopt(3)).

So both are pinned high (which also switches glibc's dynamic adjustment off): frames and
temporaries come from the heaps and their pages are reused, not re-faulted. What the heaps keep
after a transient backlog (a slow disk, a stalled fusion) is given back by :class:`HeapTrimmer`,
which calls ``malloc_trim(0)`` (every arena, free pages inside the heaps too) when the resident
size has risen above its settled level, so the resident size still follows what is in use.
Capping the number of malloc arenas (``M_ARENA_MAX``, 8 per core by default) bounds the
per-thread heaps of a service with about twenty threads.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
from collections.abc import Callable

M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3
M_ARENA_MAX = -8

MIB = 1024 * 1024


def _libc() -> ctypes.CDLL | None:
    name = ctypes.util.find_library("c")
    if not name:
        return None
    try:
        return ctypes.CDLL(name)
    except OSError:
        return None


def tune_malloc(mmap_threshold: int = 16 * MIB, trim_threshold: int = 64 * MIB,
                arena_max: int = 4) -> bool:
    """Apply the settings above (bytes; ``mmap_threshold`` above the largest per-frame buffer,
    3.3 MB); True when glibc accepted all three."""
    libc = _libc()
    mallopt = getattr(libc, "mallopt", None)
    if mallopt is None:
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    ok = [mallopt(M_MMAP_THRESHOLD, int(mmap_threshold)) == 1,
          mallopt(M_TRIM_THRESHOLD, int(trim_threshold)) == 1,
          mallopt(M_ARENA_MAX, int(arena_max)) == 1]
    return all(ok)


def malloc_trim() -> bool:
    """glibc ``malloc_trim(0)``: free pages of every arena back to the system. True when memory
    was released; False when nothing was (or not glibc)."""
    fn = getattr(_libc(), "malloc_trim", None)
    if fn is None:
        return False
    fn.argtypes = [ctypes.c_size_t]
    fn.restype = ctypes.c_int
    return bool(fn(0))


def rss_bytes() -> int:
    """Resident set size of this process in bytes (Linux /proc; 0 where unavailable)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return 0


class HeapTrimmer:
    """Gives the heaps' free memory back after a transient, not on every tick.

    :meth:`tick` (about once a second): once ``settle_s`` seconds have passed since the start
    the resident size then is the settled level; afterwards the level follows the resident size
    down (memory given back by a trim, or by a large block unmapped, lowers it). When the
    resident size is more than ``slack_bytes`` above the level, ``trim()`` runs, and again every
    ``retry_s`` while it stays above, ``tries`` trims in all: the growth is seen while the
    backlog that caused it is still in use (a stalled fusion's queue, a slow disk's), and a trim
    then gives back nothing; the retries catch it drained. When the size is still above after
    the last try, the memory is in use: the level is measured again ``settle_s`` after that try,
    with one more trim just before (a backlog that drained after the tries would otherwise stay
    resident: the new level would include it). Seen in clean-clone CI runs of the fault test
    (tests/integration/test_service_faults.py): with one trim per growth (the first version) a
    3 s fusion stall that triggered the trim during the stall left the resident size 17 MB (5.2
    %) above the level before it, the stall's high-water mark, for good; the level taken at 5 s
    at about 380 MB (start-up memory since freed), a trim at 11 s down to 313 MB, then 46 MB of
    growth under the old level + slack never trimmed (8.9 %, session 9); the same with the drop
    at 11 s coming from the last try, which did not lower the level (8.4 %, session 10).
    Trimming every 2-5 s in isolated fault runs kept the resident size at 190-204 MB
    throughout, so such growth is free heap, not memory in use. Trimming in steady state would
    only make the next fusion steps re-fault their temporaries (about one slow frame per trim),
    so it happens only after growth. ``trim`` and ``rss`` are injectable (tests). Not
    thread-safe (the monitor thread)."""

    def __init__(self, slack_bytes: int = 8 * MIB, settle_s: float = 5.0,
                 trim: Callable[[], bool] = malloc_trim,
                 rss: Callable[[], int] = rss_bytes, *, retry_s: float = 2.0,
                 tries: int = 3) -> None:
        if slack_bytes <= 0 or settle_s < 0 or retry_s <= 0 or tries < 1:
            raise ValueError(f"HeapTrimmer needs slack_bytes > 0, settle_s >= 0, retry_s > 0 and "
                             f"tries >= 1, got {slack_bytes}, {settle_s}, {retry_s}, {tries}")
        self.slack_bytes = int(slack_bytes)
        self.settle_s = float(settle_s)
        self.retry_s = float(retry_s)
        self.tries = int(tries)
        self._trim = trim
        self._rss = rss
        self._since_s: float | None = None  # start of the current settling period
        self._level: int | None = None  # settled resident size, bytes
        self._left = 0  # trims left in the current growth
        self._next_s = 0.0  # time of the next try in the current growth
        self._trim_at_settle = False  # the settling follows tries that gave nothing back
        self.trims = 0

    def _do_trim(self, now_s: float) -> bool:
        self._trim()
        self.trims += 1
        self._left -= 1
        self._next_s = now_s + self.retry_s
        assert self._level is not None
        size = self._rss()
        if size <= self._level + self.slack_bytes:
            # back within the slack: done, and a trim that gave back more than the growth
            # (memory of the start-up, free since the level was taken) lowers the level
            self._left = 0
            self._level = min(self._level, size)
        elif self._left == 0:  # the last try: what it left is in use
            self._since_s, self._level = now_s, None
            self._trim_at_settle = True
        return True

    def tick(self, now_s: float) -> bool:
        """One check at monotonic time ``now_s`` (s). True when it trimmed."""
        if self._since_s is None:
            self._since_s = now_s
        if self._level is None:
            if now_s - self._since_s < self.settle_s:
                return False
            trimmed = self._trim_at_settle
            if trimmed:
                self._trim()
                self.trims += 1
                self._trim_at_settle = False
            self._level = self._rss()
            return trimmed
        size = self._rss()
        self._level = min(self._level, size)  # memory given back lowers the level
        above = size > self._level + self.slack_bytes
        if self._left > 0:  # in a growth: retry while above, stop once back within the slack
            if not above:
                self._left = 0
            elif now_s >= self._next_s:
                return self._do_trim(now_s)
            return False
        if not above:
            return False
        self._left = self.tries
        return self._do_trim(now_s)
