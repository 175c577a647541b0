"""Test support for plugin authors: a 50 Hz loop over a drive, and the check that no tick waited.

- :func:`run_at_50hz` calls a body every 20 ms to absolute deadlines (a test's stand-in for the
  Ladder host) and returns each call's duration;
- :class:`DriveTickLoop` ticks one drive (``read()`` then ``write()``) until a condition holds;
- :func:`check_ticks_never_wait` asserts those durations show a driver that only hands commands
  over and picks results up, never waiting on its link.

The plugin guide shows them in use; the project's own process and network-namespace helpers are
in ``tests/support.py``.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from drivers.base import Drive, DriveState, WantedState

# --- a control loop for driver tests ---------------------------------------------------------

TICK_S = 0.02


def run_at_50hz(seconds: float, body: Callable[[int], bool | None]) -> list[float]:
    """Call ``body(tick)`` every 20 ms to absolute deadlines until it returns True or time is up.

    Returns each call's duration in seconds. This is a test's own control loop (a stand-in for
    the Ladder host), so its sleeping is timing, not synchronisation.
    """
    durations: list[float] = []
    start = time.monotonic()
    tick = 0
    while time.monotonic() - start < seconds:
        began = time.perf_counter()
        done = body(tick)
        durations.append(time.perf_counter() - began)
        if done:
            break
        tick += 1
        delay = start + tick * TICK_S - time.monotonic()
        if delay > 0:
            time.sleep(delay)
    return durations


class DriveTickLoop:
    """A test's 50 Hz loop over one drive: ``read()`` then ``write()`` per tick."""

    run = staticmethod(run_at_50hz)

    @staticmethod
    def tick(drive: Drive) -> None:
        drive.read()
        drive.write()

    def until(self, drive: Drive, condition: Callable[[], bool], seconds: float) -> list[float]:
        """Tick ``drive`` until ``condition()`` holds after a tick, or ``seconds`` pass."""
        return run_at_50hz(seconds, lambda _tick: self.tick(drive) or condition())

    def reach_speed(self, drive: Drive, rpm: float, seconds: float = 5.0) -> list[float]:
        """Enable, command ``rpm`` and tick until the drive reports it (within 1 rpm)."""
        drive.enable()
        drive.set_velocity(rpm)
        return self.until(
            drive,
            lambda: drive.state is DriveState.ENABLED and abs(drive.actual_velocity - rpm) < 1.0,
            seconds,
        )

    def until_back_disabled(self, drive: Any, seconds: float = 10.0) -> list[float]:
        """Tick a lost drive until it is back; check it is DISABLED at zero and stays so for 0.5 s."""
        durations = self.until(drive, lambda: drive.state is not DriveState.OFFLINE, seconds)
        assert drive.state is DriveState.DISABLED, drive.diagnostics()
        assert drive.wanted_state is WantedState.DISABLED and drive.velocity_command == 0.0
        durations += self.until(drive, lambda: drive.state is not DriveState.DISABLED, 0.5)
        assert drive.state is DriveState.DISABLED and abs(drive.actual_velocity) < 1.0, drive.diagnostics()
        return durations


def check_ticks_never_wait(durations: list[float]) -> None:
    """Assert ticks only handed commands over and picked results up, never waiting on the link.

    The median is what a tick costs (a tick doing bus I/O would cost at least one transaction,
    ~0.2 ms on TCP, ~3 ms on RTU). The max catches a tick that waited for an answer that did not
    come: the shortest link timeout the tests use is 100 ms, so no tick may reach 90 ms. A tick
    the machine descheduled is long once in a while (seen: 16 ms beside two CPU-bound processes,
    60 ms once beside the whole suite and one); a driver that waits on the link makes many ticks
    long, so at most one tick in a hundred (and at least one) may take 40 ms or more.
    benchmarks/ has the tight figures.
    """
    assert durations, "no ticks ran"
    ordered = sorted(durations)
    # A tick doing bus I/O costs at least a transaction every time, so over a handful of ticks
    # the cheapest one tells; one descheduled tick of two must not pass for the median.
    typical = ordered[len(ordered) // 2] if len(ordered) >= 10 else ordered[0]
    assert typical < 0.001, f"typical tick {typical * 1000:.2f} ms over {len(ordered)} ticks"
    assert ordered[-1] < 0.090, f"longest tick {ordered[-1] * 1000:.2f} ms"
    long_ticks = [duration for duration in ordered if duration >= 0.040]
    allowed = max(1, len(ordered) // 100)
    assert len(long_ticks) <= allowed, (
        f"{len(long_ticks)} of {len(ordered)} ticks took 40 ms or more (at most {allowed}): "
        f"{', '.join(f'{duration * 1000:.1f}' for duration in long_ticks)} ms"
    )


__all__ = ["DriveTickLoop", "TICK_S", "check_ticks_never_wait", "run_at_50hz"]
