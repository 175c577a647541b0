"""A pytest plugin (entry point ``pytest11``): every ``*.scenario.toml`` file is a test item.

``pytest carts/scenarios`` (or a plugin author's own folder) runs each scenario as a test named
by the scenario's name (a file with a ``[table]``: one test per row, ``NAME[ROW NAME]``); a failed one lists its failed expectations (step, expectation, the value
seen and when). Each item gets a timeout of its ``duration_s`` plus a margin for starting and
stopping. Options: ``--scenario-plot DIR`` writes each run's timeline picture there,
``--scenario-seed N`` replays every scenario with seed N.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from ladder.configfile import read_toml
from ladder.errors import LadderError
from ladder.scenario.model import MAX_DURATION_S, SCENARIO_SUFFIX, table_rows
from ladder.scenario.results import ScenarioResult
from ladder.scenario.runner import RUN_MARGIN_S, run_scenario


def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("ladder scenarios")
    group.addoption("--scenario-plot", metavar="DIR", default=None,
                    help="write each scenario's timeline picture (PNG) into DIR")
    group.addoption("--scenario-seed", metavar="N", type=int, default=None,
                    help="run every scenario with this seed (replay a failure)")


def pytest_collect_file(file_path: Path, parent: pytest.Collector) -> pytest.Collector | None:
    if file_path.name.endswith(SCENARIO_SUFFIX):
        return ScenarioFile.from_parent(parent, path=file_path)
    return None


class ScenarioFailed(Exception):
    """A scenario ran and some expectation did not hold (or a step or the run failed)."""

    def __init__(self, result: ScenarioResult) -> None:
        super().__init__(result.scenario.name)
        self.result = result


class ScenarioFile(pytest.File):
    """One scenario file: one item named by the scenario's name, or one per row of its table."""

    def collect(self) -> Any:
        name = self.path.name.removesuffix(SCENARIO_SUFFIX)
        duration_s = 0.0
        rows: list[str] = []
        try:
            raw = read_toml(str(self.path))
            try:
                rows = table_rows(raw, str(self.path))
            except LadderError:
                rows = []  # a bad table: the one item fails when it runs, saying what is wrong
            head = raw.get("scenario", {})
            if isinstance(head, dict):
                name = head.get("name", name) if isinstance(head.get("name"), str) and head["name"].strip() else name
                duration = head.get("duration_s")
                if (isinstance(duration, (int, float)) and not isinstance(duration, bool)
                        and 0 < duration <= MAX_DURATION_S):
                    duration_s = float(duration)
        except (LadderError, RecursionError, ValueError, OSError):
            pass  # a bad file: its item fails when it runs, with the file named in the message
        if not rows:
            item = ScenarioItem.from_parent(self, name=name)
            item.add_marker(pytest.mark.timeout(duration_s + RUN_MARGIN_S))
            yield item
            return
        for number, row_name in enumerate(rows, start=1):
            item = ScenarioItem.from_parent(self, name=f"{name}[{row_name}]")
            item.row = number
            item.add_marker(pytest.mark.timeout(duration_s + RUN_MARGIN_S))
            yield item


class ScenarioItem(pytest.Item):
    """Runs the scenario file with :func:`run_scenario`."""

    result: ScenarioResult | None = None
    row: int | None = None  # the row of the file's [table] this item runs

    def runtest(self) -> None:
        options = self.config.option
        plot_dir = getattr(options, "scenario_plot", None)
        plot = None
        if plot_dir:
            Path(plot_dir).mkdir(parents=True, exist_ok=True)
            row = "" if self.row is None else f"-row{self.row}"
            plot = Path(plot_dir) / (self.path.name.removesuffix(SCENARIO_SUFFIX) + row + ".png")
        self.result = run_scenario(self.path, seed=getattr(options, "scenario_seed", None), plot=plot, row=self.row)
        self.add_report_section("call", "scenario", self.result.report())
        if not self.result.passed:
            raise ScenarioFailed(self.result)

    def repr_failure(self, excinfo: pytest.ExceptionInfo[BaseException], style: Any = None) -> str:
        error = excinfo.value
        if isinstance(error, LadderError):  # a bad scenario file (ScenarioError) or a cart's own error
            return f"bad scenario: {error}"
        if isinstance(error, ScenarioFailed):
            result = error.result
            lines = [f"scenario {result.scenario.name!r} failed (seed {result.seed}; replay with "
                     f"--scenario-seed {result.seed}):"]
            if result.error is not None:
                lines.append(f"  run: {result.error}")
            for report in result.steps:
                lines += [f"  step {report.step.number}: {message}" for message in report.errors]
            lines += [f"  {failure.describe()}" for failure in result.failures]
            return "\n".join(lines)
        return str(super().repr_failure(excinfo))

    def reportinfo(self) -> tuple[Path, int, str]:
        return self.path, 0, f"scenario: {self.name}"
