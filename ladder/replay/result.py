"""A replay's verdict: which series were compared and how, each one's first divergence, the
report, its JUnit XML and the picture of both runs over each other."""

from __future__ import annotations

import fnmatch
import xml.etree.ElementTree as ElementTree
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ladder.recording.reader import RecordingData
from ladder.replay.compare import (
    TOASTS,
    SeriesComparison,
    ToastComparison,
    Tolerances,
    compare_series,
    compare_toasts,
)
from ladder.replay.runner import ReplayPlan, ReplayRun, recorded_stop_s

#: Device keys compared on a bench recording by default: what the cart commanded its devices.
COMMANDED_KEYS = ("*.commanded_*", "*.controlword", "*.target", "*.target_deg")


def default_series(data: RecordingData, bench: bool) -> list[str]:
    """What a replay compares when ``--compare`` does not say (see the plugin guide):

    - a bench recording: every lower IO field and every commanded value on the devices
      (:data:`COMMANDED_KEYS`), and the toasts;
    - a field recording (real drives, no simulated devices in it): what the cart decided, the
      lower IO and monitor fields whose values are text or true/false (a stop reason, a low
      battery flag), and the toasts; not the physics, which a bench does not have.
    """
    series = data.timeline.series
    if bench:
        chosen = [item["name"] for item in data.fields if item.get("kind") == "lower_io"]
        chosen += sorted(name for name in series if ":" in name and not name.startswith("loop:")
                         and any(fnmatch.fnmatchcase(name, pattern) for pattern in COMMANDED_KEYS))
    else:
        chosen = []
        for item in data.fields:
            values = [value for _, value in series.get(item["name"], []) if value is not None]
            if item.get("kind") in ("lower_io", "monitor") and values \
                    and all(isinstance(value, (str, bool)) for value in values):
                chosen.append(item["name"])
    return [*chosen, TOASTS]


def known_series(data: RecordingData) -> list[str]:
    """Every series a replay can compare: the recording's, in its order (fields first)."""
    names = [item["name"] for item in data.fields]
    return names + [name for name in data.timeline.series if name not in names]


