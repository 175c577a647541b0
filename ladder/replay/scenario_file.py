"""A replayed recording saved as a scenario file, so that a run (a field incident) becomes a
regression test in one command: ``ladder replay R.mcap --save-scenario R.scenario.toml``.

- ``[scenario]``: the replay's cart and bench config (relative to the file), its duration;
  ``[config]``: the scenario's own table when the recording was a scenario's;
- each recorded write as a ``[[step]]`` with ``at_s`` and ``set`` (writes within 1 ms of each
  other in one step), each fault and fault end as a step with ``fault`` (its end as the ending
  kind, at its recorded time);
- each recorded toast as a ``toast`` expectation: the toast's text (as a regular expression)
  within ``2 x`` the toasts' time tolerance, centred on its recorded time. A toast the replay
  did not post again (a field run's toast the bench cannot cause) is written as a comment, so
  the file passes on the code that replayed it.
"""

from __future__ import annotations

import json
import math
import os
import re
from pathlib import Path
from typing import Any

from ladder.replay.compare import TOASTS, Tolerances
from ladder.replay.result import ReplayResult

SCENARIO_SUFFIX_HINT = ".scenario.toml"
#: Writes this close in time are one step.
SAME_STEP_S = 0.001
_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")


def _toml_key(key: str) -> str:
    return key if _BARE_KEY.match(key) else json.dumps(key)


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value, ensure_ascii=False)
    if isinstance(value, dict):
        return "{ " + ", ".join(f"{_toml_key(str(k))} = {_toml_value(v)}" for k, v in value.items()
                                 if v is not None) + " }"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(item) for item in value) + "]"
    raise TypeError(f"no TOML form for {value!r}")


def _relative(path: str, folder: Path) -> str:
    """``path`` relative to ``folder`` when it lies inside it, else absolute."""
    resolved = Path(path).resolve()
    relative = os.path.relpath(resolved, folder.resolve())
    return relative if not relative.startswith("..") else str(resolved)


def toast_pattern(text: str) -> str:
    """A regular expression matching ``text`` as it is (only the metacharacters escaped)."""
    return re.sub(r"([.^$*+?{}\[\]\\|()])", r"\\\1", text)


def _cart_target(target: str, folder: Path) -> str:
    module, colon, name = target.partition(":")
    if module.endswith(".py"):
        return f"{_relative(module, folder)}{colon}{name}"
    return target


def save_scenario(result: ReplayResult, path: str | Path, tolerances: Tolerances | None = None) -> Path:
    """Write ``result``'s recording as a scenario file at ``path`` (see the module docstring)."""
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    plan = result.plan
    data = plan.recording
    duration_s = math.ceil(plan.duration_s * 10) / 10
    toast_time_s = (tolerances or Tolerances()).for_series(TOASTS).time_s
    if result.toasts is not None:
        time_s = result.toasts.time_s
        kept = [(t, text, (t, text) in result.toasts.matched) for t, text in
                [(toast.time, toast.text) for toast in data.timeline.toasts]]
    else:
        time_s = toast_time_s
        kept = [(toast.time, toast.text, True) for toast in data.timeline.toasts]
    lines = [
        f"# Saved by `ladder replay {data.path} --save-scenario {path}`: the recording's",
        "# writes and faults as steps at their recorded times, its toasts as expectations.",
        "[scenario]",
        f"name = {_toml_value(f'replay of {data.path.name}')}",
        f"cart = {_toml_value(_cart_target(plan.run.target, folder))}",
        f"config = {_toml_value(_relative(plan.run.config_path, folder))}",
        f"duration_s = {duration_s:g}",
    ]
    if plan.scenario is not None and plan.scenario.config_patch:
        lines += ["", "[config]"] + [f"{_toml_key(key)} = {_toml_value(value)}"
                                     for key, value in plan.scenario.config_patch.items()]
    steps: list[tuple[float, int, str]] = []
    groups: list[tuple[float, dict[str, Any]]] = []
    for write in plan.writes:
        if groups and write.time - groups[-1][0] <= SAME_STEP_S and write.field not in groups[-1][1]:
            groups[-1][1][write.field] = write.value
        else:
            groups.append((write.time, {write.field: write.value}))
    for at_s, values in groups:
        steps.append((max(0.0, at_s), 0, f"set = {_toml_value(values)}"))
    for fault in plan.faults:
        table = {"simulator": fault.simulator, "device": fault.device.partition(":")[2], "kind": fault.fault,
                 **fault.arguments}
        steps.append((max(0.0, fault.time), 1, f"fault = {_toml_value(table)}"))
    window_s = 2 * time_s
    for t, text, replayed in kept:
        at_s = max(0.0, t - time_s)
        within_s = round(min(window_s, duration_s - at_s), 3)
        if at_s >= duration_s or within_s <= 0:
            continue
        expect = f"expect = {_toml_value({'toast': toast_pattern(text), 'within_s': within_s})}"
        if not replayed:
            expect = f"# not posted again by the replay at {t:.3f} s: " + expect
        steps.append((at_s, 2, expect))
    for at_s, _, body in sorted(steps, key=lambda step: step[:2]):
        if body.startswith("#"):
            lines += ["", f"# [[step]] at_s = {at_s:.3f}", body]
            continue
        lines += ["", "[[step]]", f"at_s = {round(at_s, 3)!r}", body]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path
