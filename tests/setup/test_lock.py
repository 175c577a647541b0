"""lock/requirements.txt agrees with pyproject.toml (tools/lock writes it; tools/_setup.sh installs it).

A requirement of pyproject.toml (its dependencies, the test and plot extras, the build backend)
must be pinned in the lock at a version its range allows, on each platform the lock serves (Linux
on x86_64 and aarch64, the Python the project claims), and with file hashes; a package the lock
says it pins for the project must still be one pyproject.toml asks for.
"""

from __future__ import annotations

import re
import shutil
import tomllib
from pathlib import Path

import pytest
from packaging.markers import Marker
from packaging.requirements import Requirement
from packaging.specifiers import SpecifierSet
from packaging.utils import canonicalize_name
from packaging.version import Version

REPO = Path(__file__).resolve().parents[2]
EXTRAS = ("test", "plot")
PLATFORMS = ("x86_64", "aarch64")

_PIN = re.compile(r"^(?P<name>[A-Za-z0-9][A-Za-z0-9._-]*)==(?P<version>\S+)(?:\s*;\s*(?P<marker>[^\\]+?))?\s*\\?$")


def environment(machine: str, python: str) -> dict[str, str]:
    return {
        "sys_platform": "linux",
        "platform_system": "Linux",
        "os_name": "posix",
        "platform_machine": machine,
        "python_version": ".".join(python.split(".")[:2]),
        "python_full_version": python,
        "implementation_name": "cpython",
        "platform_python_implementation": "CPython",
        "extra": "",
    }


def claimed_pythons(pyproject: dict) -> list[str]:
    """A Python version at each end of requires-python (3.11.0 and 3.11.99 for ">=3.11,<3.12")."""
    claimed = SpecifierSet(pyproject["project"]["requires-python"])
    versions = [f"3.{minor}.{micro}" for minor in range(8, 20) for micro in (0, 99)]
    return [version for version in versions if Version(version) in claimed]


def read_lock(path: Path) -> tuple[list[tuple[str, Version, Marker | None, int]], dict[str, set[str]]]:
    """(name, version, marker, number of hashes) per pin, and what each pin is there for ("via")."""
    pins: list[tuple[str, Version, Marker | None, int]] = []
    via: dict[str, set[str]] = {}
    current: str | None = None
    in_via = False
    for line in path.read_text().splitlines():
        match = _PIN.match(line)
        if match:
            current = canonicalize_name(match["name"])
            marker = Marker(match["marker"]) if match["marker"] else None
            pins.append((current, Version(match["version"]), marker, 0))
            in_via = False
            continue
        stripped = line.strip()
        if stripped.startswith("--hash=sha256:") and pins:
            name, version, marker, hashes = pins[-1]
            pins[-1] = (name, version, marker, hashes + 1)
        elif current and stripped.startswith("# via"):
            in_via = True
            rest = stripped[len("# via") :].strip()
            if rest:
                via.setdefault(current, set()).add(rest)
        elif current and in_via and stripped.startswith("#   "):
            via.setdefault(current, set()).add(stripped[4:].strip())
        else:
            in_via = False
    return pins, via


def project_requirements(pyproject: dict) -> list[Requirement]:
    project = pyproject["project"]
    texts = list(project["dependencies"])
    for extra in EXTRAS:
        texts += project["optional-dependencies"][extra]
    texts += pyproject["build-system"]["requires"]
    return [Requirement(text) for text in texts]


def lock_disagreements(pyproject_path: Path, lock_path: Path) -> list[str]:
    """Every way the lock and pyproject.toml disagree, one line each (empty: they agree)."""
    pyproject = tomllib.loads(pyproject_path.read_text())
    pins, via = read_lock(lock_path)
    problems: list[str] = []
    if not pins:
        return [f"{lock_path.name}: no pinned requirement found"]
    for name, version, _marker, hashes in pins:
        if hashes == 0:
            problems.append(f"{lock_path.name}: {name}=={version} has no --hash")
    requirements = project_requirements(pyproject)
    pythons = claimed_pythons(pyproject)
    if not pythons:
        problems.append(f"requires-python {pyproject['project']['requires-python']!r} claims no Python 3 release")
    for python in pythons:
        for machine in PLATFORMS:
            env = environment(machine, python)
            locked = {}
            for name, version, marker, _hashes in pins:
                if marker is None or marker.evaluate(env):
                    if name in locked:
                        problems.append(f"{lock_path.name}: {name} pinned twice for {machine} Python {python}")
                    locked[name] = version
            for requirement in requirements:
                if requirement.marker is not None and not requirement.marker.evaluate(env):
                    continue
                name = canonicalize_name(requirement.name)
                where = f"{machine} Python {python}"
                if name not in locked:
                    problems.append(f"{requirement} (pyproject.toml) is not in {lock_path.name} for {where}")
                elif not requirement.specifier.contains(locked[name], prereleases=True):
                    problems.append(
                        f"{requirement} (pyproject.toml) but {lock_path.name} pins {name}=={locked[name]} for {where}"
                    )
    asked = {canonicalize_name(requirement.name) for requirement in requirements}
    for name, reasons in sorted(via.items()):
        if any(reason.startswith("ladder (pyproject.toml)") for reason in reasons) and name not in asked:
            problems.append(f"{lock_path.name} pins {name} for pyproject.toml, which no longer asks for it")
    build = [
        line.strip()
        for line in (lock_path.parent / "build-system.in").read_text().splitlines()
        if line.strip() and not line.startswith("#")
    ]
    if build != pyproject["build-system"]["requires"]:
        problems.append(f"lock/build-system.in says {build}, pyproject.toml's [build-system] requires {pyproject['build-system']['requires']}")
    return sorted(set(problems))


