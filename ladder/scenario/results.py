"""What a scenario run leaves: each step's report and the run's result (verdict, report, picture)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ladder.fields import fields_of
from ladder.scenario.expectations import ExpectationResult
from ladder.scenario.model import Scenario, Step
from ladder.scenario.timeline import Timeline


def failed_places(numbers: list[int]) -> str:
    """``step 2, 4`` and ``after shutdown`` (step 0) for a verdict line."""
    steps = [str(number) for number in numbers if number]
    parts = [f"step {', '.join(steps)}"] if steps else []
    if 0 in numbers:
        parts.append("after shutdown")
    return "; ".join(parts)


@dataclass
class StepReport:
    """What one step did: when it ran, what it did, what went wrong."""

    step: Step
    ran_at_s: float | None = None
    errors: list[str] = field(default_factory=list)

    def describe(self) -> str:
        when = f"at {self.ran_at_s:.3f} s" if self.ran_at_s is not None else f"due at {self.step.at_s:g} s, never ran"
        name = f" ({self.step.name})" if self.step.name else ""
        actions = self.step.describe_actions() or "expectations only"
        text = f"step {self.step.number}{name} {when}: {actions}"
        if self.step.drawn:
            text += f" [time drawn with seed: {self.step.at_s:g} s]"
        for error in self.errors:
            text += f"\n  step {self.step.number} ERROR {error}"
        return text


@dataclass
class ScenarioResult:
    """A finished run: every expectation's judgement, each step's report, the timeline."""

    scenario: Scenario
    timeline: Timeline
    expectations: list[ExpectationResult] = field(default_factory=list)
    steps: list[StepReport] = field(default_factory=list)
    error: str | None = None  # the run itself failed (simulators, init(), an unclean stop)
    wall_s: float = 0.0
    plot_path: Path | None = None
    recording: Any = None  # what ``record=`` wrote (a ladder.recording.RecordingReport)
    interrupted: bool = False  # stopped before its end (Ctrl-C, SIGTERM): what ran is judged, it did not pass

    @property
    def seed(self) -> int:
        return self.scenario.seed

    @property
    def not_run(self) -> list[StepReport]:
        """The steps that never ran (the run failed or was interrupted before their time)."""
        return [report for report in self.steps if report.ran_at_s is None]

    @property
    def passed(self) -> bool:
        """Every step ran, none failed, every expectation held, and the run itself did not fail."""
        return (self.error is None and not self.interrupted and not self.not_run
                and not any(report.errors for report in self.steps)
                and all(result.passed for result in self.expectations))

    @property
    def failures(self) -> list[ExpectationResult]:
        """The expectations that did not hold."""
        return [result for result in self.expectations if not result.passed]

    @property
    def failed_steps(self) -> list[int]:
        """Numbers of the steps with a failed expectation or an error, in order."""
        numbers = {result.step for result in self.failures}
        numbers |= {report.step.number for report in self.steps if report.errors or report.ran_at_s is None}
        return sorted(numbers)

    def lines(self) -> list[str]:
        """The verdict, step by step: what each step did, then each of its expectations."""
        scenario = self.scenario
        lines = [f"scenario {scenario.name!r} ({scenario.source}) seed {scenario.seed}, cart "
                 f"{getattr(scenario.cart_class, '__name__', scenario.cart_target)}, {scenario.duration_s:g} s"]
        by_step: dict[int, list[ExpectationResult]] = {}
        for result in self.expectations:
            by_step.setdefault(result.step, []).append(result)
        for report in self.steps:
            lines.append("  " + report.describe().replace("\n", "\n  "))
            for result in by_step.get(report.step.number, []):
                lines.append("  " + result.describe())
        if by_step.get(0):
            lines.append("  after shutdown(): the devices and fields as the cart's shutdown() left them")
            lines += ["  " + result.describe() for result in by_step[0]]
        if self.error is not None:
            lines.append(f"  ERROR {self.error}")
        if self.interrupted:
            lines.append("  INTERRUPTED: stopped before its end; what ran is judged above")
        if self.not_run:
            lines.append(f"  NOT RUN: step {', '.join(str(report.step.number) for report in self.not_run)}")
        verdict = "PASS" if self.passed else ("FAIL (interrupted)" if self.interrupted else "FAIL")
        counts = f"{sum(r.passed for r in self.expectations)}/{len(self.expectations)} expectations held"
        failed = f", failed at {failed_places(self.failed_steps)}" if self.failed_steps else ""
        lines.append(f"{verdict} {scenario.name} ({counts}{failed}; seed {scenario.seed}; {self.wall_s:.1f} s)")
        return lines

    def report(self) -> str:
        return "\n".join(self.lines())

    def write_plot(self, path: str | Path) -> Path:
        """Draw the timeline picture (PNG) to ``path``, a .png file or a folder for
        ``<scenario file name>.png`` (see :mod:`ladder.scenario.plot`)."""
        from ladder.scenario.plot import FAIL_COLOUR, PASS_COLOUR, chosen_series, draw_timeline

        scenario = self.scenario
        path = Path(path)
        if path.suffix.lower() != ".png":
            path.mkdir(parents=True, exist_ok=True)
            path = path / (Path(scenario.source).name.removesuffix(".toml").removesuffix(".scenario") + ".png")
        verdict = "PASS" if self.passed else f"FAIL at {failed_places(self.failed_steps)}"
        held = sum(item.passed for item in self.expectations)
        self.plot_path = draw_timeline(
            self.timeline, path, chosen_series(scenario),
            units={**getattr(scenario.vocabulary, "units", dict)(),
                   **{field.name: field.unit for field in fields_of(scenario.cart_class)}},
            end_s=scenario.duration_s,
            title=f"{scenario.name}\n{verdict}: {held}/{len(self.expectations)} expectations held; "
                  f"seed {scenario.seed}",
            title_colour=PASS_COLOUR if self.passed else FAIL_COLOUR,
            expectations=self.expectations,
        )
        return self.plot_path
