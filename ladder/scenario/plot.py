"""The timeline picture of a run (PNG, matplotlib): what happened, and where each expectation
was judged.

Top strip: faults as shaded spans (across every panel too), toasts as marks with their text,
toast and loop expectations as bars. Below, one panel per kind of value: the cart's fields by
unit, each device key on its own (velocities in rpm), true/false values as steps. Each
expectation's window is a bar under its series' panel, green when it held, red when not, with a
dot where the value it reports was seen.

Series: ``[scenario] plot`` when given, else the cart's upper IO numbers and the lower IO numbers
in the same units (commands and what the loops measure of them) and the devices' commanded
velocity; the series of every expectation are added.

:func:`draw_timeline` draws any :class:`~ladder.scenario.timeline.Timeline` this way (``ladder
plot`` draws a recording with it, ``ladder.recording.plot``); ``loop:NAME.KEY`` series (a loop's
tick timing) get a panel of their own.
"""

from __future__ import annotations

import math
import textwrap
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ladder.errors import LadderError
from ladder.fields import FieldKind, fields_of

if TYPE_CHECKING:
    from ladder.scenario.expectations import ExpectationResult
    from ladder.scenario.model import Scenario
    from ladder.scenario.timeline import Timeline

PASS_COLOUR = "#2e9e44"
FAIL_COLOUR = "#d62728"
FAULT_COLOUR = "#ff9f1c"
TOAST_COLOUR = "#5b5b5b"
SET_COLOUR = "#1f77b4"


def _matplotlib() -> Any:
    try:
        import matplotlib
    except ImportError:
        raise LadderError("the timeline picture needs matplotlib, which is not installed: "
                          "pip install 'ladder[plot]' (or pip install matplotlib)") from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as pyplot

    return pyplot


def chosen_series(scenario: Scenario) -> list[str]:
    """The series a scenario's picture shows (see the module docstring)."""
    if scenario.plot:
        series = list(scenario.plot)
    else:
        numbers = [field for field in fields_of(scenario.cart_class) if type(field.default) is float]
        commanded_units = {field.unit for field in numbers if field.kind is FieldKind.UPPER_IO}
        series = [field.name for field in numbers if field.kind is FieldKind.UPPER_IO
                  or (field.kind is FieldKind.LOWER_IO and field.unit in commanded_units)]
        if scenario.vocabulary is not None:
            series += scenario.vocabulary.default_series()
    for expectation in scenario.expectations:
        if expectation.subject in ("field", "device") and expectation.series not in series:
            series.append(expectation.series)
    return series


def panel_of(series: str, samples: list[tuple[float, Any]], units: Mapping[str, str]) -> str | None:
    """Which panel a series goes in: by field unit, device key, loop timing, or "states" for
    booleans; None for text (not drawn)."""
    values = [value for _, value in samples if value is not None]  # None: unknown, a gap
    if values and all(isinstance(value, bool) for value in values):
        return "states (true / false)"
    if not values or not all(isinstance(value, (int, float)) for value in values):
        return None  # text: not drawn
    if series.startswith("loop:"):
        key = series.rpartition(".")[2]
        return f"loops: {key.removesuffix('_ms')} (ms)" if key.endswith("_ms") else f"loops: {key}"
    if ":" in series:
        key = series.rpartition(".")[2]
        return f"devices: {key}" + (" (rpm)" if key.endswith("velocity") else "")
    unit = units.get(series, "")
    return f"cart fields ({unit})" if unit else "cart fields"