def test_the_lock_agrees_with_pyproject() -> None:
    problems = lock_disagreements(REPO / "pyproject.toml", REPO / "lock" / "requirements.txt")
    assert not problems, "run tools/lock:\n" + "\n".join(problems)


def test_the_lock_pins_for_the_project_what_pyproject_asks_for() -> None:
    """The via annotations the check reads are there: most direct dependencies carry one."""
    _pins, via = read_lock(REPO / "lock" / "requirements.txt")
    for_the_project = {name for name, reasons in via.items() if any(r.startswith("ladder (pyproject.toml)") for r in reasons)}
    for name in ("pymodbus", "python-can", "canopen", "pyserial", "pytest", "pytest-timeout"):
        assert name in for_the_project, f"{name}: no 'via ladder (pyproject.toml)' in the lock"


@pytest.fixture
def scratch(tmp_path: Path) -> Path:
    (tmp_path / "lock").mkdir()
    shutil.copy(REPO / "pyproject.toml", tmp_path / "pyproject.toml")
    for name in ("requirements.txt", "build-system.in"):
        shutil.copy(REPO / "lock" / name, tmp_path / "lock" / name)
    return tmp_path


def edit(path: Path, old: str, new: str) -> None:
    text = path.read_text()
    assert old in text, f"{old!r} not in {path}"
    path.write_text(text.replace(old, new, 1))


def test_a_dependency_added_without_the_lock_is_a_disagreement(scratch: Path) -> None:
    edit(scratch / "pyproject.toml", 'dependencies = [\n', 'dependencies = [\n    "paho-mqtt>=2,<3",\n')
    problems = lock_disagreements(scratch / "pyproject.toml", scratch / "lock" / "requirements.txt")
    assert any(p.startswith("paho-mqtt<3,>=2 (pyproject.toml) is not in requirements.txt") for p in problems), problems


def test_a_range_that_excludes_the_locked_version_is_a_disagreement(scratch: Path) -> None:
    edit(scratch / "pyproject.toml", '"pymodbus>=3.16.3,<4"', '"pymodbus>=3.17,<4"')
    problems = lock_disagreements(scratch / "pyproject.toml", scratch / "lock" / "requirements.txt")
    assert any("pymodbus<4,>=3.17 (pyproject.toml) but requirements.txt pins pymodbus==" in p for p in problems), problems


def test_a_dependency_removed_from_pyproject_is_a_disagreement(scratch: Path) -> None:
    edit(scratch / "pyproject.toml", '    "pyte>=0.8.2,<1",', "")
    problems = lock_disagreements(scratch / "pyproject.toml", scratch / "lock" / "requirements.txt")
    assert "requirements.txt pins pyte for pyproject.toml, which no longer asks for it" in problems, problems


def test_a_pin_without_hashes_is_a_disagreement(scratch: Path) -> None:
    lock = scratch / "lock" / "requirements.txt"
    text = lock.read_text()
    lock.write_text(re.sub(r"(pyserial==\S+) \\\n(\s+--hash=\S+( \\)?\n)+", r"\1\n", text, count=1))
    problems = lock_disagreements(scratch / "pyproject.toml", lock)
    assert any(p.startswith("requirements.txt: pyserial==") and p.endswith("has no --hash") for p in problems), problems


def test_a_changed_build_backend_is_a_disagreement(scratch: Path) -> None:
    edit(scratch / "pyproject.toml", 'requires = ["setuptools>=77"]', 'requires = ["setuptools>=77", "wheel"]')
    problems = lock_disagreements(scratch / "pyproject.toml", scratch / "lock" / "requirements.txt")
    assert any(p.startswith("wheel (pyproject.toml) is not in requirements.txt") for p in problems), problems
    assert any(p.startswith("lock/build-system.in says") for p in problems), problems


def test_the_constraints_file_pins_what_the_lock_pins() -> None:
    """lock/constraints.txt (for ``pip install . -c``) is lock/requirements.txt without hashes."""
    pins, _via = read_lock(REPO / "lock" / "requirements.txt")
    locked = sorted((name, str(version), str(marker or "")) for name, version, marker, _hashes in pins)
    constrained = []
    for line in (REPO / "lock" / "constraints.txt").read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            requirement = Requirement(line)
            (specifier,) = requirement.specifier
            assert specifier.operator == "==", line
            constrained.append((canonicalize_name(requirement.name), specifier.version, str(requirement.marker or "")))
    assert sorted(constrained) == locked, "run tools/lock"
