"""Every code block of docs/plugin-guide.md runs as a reader would run it.

The guide's fenced blocks are read from its Markdown. An HTML comment on the line above a block
says what it is:

- none: a Python block is executed as written, in a module of its own, from the repository
  root; each line of a shell block is run from there too (``ladder ...`` and ``python ...`` only) and must exit 0
  without a traceback or an ERROR record; a TOML block must be a whole document;
- ``<!-- file: PATH -->``: the block is (a piece of) the repository file PATH; the pieces naming
  PATH, in order, are the whole file (blank lines aside), and the file is run by a shell line
  of the guide (the cart file by ``ladder bench``, its configs by ``ladder check``, a test file
  by ``python -m pytest``);
- ``<!-- fragment -->``: a piece of something larger, only checked for syntax.

Each key table between ``<!-- generated: COMMAND -->`` and ``<!-- end generated -->`` must be what
COMMAND prints (``bench.bench_keys_markdown()`` for ``[bench]``,
``drivers.settings_keys.driver_keys_markdown()`` for a driver's settings), so it cannot drift from
the code.
"""

from __future__ import annotations

import ast
import builtins
import dataclasses
import dis
import functools
import importlib
import json
import re
import shlex
import subprocess
import sys
import tempfile
import tomllib
import types
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from bench import bench_keys_markdown
from drivers.settings_keys import DRIVER_MODULES, driver_keys_markdown
from tests.support import time_factor

REPO = Path(__file__).resolve().parents[2]
GUIDE = REPO / "docs" / "plugin-guide.md"
LANGUAGES = ("python", "toml", "sh")
_FENCE = re.compile(r"^(\s*)```(\S*)\s*$")
_MARKER = re.compile(r"^<!--\s*(fragment|file:\s*(\S+))\s*-->$")
_GENERATED = re.compile(r"<!-- generated: ([^>]*?) -->\n(.*?)<!-- end generated -->", re.S)
COMMAND_TIMEOUT_S = 150.0


@dataclass(frozen=True)
class Block:
    language: str
    text: str
    line: int  # of the opening fence, 1-based
    marker: str | None  # "fragment", "file" or None
    path: str | None  # for "file"

    @property
    def where(self) -> str:
        return f"docs/plugin-guide.md:{self.line}"


def _unindented(line: str, indent: str) -> str:
    return line[len(indent):] if line.startswith(indent) else line.lstrip()


def guide_blocks() -> list[Block]:
    lines = GUIDE.read_text(encoding="utf-8").splitlines()
    blocks = []
    index = 0
    while index < len(lines):
        opening = _FENCE.match(lines[index])
        if not opening:
            index += 1
            continue
        end = next((number for number in range(index + 1, len(lines)) if lines[number].strip() == "```"), None)
        if end is None:
            raise AssertionError(f"docs/plugin-guide.md:{index + 1}: a code block that never ends")
        above = next((lines[number].strip() for number in range(index - 1, -1, -1) if lines[number].strip()), "")
        marker = _MARKER.match(above)
        blocks.append(Block(
            language=opening.group(2),
            # A block inside a list item is indented as its fence is.
            text="".join(_unindented(line, opening.group(1)) + "\n" for line in lines[index + 1:end]),
            line=index + 1,
            marker=None if marker is None else ("fragment" if marker.group(1) == "fragment" else "file"),
            path=None if marker is None else marker.group(2),
        ))
        index = end + 1
    return blocks


BLOCKS = guide_blocks()


def blocks_where(language: str, marker: str | None) -> list[Block]:
    return [block for block in BLOCKS if block.language == language and block.marker == marker]


def shell_lines() -> list[tuple[Block, str]]:
    return [(block, line) for block in blocks_where("sh", None)
            for line in block.text.splitlines() if line.strip() and not line.lstrip().startswith("#")]


def test_every_block_says_its_language_and_is_run_or_marked():
    assert BLOCKS, "no code blocks found in the guide"
    for block in BLOCKS:
        assert block.language in LANGUAGES, f"{block.where}: a block in {block.language or 'no language'!r}"
        if block.marker == "file":
            assert (REPO / block.path).is_file(), f"{block.where}: no file {block.path}"
        if block.language == "toml" and block.marker is None:
            tomllib.loads(block.text)  # a whole document


@pytest.mark.parametrize("block", [block for block in BLOCKS if block.marker == "fragment"],
                         ids=lambda block: f"line{block.line}")
def test_a_fragment_is_at_least_well_formed(block):
    if block.language == "python":
        compile(block.text, block.where, "exec")
    elif block.language == "toml":
        tomllib.loads(block.text)
    else:
        for line in block.text.splitlines():
            shlex.split(line, comments=True)