def draw_timeline(
    timeline: Timeline,
    path: Path,
    series_names: Sequence[str],
    *,
    units: Mapping[str, str],
    end_s: float,
    title: str,
    title_colour: str = "black",
    expectations: Sequence[ExpectationResult] = (),
    start_s: float = 0.0,
) -> Path:
    """Draw ``timeline`` to the PNG file ``path``: the strip of faults, writes and toasts, a
    panel per kind of value for ``series_names`` (``units``: field name -> unit), and each
    expectation's window; the time axis from ``start_s`` to ``end_s``."""
    pyplot = _matplotlib()
    panels: dict[str, list[str]] = {}
    for series in series_names:
        panel = panel_of(series, timeline.series.get(series, []), units)
        if panel is not None:
            panels.setdefault(panel, []).append(series)
    panel_of_series = {series: panel for panel, names in panels.items() for series in names}
    names = list(panels)
    heights = [1.3] + [2.2 if not name.startswith("states") else 0.5 + 0.35 * len(panels[name]) for name in names]
    figure, axes = pyplot.subplots(len(names) + 1, 1, sharex=True, figsize=(13, 1.2 + sum(heights) * 1.1),
                                   gridspec_kw={"height_ratios": heights})
    if len(names) == 0:
        axes = [axes]
    strip, data_axes = axes[0], dict(zip(names, axes[1:]))
    end = max(end_s, start_s + 1e-3)

    # Faults: spans across every panel, named in the strip.
    spans = timeline.fault_spans()
    for index, span in enumerate(spans):
        width = span.end - span.start if span.end is not None else 0.0
        for axis in axes:
            if width > 0:
                axis.axvspan(span.start, span.end, color=FAULT_COLOUR, alpha=0.15, linewidth=0)
            else:
                axis.axvline(span.start, color=FAULT_COLOUR, linewidth=1.5, alpha=0.8)
        strip.text(span.start, 0.97 - 0.13 * (index % 3), f" {span.kind} {span.device} (step {span.step})",
                   transform=strip.get_xaxis_transform(), fontsize=7.5, va="top", color="#a05a00")
    # Writes and toasts: marks in the strip.
    for event in timeline.events:
        if event.kind == "set":
            strip.plot([event.time], [0.48], marker="v", color=SET_COLOUR, markersize=6,
                       transform=strip.get_xaxis_transform())
            strip.text(event.time, 0.40, " " + textwrap.shorten(event.text, 38), fontsize=6.5, color=SET_COLOUR,
                       transform=strip.get_xaxis_transform(), va="top")
        elif event.kind == "error":
            strip.plot([event.time], [0.5], marker="X", color=FAIL_COLOUR, markersize=8,
                       transform=strip.get_xaxis_transform())
    for index, toast in enumerate(timeline.toasts):
        colour = FAIL_COLOUR if toast.level == "error" else "#c77c02" if toast.level == "warning" else TOAST_COLOUR
        strip.plot([toast.time], [0.18], marker="o", color=colour, markersize=4, transform=strip.get_xaxis_transform())
        strip.text(toast.time, 0.27 - 0.09 * (index % 2), " " + textwrap.shorten(toast.text, 34), fontsize=6.5,
                   color=colour, transform=strip.get_xaxis_transform(), va="top")
        for axis in data_axes.values():
            axis.axvline(toast.time, color=colour, linewidth=0.6, linestyle=":", alpha=0.7)
    strip.set_yticks([])
    strip.set_ylabel("faults\nwrites\ntoasts", fontsize=8)

    # Values.
    for name, axis in data_axes.items():
        series_names = panels[name]
        if name.startswith("states"):
            for row, series in enumerate(series_names):
                samples = timeline.series.get(series, [])
                times = [t for t, _ in samples]
                values = [math.nan if value is None else row + (0.7 if value else 0.0) for _, value in samples]
                axis.step(times, values, where="post", linewidth=1.4, label=series)
            axis.set_yticks([row + 0.35 for row in range(len(series_names))], series_names, fontsize=7)
            axis.set_ylim(-0.3, len(series_names) + 0.1)
        else:
            for series in series_names:
                samples = timeline.series.get(series, [])
                values = [math.nan if value is None else value for _, value in samples]  # a gap where unknown
                axis.step([t for t, _ in samples], values, where="post", linewidth=1.3, label=series)
            axis.legend(loc="upper right", fontsize=7, ncol=2, framealpha=0.85)
            axis.grid(alpha=0.25)
        axis.set_ylabel(textwrap.fill(name, 16), fontsize=8)

    # Expectation windows: a bar under the panel of its series (toasts and loops in the strip).
    for result_item in expectations:
        expectation = result_item.expectation
        colour = PASS_COLOUR if result_item.passed else FAIL_COLOUR
        axis = data_axes.get(panel_of_series.get(expectation.series, ""), strip)
        start, stop = result_item.window
        level = 0.02 + 0.055 * ((expectation.step * 3 + expectation.number) % 4)
        if stop - start < end / 400:  # an instant (loop statistics at the end): a mark
            axis.plot([stop], [level + 0.02], marker="D", color=colour, markersize=5, transform=axis.get_xaxis_transform())
        else:
            axis.plot([start, stop], [level, level], color=colour, linewidth=4, solid_capstyle="butt",
                      transform=axis.get_xaxis_transform(), alpha=0.85)
        axis.text(start, level + 0.015, f"s{expectation.step}", fontsize=6, color=colour,
                  transform=axis.get_xaxis_transform())
        if result_item.seen_at_s is not None and expectation.mode != "at_end":
            if isinstance(result_item.seen, (int, float)) and not isinstance(result_item.seen, bool) and axis is not strip:
                axis.plot([result_item.seen_at_s], [result_item.seen], marker="o", markersize=6,
                          markerfacecolor="none", markeredgecolor=colour, markeredgewidth=1.5)
            else:
                axis.plot([result_item.seen_at_s], [level], marker="o", markersize=5, color=colour,
                          transform=axis.get_xaxis_transform())

    axes[-1].set_xlim(start_s, end)
    axes[-1].set_xlabel("seconds since the loops started")
    figure.suptitle(title, fontsize=10, color=title_colour)
    figure.tight_layout(rect=(0, 0, 1, 0.97))
    figure.savefig(path, dpi=100)
    pyplot.close(figure)
    return path
