"""The timeline picture of a run (PNG, matplotlib): what happened, and where each expectation
was judged.

Top strip: faults as shaded spans (across every panel too), writes and toasts as marks with
their text (a label that would cover another goes to the next free row, or is left out and
counted), toast and loop expectations as bars. Below, one panel per unit: the cart's fields by
their unit, the devices' keys by theirs (the bench's ``units``, else what the key's name says:
velocities in rpm, ``*_deg`` in deg), so a value in degrees never shares the rpm axis; loop
timing on its own; then one panel of state bands: each true/false or text series (a field such
as ``low_battery`` or ``stop_reason``, a drive's ``cia402_state``) a row of bands, one colour per
distinct value, each value labelled. Each expectation's window is a bar under its series'
panel, green when it held, red when not, with a dot where the value it reports was seen.

Series: ``[scenario] plot`` when given, else the cart's upper IO numbers, the lower IO numbers
in the same units (commands and what the loops measure of them), the lower IO true/false and
text fields, and the devices' commanded velocity and drive state; the series of every
expectation are added.

:func:`draw_timeline` draws any :class:`~ladder.scenario.timeline.Timeline` this way (``ladder
plot`` draws a recording with it, ``ladder.recording.plot``); :func:`timeline_figure` gives the
figure itself. ``loop:NAME.KEY`` series (a loop's tick timing) get a panel of their own.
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
        series += [field.name for field in fields_of(scenario.cart_class)
                   if field.kind is FieldKind.LOWER_IO and type(field.default) in (bool, str)]
        if scenario.vocabulary is not None:
            series += scenario.vocabulary.default_series()
    for expectation in scenario.expectations:
        if expectation.subject in ("field", "device") and expectation.series not in series:
            series.append(expectation.series)
    return series


STATES_PANEL = "states"
#: Units of device keys by how the bench names them, for keys a ``units`` mapping does not give.
_KEY_UNIT_SUFFIXES = (("velocity", "rpm"), ("_rpm", "rpm"), ("_deg", "deg"), ("_ms", "ms"), ("voltage", "V"),
                      ("state_of_charge", "%"))


#: Spellings of one unit, drawn on one panel under the first name.
_SAME_UNIT = {"°": "deg", "degree": "deg", "degrees": "deg", "rad/s": "rad/s", "RPM": "rpm", "r/min": "rpm"}


def device_key_unit(key: str) -> str:
    """The unit a device key's name says (``commanded_velocity``: rpm, ``position_deg``: deg), or ""."""
    for suffix, unit in _KEY_UNIT_SUFFIXES:
        if key.endswith(suffix):
            return unit
    return ""


def panel_of(series: str, samples: list[tuple[float, Any]], units: Mapping[str, str]) -> str | None:
    """Which panel a series goes in: "states" for true/false and text (drawn as bands), a loop
    timing panel, else one panel per unit (``units``: series -> unit; a device key's own name
    says its unit where ``units`` does not); None for a series with no value at all."""
    values = [value for _, value in samples if value is not None]  # None: unknown, a gap
    if not values:
        return None
    if not all(isinstance(value, (int, float)) and not isinstance(value, bool) for value in values):
        return STATES_PANEL
    if series.startswith("loop:"):
        key = series.rpartition(".")[2]
        return f"loops: {key.removesuffix('_ms')} (ms)" if key.endswith("_ms") else f"loops: {key}"
    key = series.rpartition(".")[2] if ":" in series else series
    unit = units.get(series) or (device_key_unit(key) if ":" in series else "")
    if unit:
        return _SAME_UNIT.get(unit, unit)
    return f"devices: {key}" if ":" in series else "cart fields (no unit)"


def _value_text(value: Any) -> str:
    return "unknown" if value is None else str(value).lower() if isinstance(value, bool) else str(value)


def state_runs(samples: list[tuple[float, Any]], end: float) -> list[tuple[float, float, Any]]:
    """The samples as runs of one value: ``(start, stop, value)``, each to the next change (the last to ``end``)."""
    runs: list[tuple[float, float, Any]] = []
    for t, value in samples:
        if runs and runs[-1][2] == value and type(runs[-1][2]) is type(value):
            continue
        if runs:
            runs[-1] = (runs[-1][0], t, runs[-1][2])
        runs.append((t, max(t, end), value))
    return runs


