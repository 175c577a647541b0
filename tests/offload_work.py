"""Module-level functions for the tests of ``process_fork``: a worker process imports them by name."""

from __future__ import annotations

import os
import time


def pid_and_square(number: int) -> tuple[int, int]:
    """The worker's process id and ``number`` squared."""
    return os.getpid(), number * number


def fail(text: str) -> None:
    raise ValueError(text)


def take_time(seconds: float) -> int:
    """Work that takes ``seconds`` (the worker's own time; nothing here synchronises a test)."""
    time.sleep(seconds)
    return os.getpid()


def spin(seconds: float) -> int:
    """CPU-bound work for ``seconds``: what a planner does."""
    end = time.process_time() + seconds
    count = 0
    while time.process_time() < end:
        count += 1
    return count
