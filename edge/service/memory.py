"""Process memory settings for the service (glibc only; a no-op elsewhere).

The service moves a camera frame of 1.2 MB (720x576 BGR) through several queues 25 times a
second. glibc's malloc serves allocations above ``M_MMAP_THRESHOLD`` with ``mmap`` and gives them
back on free, but by default it raises that threshold to the size of every mmapped block freed
(up to 32 MB, mallopt(3) "M_MMAP_THRESHOLD"), after which frames come from the heap, fragment it,
and the resident size ratchets up with every transient backlog (a slow disk, a busy fusion)
without ever coming down. Pinning the threshold (which also switches the dynamic adjustment off)
keeps big buffers on mmap, so the resident size follows what is really in use; capping the
number of malloc arenas (``M_ARENA_MAX``, 8 per core by default) bounds the per-thread heaps of a
service with about twenty threads.
"""

from __future__ import annotations

import ctypes
import ctypes.util

M_ARENA_MAX = -8
M_MMAP_THRESHOLD = -3


def tune_malloc(mmap_threshold: int = 256 * 1024, arena_max: int = 4) -> bool:
    """Apply the settings above; True when glibc accepted both."""
    name = ctypes.util.find_library("c")
    if not name:
        return False
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    ok1 = mallopt(M_MMAP_THRESHOLD, int(mmap_threshold)) == 1
    ok2 = mallopt(M_ARENA_MAX, int(arena_max)) == 1
    return ok1 and ok2
