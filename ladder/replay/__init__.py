"""Replaying a recorded run: the same writes and bench faults at the same times, into the cart on
its bench, the new run recorded and compared with the old one.

``ladder replay RECORDING`` (:mod:`ladder.replay.command`) and :func:`replay_recording` do it
whole; :func:`~ladder.replay.runner.plan_replay` checks a replay before anything starts,
:func:`~ladder.replay.runner.run_replay` runs it, :mod:`ladder.replay.compare` compares two
runs series by series (each with its :class:`Tolerance`), :class:`ReplayResult` is the verdict
(report, JUnit XML, picture), and :func:`~ladder.replay.scenario_file.save_scenario` writes a
replayed recording as a scenario file (its writes and faults as steps, its toasts as
expectations).
"""

from ladder.replay.compare import (
    TOASTS,
    Divergence,
    SeriesComparison,
    ToastComparison,
    Tolerance,
    Tolerances,
    compare_series,
    compare_toasts,
    parse_tolerance,
    read_tolerance_file,
)
from ladder.replay.result import ReplayResult, compare_runs, default_series, replay_recording
from ladder.replay.runner import REPLAY_SOURCE, ReplayPlan, ReplayRun, plan_replay, run_replay

__all__ = [
    "REPLAY_SOURCE",
    "TOASTS",
    "Divergence",
    "ReplayPlan",
    "ReplayResult",
    "ReplayRun",
    "SeriesComparison",
    "ToastComparison",
    "Tolerance",
    "Tolerances",
    "compare_runs",
    "compare_series",
    "compare_toasts",
    "default_series",
    "parse_tolerance",
    "plan_replay",
    "read_tolerance_file",
    "replay_recording",
    "run_replay",
]
