"""Timing for the benchmarks: best wall-clock and CPU seconds of repeated calls."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import TypeVar

R = TypeVar("R")


def timed(fn: Callable[[], R], repeat: int, warm_up: bool = True) -> tuple[float, float, R]:
    """Best (wall, cpu) seconds of `repeat` calls (after one warm-up call), and the last result.

    CPU time (all threads) is the fairer number on a shared machine: it does not count the
    time the process waited for a core.
    """
    if warm_up:
        fn()
    wall = cpu = math.inf
    for _ in range(repeat):
        w, c = time.perf_counter(), time.process_time()
        out = fn()
        wall, cpu = min(wall, time.perf_counter() - w), min(cpu, time.process_time() - c)
    return wall, cpu, out