@dataclass
class ReplayResult:
    """A finished replay: the plan, how its run went, and each series' comparison."""

    plan: ReplayPlan
    run: ReplayRun
    replayed: RecordingData | None
    series: list[SeriesComparison] = field(default_factory=list)
    toasts: ToastComparison | None = None
    end_s: float = 0.0
    start_s: float = 0.0  # every loop of both runs had ticked once by then
    plot_path: Path | None = None

    @property
    def error(self) -> str | None:
        return self.run.error

    @property
    def passed(self) -> bool:
        return (self.run.error is None and not self.run.problems and not self.run.interrupted
                and all(item.passed for item in self.series) and (self.toasts is None or self.toasts.passed))

    @property
    def divergences(self) -> list[SeriesComparison]:
        return [item for item in self.series if not item.passed]

    def lines(self) -> list[str]:
        plan = self.plan
        data = plan.recording
        mode = "bench" if plan.bench_recording else "field"
        lines = [f"replay of {data.path} ({mode} recording of cart {data.run.get('cart', '?')}, "
                 f"{plan.duration_s:.1f} s): cart {plan.run.cart_class.__name__} ({plan.run.target}) on "
                 f"{plan.run.config_path}" + (f" with the [config] of scenario {plan.scenario.name!r}"
                                               if plan.scenario is not None and plan.scenario.config_patch else ""),
                 f"  replayed {len(plan.writes)} writes and {len(plan.faults)} faults; "
                 + (f"new run recorded to {self.run.recording_path}" if self.run.kept
                    else "new run not kept (--record FILE.mcap keeps it)")]
        lines += [f"  {note}" for note in plan.notes]
        if self.run.error is not None:
            lines.append(f"  ERROR {self.run.error}")
        lines += [f"  ERROR {problem}" for problem in self.run.problems]
        if self.run.interrupted:
            lines.append("  INTERRUPTED: stopped before its end")
        lines += [f"  {item.describe()}" for item in self.series]
        if self.toasts is not None:
            lines.append(f"  {self.toasts.describe()}")
        if self.passed:
            lines.append(f"PASS replay of {data.path.name}: {len(self.series)} series"
                         + (" and the toasts" if self.toasts is not None else "") + f" agree from {self.start_s:.3f} to {self.end_s:.2f} s")
        else:
            firsts = [(item.first.time, item.series) for item in self.divergences if item.first is not None]
            firsts += [(item_time, TOASTS) for item_time, *_ in [self.toasts.first]] \
                if self.toasts is not None and self.toasts.first is not None else []
            where = ", ".join(f"{name} at {t:.3f} s" for t, name in sorted(firsts))
            failed = len(self.divergences) + (self.toasts is not None and not self.toasts.passed)
            lines.append(f"FAIL replay of {data.path.name}: {failed} of "
                         f"{len(self.series) + (self.toasts is not None)} compared diverged"
                         + (f" (first: {where})" if where else "")
                         + (" ; the run failed" if self.run.error is not None else ""))
        return lines

    def report(self) -> str:
        return "\n".join(self.lines())

    def write_junit(self, path: str | Path) -> None:
        """A JUnit XML report: one test case per compared series (and the toasts, and the run)."""
        data = self.plan.recording
        root = ElementTree.Element("testsuites", name="ladder replay")
        suite = ElementTree.SubElement(root, "testsuite", name=f"replay of {data.path.name}")
        properties = ElementTree.SubElement(suite, "properties")
        for name, value in (("recording", str(data.path)), ("cart", self.plan.run.cart_class.__qualname__),
                            ("config", self.plan.run.config_path or ""), ("replay", str(self.run.recording_path))):
            ElementTree.SubElement(properties, "property", name=name, value=value)
        classname = f"replay.{data.path.stem.replace('.', '_')}"
        cases: list[tuple[str, str | None, str]] = []  # name, failure message, kind
        run_failure = self.run.error or ("; ".join(self.run.problems) if self.run.problems else None)
        if run_failure is None and self.run.interrupted:
            run_failure = "interrupted: stopped before its end"
        cases.append(("run", run_failure, "ReplayRunError"))
        cases += [(item.series, None if item.passed else item.describe(), "Divergence") for item in self.series]
        if self.toasts is not None:
            cases.append((TOASTS, None if self.toasts.passed else self.toasts.describe(), "Divergence"))
        for name, failure, kind in cases:
            case = ElementTree.SubElement(suite, "testcase", classname=classname, name=name)
            if failure is not None:
                ElementTree.SubElement(case, "failure", message=failure, type=kind).text = failure
        failures = sum(failure is not None for _, failure, _ in cases)
        for element in (root, suite):
            element.set("tests", str(len(cases)))
            element.set("failures", str(failures))
            element.set("errors", "0")
        ElementTree.SubElement(suite, "system-out").text = self.report()
        tree = ElementTree.ElementTree(root)
        ElementTree.indent(tree)
        tree.write(str(path), encoding="utf-8", xml_declaration=True)

    def write_plot(self, path: str | Path) -> Path:
        """Both runs over each other (PNG): the recording's series as recorded, the replay's as
        ``(replay) NAME`` in the same panel; each compared series' verdict as a bar, red from its
        first divergence on, with a dot at it."""
        from ladder.scenario.expectations import ExpectationResult
        from ladder.scenario.model import Expectation
        from ladder.scenario.plot import FAIL_COLOUR, PASS_COLOUR, draw_timeline
        from ladder.scenario.timeline import Timeline

        old = self.plan.recording.timeline
        new = self.replayed.timeline if self.replayed is not None else Timeline()
        merged = Timeline(duration_s=self.end_s)
        units = dict(self.plan.recording.units)
        names = []
        for item in self.series:
            replay_name = f"(replay) {item.series}"
            for t, value in old.series.get(item.series, []):
                merged.add_sample(item.series, t, value)
            for t, value in new.series.get(item.series, []):
                merged.add_sample(replay_name, t, value)
            units[replay_name] = units.get(item.series, "")
            names += [item.series, replay_name]
        for event in old.events:
            merged.add_event(event)
        for toast in old.toasts:
            merged.add_toast(toast.time, toast.text, toast.level, toast.loop)
        for toast in new.toasts:
            merged.add_toast(toast.time, f"(replay) {toast.text}", toast.level, toast.loop)
        verdicts = []
        for number, item in enumerate(self.series, start=1):
            expectation = Expectation(number, 1, "device" if ":" in item.series else "field", item.series,
                                      "throughout", label=item.describe())
            first = item.first
            window = (first.time, max(item.last_time or first.time, first.time + 0.05)) if first else (0.0, self.end_s)
            verdicts.append(ExpectationResult(expectation, item.passed, first.recorded if first else None,
                                              first.time if first else None, window, item.describe()))
        diverged = [item.series for item in self.divergences]
        title = (f"replay of {self.plan.recording.path.name} on {self.plan.run.cart_class.__name__}\n"
                 + ("PASS: the runs agree" if self.passed else
                    f"FAIL: {', '.join(diverged) or 'the run'}"
                    + ("" if self.toasts is None or self.toasts.passed else " and the toasts")
                    + " diverged"))
        self.plot_path = draw_timeline(merged, Path(path), names, units=units, end_s=self.end_s, title=title,
                                       title_colour=PASS_COLOUR if self.passed else FAIL_COLOUR,
                                       expectations=verdicts)
        return self.plot_path


