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

    def trim() -> bool:
        trims.append(1)
        return True

    t = HeapTrimmer(slack_bytes=8 * MIB, settle_s=5.0, trim=trim, rss=lambda: rss[0])
    assert not t.tick(0.0)
    rss[0] = 150 * MIB  # start-up growth before the level is settled: no trim
    assert not t.tick(2.0)
    assert not t.tick(5.0)  # settled at 150 MB
    rss[0] = 157 * MIB  # within the slack
    assert not t.tick(6.0)
    rss[0] = 159 * MIB  # a backlog left the heap above the level + slack
    assert t.tick(7.0) and trims == [1]
    rss[0] = 170 * MIB  # no trim in a row: the next try is retry_s (2 s) later
    assert not t.tick(8.0)
    rss[0] = 157 * MIB  # the backlog gave its memory back: the level stays, no more tries
    assert not t.tick(9.0)
    assert not t.tick(13.0)
    assert t.trims == 1


def test_trimmer_retries_while_the_backlog_is_still_in_use() -> None:
    # the fault run's pattern: a stalled fusion's backlog raises the resident size; the trim it
    # triggers runs during the stall and gives nothing back; a retry after the stall does
    rss = [320 * MIB]
    trimmed_to = [331 * MIB]

    def trim() -> bool:
        rss[0] = trimmed_to[0]
        return True

    t = HeapTrimmer(slack_bytes=8 * MIB, settle_s=5.0, trim=trim, rss=lambda: rss[0])
    assert not t.tick(0.0) and not t.tick(5.0)  # settled at 320 MB
    rss[0] = trimmed_to[0] = 331 * MIB
    assert t.tick(21.0) and t.trims == 1  # during the stall: nothing to give back
    rss[0] = trimmed_to[0] = 337 * MIB  # the high-water mark, still in use
    assert not t.tick(22.0)
    assert t.tick(23.0) and t.trims == 2
    trimmed_to[0] = 321 * MIB  # the stall is over: the backlog is free in the heap
    assert not t.tick(24.0)
    assert t.tick(25.0) and t.trims == 3 and rss[0] == 321 * MIB
    rss[0] = 328 * MIB  # the level is still 320 MB: 328 is within its slack...
    assert not t.tick(26.0) and not t.tick(40.0)
    rss[0] = 330 * MIB  # ...and 330 MB is above it: a new growth
    assert t.tick(41.0) and t.trims == 4


def test_trimmer_takes_a_lasting_growth_as_the_new_level_after_its_tries() -> None:
    rss = [100 * MIB]
    t = HeapTrimmer(slack_bytes=8 * MIB, settle_s=5.0, trim=lambda: True, rss=lambda: rss[0],
                    retry_s=2.0, tries=3)
    assert not t.tick(0.0) and not t.tick(5.0)
    rss[0] = 140 * MIB  # memory really in use: no trim gives it back
    assert t.tick(6.0) and not t.tick(7.0) and t.tick(8.0) and not t.tick(9.0)
    assert t.tick(10.0) and t.trims == 3  # the last try...
    assert not t.tick(12.0)  # ...settling, with one trim before the level is taken
    assert t.tick(15.0) and t.trims == 4  # (in use: it gives nothing back, 140 MB is the level)
    assert not t.tick(16.0) and not t.tick(60.0)
    assert t.trims == 4


def test_trimmer_rejects_bad_parameters() -> None:
    with pytest.raises(ValueError, match="slack_bytes"):
        HeapTrimmer(slack_bytes=0)
    with pytest.raises(ValueError, match="tries"):
        HeapTrimmer(tries=0)


def _heap(size: int) -> tuple[list[int], list[int], HeapTrimmer]:
    """A simulated heap of ``size`` resident bytes (``rss[0]``) of which ``free[0]`` a trim
    gives back, and a trimmer on it (slack 8 MB, settling 5 s)."""
    rss, free = [size], [0]

    def trim() -> bool:
        rss[0] -= free[0]
        free[0] = 0
        return True

    return rss, free, HeapTrimmer(slack_bytes=8 * MIB, settle_s=5.0, trim=trim,
                                  rss=lambda: rss[0])


def test_a_trim_below_the_level_lowers_it_and_later_free_growth_is_trimmed_again() -> None:
    # a clean-clone CI run of the fault test (session 9): the level was taken at ~380 MB during
    # start-up, a trim at 11 s gave back down to 313 MB, and the heap then grew by 46 MB of free
    # memory that stayed under the old level + slack, so nothing trimmed it again
    rss, free, t = _heap(380 * MIB)
    assert not t.tick(0.0) and not t.tick(5.0)  # settled at 380 MB
    rss[0], free[0] = 389 * MIB, 76 * MIB  # start-up memory now free, and a little growth
    assert t.tick(11.0) and rss[0] == 313 * MIB
    assert not t.tick(12.0)  # back within the slack: the level is now 313 MB
    rss[0], free[0] = 330 * MIB, 15 * MIB  # free growth, still under the old 388 MB
    assert t.tick(20.0) and rss[0] == 315 * MIB
    assert not t.tick(21.0) and not t.tick(30.0)
    assert t.trims == 2
    # memory really in use above the lowered level: after its tries it becomes the level
    rss[0] = 340 * MIB
    assert t.tick(31.0) and t.tick(33.0) and t.tick(35.0) and t.trims == 5
    assert t.tick(41.0) and t.trims == 6  # the trim before the level is measured again
    assert not t.tick(42.0) and not t.tick(60.0)  # settled at 340 MB, no more trims
    assert t.trims == 6


def test_a_drop_from_the_last_try_lowers_the_level_and_a_drained_backlog_is_trimmed() -> None:
    # a clean-clone CI run of the fault test (session 10): the level taken at 5 s at ~380 MB,
    # growth in use through two tries, the last one giving back down to 318 MB (the level stayed
    # 380, so 40 MB of later growth was never trimmed: 8.4 %); and a stall's backlog that is in
    # use through every try and drains only afterwards
    rss, free, t = _heap(380 * MIB)
    assert not t.tick(0.0) and not t.tick(5.0)  # settled at 380 MB
    rss[0] = 390 * MIB  # in use
    assert t.tick(6.0) and not t.tick(7.0) and t.tick(8.0) and rss[0] == 390 * MIB
    free[0] = 72 * MIB  # start-up memory freed meanwhile: the last try gives it back
    assert t.tick(10.0) and rss[0] == 318 * MIB and t.trims == 3
    rss[0], free[0] = 334 * MIB, 14 * MIB  # free growth above the lowered level
    assert t.tick(16.0) and rss[0] == 320 * MIB and t.trims == 4
    # a drop the trimmer did not make (a large block unmapped) lowers the level too
    rss[0] = 300 * MIB
    assert not t.tick(17.0)
    rss[0], free[0] = 312 * MIB, 10 * MIB
    assert t.tick(18.0) and rss[0] == 302 * MIB and t.trims == 5
    # the stall: in use through the three tries, drained after the last one
    rss[0] = 340 * MIB
    assert t.tick(21.0) and t.tick(23.0) and t.tick(25.0) and t.trims == 8
    free[0] = 36 * MIB  # drained at 26 s, still resident
    assert not t.tick(26.0) and not t.tick(29.0)  # settling
    assert t.tick(30.0) and rss[0] == 304 * MIB and t.trims == 9  # given back before the level
    assert not t.tick(31.0) and not t.tick(60.0)