def global_names(code: types.CodeType) -> set[str]:
    """The global names ``code`` and every function and class body in it look up.

    A name a module or class body stores itself (an import, a def, an assignment, an ``except
    ... as``) is its own; module dunders (``__file__``) are given.
    """
    instructions = list(dis.get_instructions(code))
    stored = {instruction.argval for instruction in instructions
              if instruction.opname in ("STORE_NAME", "STORE_GLOBAL", "DELETE_NAME", "IMPORT_NAME")}
    names = {instruction.argval for instruction in instructions
             if instruction.opname == "LOAD_GLOBAL"
             or (instruction.opname == "LOAD_NAME" and instruction.argval not in stored)}
    for constant in code.co_consts:
        if isinstance(constant, types.CodeType):
            names |= global_names(constant)
    return {name for name in names if not (name.startswith("__") and name.endswith("__"))}


def undefined_names(code: types.CodeType, defined: set[str]) -> list[str]:
    return sorted(name for name in global_names(code) if name not in defined and not hasattr(builtins, name))


@pytest.mark.timeout(120)
@pytest.mark.parametrize("block", blocks_where("python", None), ids=lambda block: f"line{block.line}")
def test_a_python_block_runs_as_written(block, monkeypatch):
    monkeypatch.chdir(REPO)  # paths in the guide are the repository's
    code = compile(block.text, block.where, "exec")
    module = types.ModuleType(f"plugin_guide_line{block.line}")
    sys.modules[module.__name__] = module  # dataclasses and typing look their module up
    try:
        exec(code, module.__dict__)
    finally:
        del sys.modules[module.__name__]
    # Names used only inside functions the block never calls must exist too.
    undefined = undefined_names(code, set(module.__dict__))
    assert not undefined, f"{block.where}: uses names it never defines or imports: {', '.join(undefined)}"


def test_python_files_the_guide_shows_define_every_name_they_use():
    for path in sorted({block.path for block in BLOCKS if block.marker == "file" and block.path.endswith(".py")}):
        text = (REPO / path).read_text(encoding="utf-8")
        code = compile(text, path, "exec")
        defined = {alias.asname or alias.name.split(".")[0] for node in ast.parse(text).body
                   if isinstance(node, (ast.Import, ast.ImportFrom)) for alias in node.names}
        defined |= {instruction.argval for instruction in dis.get_instructions(code)
                    if instruction.opname in ("STORE_NAME", "STORE_GLOBAL")}
        undefined = undefined_names(code, defined)
        assert not undefined, f"{path}: uses names it never defines or imports: {', '.join(undefined)}"


def _normalised(text: str) -> list[str]:
    return [line.rstrip() for line in text.splitlines() if line.strip()]


def test_file_blocks_are_the_files_they_name():
    paths = sorted({block.path for block in BLOCKS if block.marker == "file"})
    assert paths, "the guide shows no repository file"
    for path in paths:
        shown = "".join(block.text for block in BLOCKS if block.path == path)
        assert _normalised(shown) == _normalised((REPO / path).read_text(encoding="utf-8")), (
            f"the guide's blocks marked 'file: {path}' are not that file: copy it into the guide again"
        )


def runs(path: str) -> list[str]:
    """The guide's shell lines that run the file ``path``."""
    file = Path(path)
    if file.parent.name == "configs" and file.name.endswith(".toml"):
        stem, variant = file.name.split(".")[:2]
        cart = str(file.parent.parent / f"{stem}.py")
        command = "ladder bench" if variant == "bench" else "ladder check"
        return [line for _block, line in shell_lines() if line.startswith(command) and cart in line]
    return [line for _block, line in shell_lines() if path in shlex.split(line)[1:]
            or any(argument.startswith(f"{path}:") for argument in shlex.split(line))]


def test_every_file_the_guide_shows_is_run_by_a_line_of_the_guide():
    for path in sorted({block.path for block in BLOCKS if block.marker == "file"}):
        assert runs(path), f"no shell line of the guide runs {path}"


@dataclass
class CommandResult:
    returncode: int
    output: str
    summary: dict[str, Any] | None


@functools.cache
def run_guide_line(line: str) -> CommandResult:
    """Run one shell line of the guide from the repository root; ``ladder bench`` writes a summary."""
    program, *arguments = shlex.split(line, comments=True)
    assert program in ("ladder", "python"), f"the guide may run ladder and python only, not {program!r}"
    argv = [sys.executable, "-m", "ladder", *arguments] if program == "ladder" else [sys.executable, *arguments]
    with tempfile.TemporaryDirectory(prefix="plugin-guide-") as folder:
        summary_path = Path(folder) / "summary.json"
        if program == "ladder" and arguments[:1] == ["bench"]:
            argv += ["--summary-json", str(summary_path)]
        completed = subprocess.run(argv, cwd=REPO, capture_output=True, text=True,
                                   timeout=COMMAND_TIMEOUT_S * time_factor())
        summary = json.loads(summary_path.read_text()) if summary_path.exists() else None
    return CommandResult(completed.returncode, completed.stdout + completed.stderr, summary)