def compare_runs(plan: ReplayPlan, run: ReplayRun, replayed: RecordingData | None, series: list[str],
                 tolerances: Tolerances) -> ReplayResult:
    """Compare the replayed run with the recorded one, series by series (``toasts`` for the
    toasts), up to the earlier of the two runs' loops stopping."""
    result = ReplayResult(plan, run, replayed)
    if replayed is None:
        return result
    old, new = plan.recording.timeline, replayed.timeline
    result.end_s = min(recorded_stop_s(plan.recording), recorded_stop_s(replayed))
    first_ticks = [ticks.times[0] for data in (plan.recording, replayed) for ticks in data.loops.values() if ticks.times]
    result.start_s = max(first_ticks, default=0.0)
    for name in series:
        if name == TOASTS:
            tolerance = tolerances.for_series(TOASTS)
            result.toasts = compare_toasts([(toast.time, toast.text) for toast in old.toasts],
                                           [(toast.time, toast.text) for toast in new.toasts],
                                           tolerance.time_s, result.end_s)
            continue
        result.series.append(compare_series(name, old.series.get(name, []), new.series.get(name, []),
                                            tolerances.for_series(name), result.end_s, result.start_s))
    return result


def replay_recording(path: str | Path, *, cart: str | None = None, config: str | None = None,
                     record: Any = None, compare: list[str] | None = None, tolerances: Tolerances | None = None,
                     stop: Any = None) -> ReplayResult:
    """Replay the recording at ``path`` and compare (the API of ``ladder replay``): ``cart`` and
    ``config`` as its options, ``record`` where the new run goes (a ``FILE.mcap`` or
    ``RecordingSettings``; default a temporary file), ``compare`` the series (default
    :func:`default_series`), ``tolerances`` per series."""
    import tempfile

    from ladder.recording import RecordingSettings, read_recording
    from ladder.replay.compare import check_tolerance_patterns, resolve_series
    from ladder.replay.runner import plan_replay, run_replay

    plan = plan_replay(path, cart=cart, config=config)
    defaults = default_series(plan.recording, plan.bench_recording)
    series = resolve_series(compare, known_series(plan.recording), defaults) if compare else defaults
    tolerances = tolerances or Tolerances()
    check_tolerance_patterns(tolerances, series)
    with tempfile.TemporaryDirectory(prefix="ladder-replay-") as folder:
        if record is None:
            settings = RecordingSettings(Path(folder) / "replay.mcap")
        elif isinstance(record, RecordingSettings):
            settings = record
        else:
            settings = RecordingSettings(Path(record))
        run = run_replay(plan, settings, stop)
        run.kept = record is not None
        replayed = read_recording(settings.path) if settings.path.exists() else None
    return compare_runs(plan, run, replayed, series, tolerances)
