"""HIL scenarios: scripted writes, faults and expectations on the bench, judged after the run.

``load_scenario(path)`` reads and checks a ``*.scenario.toml`` file (:mod:`ladder.scenario.model`
describes the format); ``run_scenario(path_or_scenario)`` runs it under the bench's simulators and
returns a :class:`ScenarioResult` (also ``ladder.testing.run_scenario``). A file with a
``[table]`` is one scenario per row: ``load_scenarios(path)`` / ``run_scenarios(path)`` read and
run them all (``row=N`` one). ``ladder bench --scenario
FILE...`` and the pytest plugin (:mod:`ladder.scenario.pytest_plugin`) run them from a command line
and a test run; :func:`write_junit` writes their JUnit XML report, ``ScenarioResult.write_plot``
the timeline picture.
"""

from ladder.scenario.expectations import ExpectationResult, judge
from ladder.scenario.model import (
    SCENARIO_SUFFIX,
    Comparison,
    Condition,
    Expectation,
    Fault,
    Scenario,
    ScenarioError,
    Step,
    load_scenario,
    load_scenarios,
)
from ladder.scenario.results import ScenarioResult, StepReport
from ladder.scenario.runner import run_scenario, run_scenarios
from ladder.scenario.timeline import FaultSpan, Timeline, TimelineEvent, TimelineSampler, TimelineToast

__all__ = [
    "SCENARIO_SUFFIX",
    "Comparison",
    "Condition",
    "Expectation",
    "ExpectationResult",
    "Fault",
    "FaultSpan",
    "Scenario",
    "ScenarioError",
    "ScenarioResult",
    "Step",
    "StepReport",
    "Timeline",
    "TimelineEvent",
    "TimelineSampler",
    "TimelineToast",
    "judge",
    "load_scenario",
    "load_scenarios",
    "run_scenario",
    "run_scenarios",
]
