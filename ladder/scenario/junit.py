"""The JUnit XML report of scenario runs, as CI systems display it.

One ``<testsuite>`` per scenario, and per row of a scenario table (its name, with the seed, cart,
config and row as properties), one
``<testcase>`` per expectation (``step N: <expectation>``; a ``<failure>`` with what was seen and
when), one per step that went wrong running (an ``<error>``), and one for a run that failed as a
whole (simulators, ``init()``). The verdict lines go to ``<system-out>``.
"""

from __future__ import annotations

import xml.etree.ElementTree as ElementTree
from collections.abc import Sequence
from pathlib import Path

from ladder.scenario.results import ScenarioResult


def junit_tree(results: Sequence[ScenarioResult]) -> ElementTree.ElementTree:
    """The report as an element tree (``<testsuites>`` at its root)."""
    root = ElementTree.Element("testsuites", name="ladder scenarios")
    totals = {"tests": 0, "failures": 0, "errors": 0}
    for result in results:
        scenario = result.scenario
        classname = f"scenario.{Path(scenario.source).name.removesuffix('.toml').replace('.', '_')}"
        if scenario.row is not None:
            classname += f".row{scenario.row}"
        suite = ElementTree.SubElement(root, "testsuite", name=scenario.name)
        properties = ElementTree.SubElement(suite, "properties")
        for name, value in (("seed", scenario.seed), ("file", scenario.source),
                            ("cart", getattr(scenario.cart_class, "__qualname__", str(scenario.cart_target))),
                            ("config", scenario.config_path or ""), ("duration_s", f"{scenario.duration_s:g}"),
                            *((("row", f"{scenario.row}: {scenario.row_name}"),) if scenario.row is not None else ())):
            ElementTree.SubElement(properties, "property", name=name, value=str(value))
        counts = {"tests": 0, "failures": 0, "errors": 0}
        if result.error is not None:
            case = ElementTree.SubElement(suite, "testcase", classname=classname, name="run", time=f"{result.wall_s:.3f}")
            ElementTree.SubElement(case, "error", message=result.error, type="ScenarioRunError").text = result.error
            counts["tests"] += 1
            counts["errors"] += 1
        if result.interrupted:
            case = ElementTree.SubElement(suite, "testcase", classname=classname, name="run", time=f"{result.wall_s:.3f}")
            message = "interrupted: the run was stopped before its end (what ran is judged)"
            ElementTree.SubElement(case, "failure", message=message, type="Interrupted").text = message
            counts["tests"] += 1
            counts["failures"] += 1
        for report in result.steps:
            if report.ran_at_s is None:
                case = ElementTree.SubElement(suite, "testcase", classname=classname,
                                              name=f"step {report.step.number}: {report.step.describe_actions()}")
                message = report.describe().splitlines()[0]
                ElementTree.SubElement(case, "failure", message=message, type="StepNotRun").text = message
                counts["tests"] += 1
                counts["failures"] += 1
            elif report.errors:
                case = ElementTree.SubElement(suite, "testcase", classname=classname,
                                              name=f"step {report.step.number}: {report.step.describe_actions()}")
                text = "\n".join(report.errors)
                ElementTree.SubElement(case, "error", message=report.errors[0], type="StepError").text = text
                counts["tests"] += 1
                counts["errors"] += 1
        for expectation in result.expectations:
            case = ElementTree.SubElement(suite, "testcase", classname=classname,
                                          name=(f"step {expectation.step}" if expectation.step else "after shutdown")
                                          + f": {expectation.expectation.describe()}")
            counts["tests"] += 1
            if not expectation.passed:
                counts["failures"] += 1
                failure = ElementTree.SubElement(case, "failure", message=expectation.reason, type="ExpectationFailed")
                failure.text = expectation.describe()
        for key, value in counts.items():
            suite.set(key, str(value))
            totals[key] += value
        suite.set("time", f"{result.wall_s:.3f}")
        ElementTree.SubElement(suite, "system-out").text = result.report()
    for key, value in totals.items():
        root.set(key, str(value))
    return ElementTree.ElementTree(root)


def write_junit(results: Sequence[ScenarioResult], path: str | Path) -> None:
    """Write the JUnit XML report of ``results`` to ``path``."""
    tree = junit_tree(results)
    ElementTree.indent(tree)
    tree.write(str(path), encoding="utf-8", xml_declaration=True)
