"""``ladder plot RECORDING``: a recording's timeline drawn as a scenario run's picture.

The same strip (faults as shaded spans, bench script writes and scenario steps and toasts as
marks) and panels (the cart's fields by unit, the devices' values, true/false states), plus a
panel of each loop's tick lateness: what the recording holds beyond a scenario's timeline.

Series by default: the cart's upper IO numbers and the lower IO numbers in the same units, the
lower IO true/false and text fields (drawn as state bands), the devices' commanded velocities and
CiA 402 states (when a bench recorded them) and every loop's lateness. Numbers go on a panel per
unit: the fields' recorded units, a device key's from its name (velocities rpm, ``*_deg`` deg). ``--fields``
names others: field names, ``SIM:DEVICE.key``, ``loop:LOOP.lateness_ms`` / ``.duration_ms``,
shell-style patterns (``'can:*.commanded_velocity'``, ``'loop:*'``) too.
"""

from __future__ import annotations

import argparse
import fnmatch
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ladder.errors import LadderError
from ladder.recording.reader import RecordingData, read_recording
from ladder.scenario.plot import draw_timeline, timeline_figure


def default_series(data: RecordingData) -> list[str]:
    """The series drawn when none are named (see the module docstring)."""
    numbers = [item for item in data.fields if item.get("type") == "float"]
    commanded_units = {item.get("unit") for item in numbers if item.get("kind") == "upper_io"}
    series = [item["name"] for item in numbers if item.get("kind") == "upper_io"
              or (item.get("kind") == "lower_io" and item.get("unit") in commanded_units)]
    series += [item["name"] for item in data.fields
               if item.get("kind") == "lower_io" and item.get("type") in ("bool", "str")]
    series += sorted(name for name in data.timeline.series if ":" in name and not name.startswith("loop:")
                     and name.endswith((".commanded_velocity", ".cia402_state")))
    series += [f"loop:{name}.lateness_ms" for name in data.loops]
    return series


def chosen_series(data: RecordingData, names: Sequence[str] | None) -> list[str]:
    """``names`` (each a series or a pattern) resolved against what was recorded; an unknown
    one is a :class:`LadderError` listing what there is."""
    if not names:
        return default_series(data)
    recorded = list(data.timeline.series)
    chosen: list[str] = []
    for name in names:
        matches = [series for series in recorded if fnmatch.fnmatchcase(series, name)]
        if not matches:
            raise LadderError(f"--fields {name!r}: the recording has no such series "
                              f"(series: {', '.join(sorted(recorded)) or 'none'})")
        chosen += [series for series in matches if series not in chosen]
    return chosen


def _drawing(data: RecordingData, series: Sequence[str] | None, start_s: float | None,
             end_s: float | None) -> dict[str, Any]:
    """What the picture of ``data`` is drawn from: the timeline, series, units, window and title."""
    names = chosen_series(data, series)
    window = ""
    if start_s is not None or end_s is not None:
        window = f", {start_s or 0:g} to {end_s if end_s is not None else data.duration_s:g} s"
    title = (f"recording {data.path.name}: cart {data.run.get('cart', '?')}, {data.duration_s:.1f} s"
             f"{window}, {len(data.parts)} part(s)")
    if data.problems:
        title += "\n" + "; ".join(data.problems)[:160]
    return {"timeline": data.timeline, "series_names": names, "units": data.units,
            "start_s": start_s if start_s is not None else 0.0,
            "end_s": end_s if end_s is not None else data.duration_s, "title": title}


def recording_figure(data: RecordingData, series: Sequence[str] | None = None,
                     start_s: float | None = None, end_s: float | None = None) -> Any:
    """The picture of ``data`` as a matplotlib figure (what :func:`plot_recording` saves)."""
    return timeline_figure(**_drawing(data, series, start_s, end_s))


def plot_recording(
    data: RecordingData, output: str | Path, series: Sequence[str] | None = None,
    start_s: float | None = None, end_s: float | None = None,
) -> Path:
    """Draw ``data`` to the PNG file ``output``; returns its path."""
    output = Path(output)
    if output.suffix.lower() != ".png":
        raise LadderError(f"-o {str(output)!r}: expected a file name ending in .png")
    drawing = _drawing(data, series, start_s, end_s)
    return draw_timeline(drawing.pop("timeline"), output, drawing.pop("series_names"), **drawing)


def add_plot_command(commands: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """The ``ladder plot`` sub-command."""
    plot = commands.add_parser(
        "plot", help="draw a recording's timeline (PNG; needs matplotlib)",
        description="Draws a recording (ladder run|bench --record FILE.mcap, its rotated parts too) as a "
                    "scenario run's timeline picture.",
    )
    plot.add_argument("recording", help="the recording (FILE.mcap; its parts FILE.0001.mcap ... are read too)")
    plot.add_argument("-o", "--output", metavar="FILE.png", help="the picture (default: the recording's name .png)")
    plot.add_argument("--fields", nargs="+", metavar="SERIES",
                      help="series to draw: field names, SIM:DEVICE.key, loop:LOOP.lateness_ms, patterns")
    plot.add_argument("--start", type=float, metavar="S", help="from S seconds after the loops started")
    plot.add_argument("--end", type=float, metavar="S", help="up to S seconds after the loops started")
    plot.set_defaults(handler=command_plot)


def command_plot(arguments: argparse.Namespace) -> int:
    """Read the recording, print what it holds, draw it."""
    if arguments.start is not None and arguments.end is not None and arguments.end <= arguments.start:
        raise LadderError(f"--end {arguments.end:g} must come after --start {arguments.start:g}")
    path = Path(arguments.recording)
    output = Path(arguments.output) if arguments.output else path.with_suffix(".png")
    data = read_recording(path, start_s=arguments.start, end_s=arguments.end)
    print(data.describe(), flush=True)
    written = plot_recording(data, output, arguments.fields, arguments.start, arguments.end)
    print(f"timeline picture: {written}", flush=True)
    return 0
