"""``ladder replay RECORDING``: the recorded writes and faults into the cart on its bench again,
the new run compared with the recorded one; exit 0 when they agree, 1 when they diverge (or the
run failed), 2 on bad input (no such recording, another cart's, a bad tolerance)."""

from __future__ import annotations

import argparse
import contextlib
import signal
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from ladder.errors import LadderError
from ladder.recording import RecordingSettings, check_settings
from ladder.replay.compare import Tolerances, parse_tolerance, read_tolerance_file
from ladder.session import EXIT_FAILURE, EXIT_OK


def add_replay_command(commands: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """The ``ladder replay`` sub-command."""
    replay = commands.add_parser(
        "replay", help="run a recording's writes and faults again on the bench and compare the runs",
        description="Drives the cart on its bench config with a recording's upper IO writes and bench faults at "
                    "their recorded times, records the new run and compares it with the recorded one, series by "
                    "series. Exit 0: the runs agree; 1: they diverge (or the replay failed); 2: bad input.",
    )
    replay.add_argument("recording", help="the recording (FILE.mcap of ladder run|bench --record)")
    replay.add_argument("--cart", metavar="CART", help="replay on this cart (default: the recorded one)")
    replay.add_argument("--config", metavar="FILE", help="the bench config to replay on (default: a scenario's own, "
                                                         "the recorded bench config, else the cart's bench config)")
    replay.add_argument("--record", metavar="OUT.mcap", help="keep the new run's recording there")
    replay.add_argument("--compare", metavar="SERIES,...",
                        help="what to compare: field names, SIM:DEVICE.key, patterns, 'toasts'; each +NAME / -NAME "
                             "adds to / takes from the default set instead")
    replay.add_argument("--tolerance", action="append", default=[], metavar="SERIES=SPEC",
                        help="a series' tolerance, e.g. linear_velocity=0.05,relative=2%%,time_s=0.3 "
                             "(a bare number is absolute, N%% relative, Ns time; patterns and 'toasts' too)")
    replay.add_argument("--tolerance-file", metavar="FILE", help="tolerances from a TOML [tolerance] table")
    replay.add_argument("--junit", metavar="FILE", help="write a JUnit XML report")
    replay.add_argument("--plot", metavar="FILE.png", help="draw both runs over each other (needs matplotlib)")
    replay.add_argument("--save-scenario", metavar="FILE",
                        help="save the replayed recording as a scenario file (writes and faults as steps, toasts "
                             "as expectations)")
    replay.set_defaults(handler=command_replay)


@contextlib.contextmanager
def _stop_on_signals(stop: threading.Event) -> Iterator[None]:
    previous = {signum: signal.signal(signum, lambda _number, _frame: stop.set())
                for signum in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)


def _output(path: str | None, suffix: str, option: str) -> Path | None:
    """An output file's path, checked before the run: its suffix and its folder."""
    if path is None:
        return None
    target = Path(path)
    if suffix and target.suffix.lower() != suffix:
        raise LadderError(f"{option} {path!r}: expected a file name ending in {suffix}")
    folder = target.parent if str(target.parent) else Path(".")
    if not folder.is_dir():
        raise LadderError(f"{option} {path!r}: no such folder {str(folder)!r}")
    return target


def command_replay(arguments: argparse.Namespace) -> int:
    """Check everything, replay, print the verdict, write what was asked."""
    from ladder.replay.result import replay_recording
    from ladder.replay.scenario_file import SCENARIO_SUFFIX_HINT, save_scenario

    tolerances = Tolerances(read_tolerance_file(arguments.tolerance_file) if arguments.tolerance_file else [])
    tolerances.rules += [parse_tolerance(text) for text in arguments.tolerance]
    compare = [name.strip() for name in arguments.compare.split(",")] if arguments.compare else None
    if compare is not None and not all(compare):
        raise LadderError(f"--compare {arguments.compare!r}: an empty name (expected SERIES,SERIES,...)")
    record: Any = None
    if arguments.record is not None:
        record = RecordingSettings(Path(arguments.record))
        check_settings(record)
    plot = _output(arguments.plot, ".png", "--plot")
    junit = _output(arguments.junit, "", "--junit")
    scenario_path = _output(arguments.save_scenario, "", "--save-scenario")
    if scenario_path is not None and not scenario_path.name.endswith(".toml"):
        raise LadderError(f"--save-scenario {arguments.save_scenario!r}: expected a file name ending in "
                          f"{SCENARIO_SUFFIX_HINT}")
    if plot is not None:
        try:
            import matplotlib  # noqa: F401 - only whether it is there
        except ImportError:
            raise LadderError("--plot needs matplotlib, which is not installed: pip install 'ladder[plot]'") from None
    stop = threading.Event()
    with _stop_on_signals(stop):
        result = replay_recording(arguments.recording, cart=arguments.cart, config=arguments.config, record=record,
                                  compare=compare, tolerances=tolerances, stop=stop)
    print(result.report(), flush=True)
    if junit is not None:
        result.write_junit(junit)
        print(f"JUnit report: {junit}", flush=True)
    if plot is not None and result.replayed is not None:
        print(f"picture of both runs: {result.write_plot(plot)}", flush=True)
    if scenario_path is not None:
        print(f"scenario: {save_scenario(result, scenario_path)}", flush=True)
    return EXIT_OK if result.passed else EXIT_FAILURE