def _draw_bands(axis: Any, rows: list[tuple[str, list[tuple[float, Any]]]], end: float, start_s: float) -> None:
    """Each series a row of bands, one colour per distinct value, each value labelled once on its widest run."""
    palette = ["#4c78a8", "#f58518", "#54a24b", "#e45756", "#72b7b2", "#eeca3b", "#b279a2", "#ff9da6",
               "#9d755d", "#bab0ac"]
    for row, (series, samples) in enumerate(rows):
        runs = state_runs(samples, end)
        colours: dict[str, str] = {}
        widest: dict[str, tuple[float, float]] = {}
        for run_start, run_stop, value in runs:
            text = _value_text(value)
            if value is None:
                colour = "#ffffff"
            else:
                colour = colours.setdefault(text, "#2e9e44" if value is True else "#dddddd" if value is False
                                            else palette[len(colours) % len(palette)])
            band = axis.broken_barh([(run_start, max(run_stop - run_start, 1e-6))], (row + 0.1, 0.8),
                                    facecolors=colour, edgecolors="#888888", linewidth=0.4, alpha=0.8)
            band.set_gid(f"state-band {series}={text}")
            visible_start = max(run_start, start_s)
            if run_stop - visible_start > widest.get(text, (0.0, -1.0))[1] - widest.get(text, (0.0, -1.0))[0]:
                widest[text] = (visible_start, run_stop)
        for text, (run_start, run_stop) in widest.items():
            label = axis.text((run_start + run_stop) / 2, row + 0.5, text, fontsize=6.5, ha="center", va="center",
                              clip_on=True)
            label.set_gid(f"state-label {series}={text}")
    axis.set_yticks([row + 0.5 for row in range(len(rows))], [series for series, _ in rows], fontsize=7)
    axis.set_ylim(0, max(1, len(rows)))


def _thin_labels(figure: Any, labels: list[Any], lanes: Sequence[float]) -> int:
    """Put each label (in time order) in the first lane where it overlaps no other; hide those
    that fit none. Returns how many were hidden."""
    renderer = figure.canvas.get_renderer()
    placed: list[list[Any]] = [[] for _ in lanes]
    hidden = 0
    for label in labels:
        for lane, boxes in zip(lanes, placed):
            label.set_y(lane)
            box = label.get_window_extent(renderer).expanded(1.02, 1.0)
            if not any(box.overlaps(other) for other in boxes):
                boxes.append(box)
                break
        else:
            label.set_visible(False)
            hidden += 1
    return hidden


WRITE_LANES = (0.66, 0.56, 0.46)
TOAST_LANES = (0.31, 0.21, 0.11)