@pytest.mark.timeout(COMMAND_TIMEOUT_S + 30)
@pytest.mark.parametrize(("block", "line"), shell_lines(), ids=lambda value: getattr(value, "line", None) and f"line{value.line}")
def test_a_shell_line_succeeds(block, line):
    result = run_guide_line(line)
    tail = result.output[-4000:]
    assert result.returncode == 0, f"{block.where}: `{line}` exited {result.returncode}:\n{tail}"
    assert "Traceback" not in result.output, f"{block.where}: `{line}` printed a traceback:\n{tail}"
    assert " ERROR " not in result.output, f"{block.where}: `{line}` logged an error:\n{tail}"
    if result.summary is not None:
        assert result.summary["stop_faults"] == [] and result.summary["ended_loops"] == []
        assert all(loop["restarts"] == 0 for loop in result.summary["loops"].values()), result.summary["loops"]


@pytest.mark.timeout(COMMAND_TIMEOUT_S + 30)
def test_the_guides_lift_reaches_its_floors_on_the_bench():
    [line] = [line for _block, line in shell_lines() if line.startswith("ladder bench") and "LiftCart" in line]
    result = run_guide_line(line)
    assert result.summary is not None, result.output[-4000:]
    fields = result.summary["fields"]
    toasts = [toast for toast in result.summary["toasts"] if toast.startswith("at floor")]
    # The script asks for floor 2 at 1 s, then floor 1 at 5 s: target_reached held at each.
    assert toasts == ["at floor 0", "at floor 2", "at floor 1"], result.summary["toasts"]
    assert fields["floor"] == 1 and fields["height_m"] == pytest.approx(3.0)
    assert fields["stop_reason"] == "" and fields["hoist_state"] == "enabled"
    assert 0 < fields["state_of_charge"] <= 80.0  # the BMS alone at unit 1 was read


def generated_regions() -> dict[str, str]:
    """The guide's generated tables by the command that makes each."""
    regions = _GENERATED.findall(GUIDE.read_text(encoding="utf-8"))
    assert len({command for command, _text in regions}) == len(regions), "a generated table appears twice"
    return dict(regions)


def test_the_bench_table_is_what_the_code_generates():
    regions = generated_regions()
    assert "python -m bench keys" in regions, "the guide has no generated [bench] table"
    assert regions["python -m bench keys"].strip() == bench_keys_markdown().strip(), (
        "the [bench] table in docs/plugin-guide.md differs from the code: paste the output of "
        "`python -m bench keys` between its markers"
    )


@pytest.mark.parametrize("driver", sorted(DRIVER_MODULES))
def test_each_drivers_settings_table_is_what_the_code_generates(driver):
    command = f"python -m drivers.settings_keys {driver}"
    regions = generated_regions()
    assert command in regions, f"the guide has no generated table of the {driver} settings (`{command}`)"
    assert regions[command].strip() == driver_keys_markdown(driver).strip(), (
        f"the {driver} settings table in docs/plugin-guide.md differs from the code: paste the output of "
        f"`{command}` between its markers"
    )


def test_every_driver_settings_key_is_in_its_table():
    for driver in DRIVER_MODULES:
        table = driver_keys_markdown(driver)
        module = importlib.import_module(DRIVER_MODULES[driver])
        for where, settings_type in module.KEY_TABLES:
            for entry in dataclasses.fields(settings_type):
                assert f"| {where} | `{entry.name}` |" in table, (driver, where, entry.name)


def test_every_settings_table_a_driver_reads_has_its_rows():
    """A settings class nested in a listed one (a link, a register map, a register) is listed too,
    so that no table a config can hold goes without its keys in the guide."""
    for driver in DRIVER_MODULES:
        module = importlib.import_module(DRIVER_MODULES[driver])
        listed = {settings_type for _where, settings_type in module.KEY_TABLES}
        for settings_type in listed:
            hints = typing.get_type_hints(settings_type)
            for entry in dataclasses.fields(settings_type):
                nested = hints[entry.name]
                if isinstance(nested, type) and dataclasses.is_dataclass(nested):
                    assert nested in listed, f"{driver}: {settings_type.__name__}.{entry.name} ({nested.__name__}) has no rows"
