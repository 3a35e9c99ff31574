"""The service's malloc settings (edge.service.memory): frame-sized temporaries reuse heap pages
(no page fault per allocation, the cause of a 2x slower fusion step), and the heap trimmer gives
memory back only after growth."""

from __future__ import annotations

import resource
import sys

import numpy as np
import pytest

from edge.service.memory import MIB, HeapTrimmer, tune_malloc

linux_glibc = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc mallopt")


@linux_glibc
def test_frame_sized_temporaries_do_not_fault_each_time() -> None:
    assert tune_malloc()
    img = np.ones((576, 720), np.uint8)

    def faults_per_alloc(n: int) -> float:
        for _ in range(3):  # warm the heap
            _ = img.astype(np.float64)  # 3.3 MB, like the pipeline's integral image
        f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        for _ in range(n):
            _ = img.astype(np.float64)
        return (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0) / n

    # a fresh mmap per allocation touches 3.3 MB / 4 KB = 810 new pages; reused heap pages none
    assert faults_per_alloc(30) < 50


def test_trimmer_waits_for_growth_above_the_settled_level() -> None:
    rss = [100 * MIB]
    trims: list[int] = []
    t = HeapTrimmer(slack_bytes=8 * MIB, settle_s=5.0, trim=lambda: trims.append(1) or True,
                    rss=lambda: rss[0])
    assert not t.tick(0.0)
    rss[0] = 150 * MIB  # start-up growth before the level is settled: no trim
    assert not t.tick(2.0)
    assert not t.tick(5.0)  # settled at 150 MB
    rss[0] = 157 * MIB  # within the slack
    assert not t.tick(6.0)
    rss[0] = 159 * MIB  # a backlog left the heap above the level + slack
    assert t.tick(7.0) and trims == [1]
    rss[0] = 170 * MIB  # settling again after the trim: no trim in a row
    assert not t.tick(8.0)
    assert not t.tick(12.0)  # the new level (170 MB)
    assert not t.tick(13.0)
    assert t.trims == 1


def test_trimmer_rejects_bad_parameters() -> None:
    with pytest.raises(ValueError, match="slack_bytes"):
        HeapTrimmer(slack_bytes=0)