def timeline_figure(
    timeline: Timeline,
    series_names: Sequence[str],
    *,
    units: Mapping[str, str],
    end_s: float,
    title: str,
    title_colour: str = "black",
    expectations: Sequence[ExpectationResult] = (),
    start_s: float = 0.0,
) -> Any:
    """The timeline picture as a matplotlib figure, laid out (see :func:`draw_timeline`)."""
    pyplot = _matplotlib()
    panels: dict[str, list[str]] = {}
    for series in series_names:
        panel = panel_of(series, timeline.series.get(series, []), units)
        if panel is not None:
            panels.setdefault(panel, []).append(series)
    if STATES_PANEL in panels:  # the states last, above the time axis
        panels[STATES_PANEL] = panels.pop(STATES_PANEL)
    panel_of_series = {series: panel for panel, names in panels.items() for series in names}
    names = list(panels)
    heights = [1.5] + [2.2 if name != STATES_PANEL else 0.5 + 0.35 * len(panels[name]) for name in names]
    figure, axes = pyplot.subplots(len(names) + 1, 1, sharex=True, figsize=(13, 1.2 + sum(heights) * 1.1),
                                   gridspec_kw={"height_ratios": heights}, squeeze=False)
    axes = list(axes[:, 0])
    strip, data_axes = axes[0], dict(zip(names, axes[1:]))
    end = max(end_s, start_s + 1e-3)
    strip_x = strip.get_xaxis_transform()

    # Faults: spans across every panel, named in the strip.
    spans = timeline.fault_spans()
    for index, span in enumerate(spans):
        width = span.end - span.start if span.end is not None else 0.0
        for axis in axes:
            if width > 0:
                axis.axvspan(span.start, span.end, color=FAULT_COLOUR, alpha=0.15, linewidth=0)
            else:
                axis.axvline(span.start, color=FAULT_COLOUR, linewidth=1.5, alpha=0.8)
        strip.text(span.start, 0.97 - 0.09 * (index % 3), f" {span.kind} {span.device} (step {span.step})",
                   transform=strip_x, fontsize=7.5, va="top", color="#a05a00")
    # Writes and toasts: marks in the strip, their labels thinned so none covers another.
    write_labels = []
    for event in sorted(timeline.events, key=lambda event: event.time):
        if event.kind == "set":
            strip.plot([event.time], [0.72], marker="v", color=SET_COLOUR, markersize=6, transform=strip_x)
            label = strip.text(event.time, WRITE_LANES[0], " " + textwrap.shorten(event.text, 38), fontsize=6.5,
                               color=SET_COLOUR, transform=strip_x, va="top")
            label.set_gid("write-label")
            write_labels.append(label)
        elif event.kind == "error":
            strip.plot([event.time], [0.5], marker="X", color=FAIL_COLOUR, markersize=8, transform=strip_x)
    toast_labels = []
    for toast in timeline.toasts:
        colour = FAIL_COLOUR if toast.level == "error" else "#c77c02" if toast.level == "warning" else TOAST_COLOUR
        strip.plot([toast.time], [0.37], marker="o", color=colour, markersize=4, transform=strip_x)
        label = strip.text(toast.time, TOAST_LANES[0], " " + textwrap.shorten(toast.text, 34), fontsize=6.5,
                           color=colour, transform=strip_x, va="top")
        label.set_gid("toast-label")
        toast_labels.append(label)
        for axis in data_axes.values():
            axis.axvline(toast.time, color=colour, linewidth=0.6, linestyle=":", alpha=0.7)
    strip.set_yticks([])
    strip.set_ylim(0, 1)
    strip.set_ylabel("faults\nwrites\ntoasts", fontsize=8)

    # Values.
    for name, axis in data_axes.items():
        panel_series = panels[name]
        if name == STATES_PANEL:
            _draw_bands(axis, [(series, timeline.series.get(series, [])) for series in panel_series], end, start_s)
        else:
            for series in panel_series:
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
            numeric = isinstance(result_item.seen, (int, float)) and not isinstance(result_item.seen, bool)
            if numeric and axis is not strip and panel_of_series.get(expectation.series) != STATES_PANEL:
                axis.plot([result_item.seen_at_s], [result_item.seen], marker="o", markersize=6,
                          markerfacecolor="none", markeredgecolor=colour, markeredgewidth=1.5)
            else:
                axis.plot([result_item.seen_at_s], [level], marker="o", markersize=5, color=colour,
                          transform=axis.get_xaxis_transform())

    axes[-1].set_xlim(start_s, end)
    axes[-1].set_xlabel("seconds since the loops started")
    figure.suptitle(title, fontsize=10, color=title_colour)
    figure.tight_layout(rect=(0, 0, 1, 0.97))
    hidden_writes = _thin_labels(figure, write_labels, WRITE_LANES)
    hidden_toasts = _thin_labels(figure, toast_labels, TOAST_LANES)
    if hidden_writes or hidden_toasts:
        strip.text(1.0, 1.02, f"labels not shown (too close to others): {hidden_writes} write(s), "
                              f"{hidden_toasts} toast(s)", transform=strip.transAxes, fontsize=6.5, ha="right",
                   va="bottom", color=TOAST_COLOUR)
    return figure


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
    panel per unit for the numbers of ``series_names`` (``units``: series name -> unit, fields
    and device keys) and one of bands for true/false and text values, and each expectation's
    window; the time axis from ``start_s`` to ``end_s``."""
    figure = timeline_figure(timeline, series_names, units=units, end_s=end_s, title=title,
                             title_colour=title_colour, expectations=expectations, start_s=start_s)
    figure.savefig(path, dpi=100)
    _matplotlib().close(figure)
    return path
