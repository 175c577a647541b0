"""A simulator kind of a plugin's own, without touching the installed package: registered from
Python, and through a real entry point (a dist-info folder on ``sys.path`` that
``importlib.metadata`` reads); each run on the bench end to end with a scenario that injects its
fault and observes its key, with the tiny cart of ``thermo_kind`` reading it over UDP."""

from __future__ import annotations

import dataclasses
import textwrap
from collections.abc import Iterator
from pathlib import Path

import pytest

from bench import read_bench_settings
from bench.config import expected_values, substitute
from bench.kinds import (
    SIMULATOR_KIND_GROUP,
    DeviceKind,
    FaultKind,
    register_simulator_kind,
    simulator_kind,
    unregister_simulator_kind,
)
from bench.peers import BenchPeers
from drivers.config import ConfigError
from ladder.configfile import read_toml
from ladder.plugins import PluginError
from ladder.scenario import run_scenario
from tests.bench.thermo_kind import THERMO

pytestmark = pytest.mark.timeout(90)

CART = "tests.bench.thermo_kind:ThermoCart"


def write_bench(folder: Path, kind: str) -> Path:
    config = folder / "thermo.bench.toml"
    config.write_text(textwrap.dedent(f"""\
        [thermometer]
        host = "${{thermo.host}}"
        port = "${{thermo.port}}"
        limit_celsius = 60.0

        [bench]
        [[bench.simulator]]
        kind = "{kind}"
        name = "thermo"
        celsius = 21.5
        """))
    return config


def write_scenario(folder: Path, config: Path) -> Path:
    scenario = folder / "overheat.scenario.toml"
    scenario.write_text(textwrap.dedent(f"""\
        [scenario]
        name = "the thermometer overheats, then cools down"
        cart = "{CART}"
        config = "{config.name}"
        duration_s = 3.0
        plot = ["temperature", "too_hot", "thermo:sensor.temperature"]

        [[step]]
        at_s = 0.8
        fault = {{ simulator = "thermo", device = "sensor", kind = "overheat", celsius = 80, for_s = 1.0 }}
        expect = [
            {{ device = "thermo:sensor", key = "temperature", equals = 80, within_s = 0.5 }},
            {{ field = "temperature", equals = 80, within_s = 0.8 }},
            {{ field = "too_hot", equals = true, within_s = 0.8 }},
            {{ toast = "too hot: 80", within_s = 0.8 }},
        ]

        [[step]]
        at_s = 2.0
        expect = [
            {{ field = "too_hot", equals = false, within_s = 0.8 }},
            {{ device = "thermo:sensor", key = "requests", above = 10, within_s = 0.8 }},
        ]
        """))
    return scenario


@pytest.fixture
def thermo_registered() -> Iterator[str]:
    register_simulator_kind("thermo", THERMO)
    yield "thermo"
    unregister_simulator_kind("thermo")


@pytest.fixture
def thermo_entry_point(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> str:
    """Kind ``thermo_ep`` in the entry point group, as an installed package registers it; the
    bench's child process finds it too (through PYTHONPATH, as it would in the same venv)."""
    site = tmp_path / "site"
    info = site / "thermo_plugin-1.0.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: thermo-plugin\nVersion: 1.0\n")
    (info / "entry_points.txt").write_text(f"[{SIMULATOR_KIND_GROUP}]\nthermo_ep = tests.bench.thermo_kind:THERMO\n")
    monkeypatch.syspath_prepend(str(site))
    monkeypatch.setenv("PYTHONPATH", str(site))
    return "thermo_ep"


def test_a_registered_kind_runs_a_scenario_with_its_fault_and_key(tmp_path: Path, thermo_registered: str) -> None:
    scenario = write_scenario(tmp_path, write_bench(tmp_path, thermo_registered))
    result = run_scenario(scenario)
    assert result.passed, "\n".join(failure.describe() for failure in result.failures) or result.error
    assert [value for _, value in result.timeline.series["thermo:sensor.temperature"]].count(80.0) >= 3


def test_an_entry_point_kind_runs_in_the_child_process_and_runs_a_scenario(
        tmp_path: Path, thermo_entry_point: str) -> None:
    assert simulator_kind(thermo_entry_point) is THERMO
    config_path = write_bench(tmp_path, thermo_entry_point)
    config = read_toml(config_path)
    settings = read_bench_settings(config["bench"], config_path.name, config)
    with BenchPeers(settings, config, config_path.name) as peers:
        assert peers.where["thermo"].startswith("child process"), peers.where
        assert peers.child_pid is not None
        peers.inject("thermo", "sensor", "overheat", celsius=75.0)
        assert peers.observe()["thermo:sensor"]["temperature"] == 75.0
        assert isinstance(peers.values["thermo"]["port"], int)
    result = run_scenario(write_scenario(tmp_path, config_path))
    assert result.passed, "\n".join(failure.describe() for failure in result.failures) or result.error


def test_a_kind_registered_from_python_runs_in_the_cart_process(tmp_path: Path, thermo_registered: str) -> None:
    config_path = write_bench(tmp_path, thermo_registered)
    config = read_toml(config_path)
    settings = read_bench_settings(config["bench"], config_path.name, config)
    with BenchPeers(settings, config, config_path.name) as peers:
        assert peers.where == {"thermo": "cart process"}  # the child process would not know the kind


def test_the_bench_config_of_a_plugin_kind_is_checked_with_the_built_in_rules(
        tmp_path: Path, thermo_registered: str) -> None:
    table = {"simulator": [{"kind": "thermo", "name": "thermo", "celsius": 500.0}]}
    with pytest.raises(ConfigError, match=r"t.toml: bench.simulator\[0\]: celsius: .*500"):
        read_bench_settings(table, "t.toml")
    with pytest.raises(ConfigError, match=r"bench.simulator\[0\]: colour: unknown setting"):
        read_bench_settings({"simulator": [{"kind": "thermo", "colour": "red"}]}, "t.toml")
    with pytest.raises(ConfigError, match=r"unknown simulator 'thermos' \(known: canopen, modbus, serial, thermo\)"):
        read_bench_settings({"simulator": [{"kind": "thermos"}]}, "t.toml")
    settings = read_bench_settings({"simulator": [{"kind": "thermo"}]}, "t.toml")
    # ladder check stands the kind's placeholder values in for the running simulator's
    assert substitute({"port": "${thermo.port}"}, expected_values(settings)) == {"port": 40000}


def test_a_scenario_fault_of_a_plugin_kind_is_checked_against_its_vocabulary(
        tmp_path: Path, thermo_registered: str) -> None:
    settings = read_bench_settings({"simulator": [{"kind": "thermo"}]}, "t.toml")
    peers = BenchPeers(settings, {}, "t.toml")
    vocabulary = peers.vocabulary
    with pytest.raises(ConfigError, match=r"thermo:sensor \(a udp thermometer\) has no fault 'freeze' "
                                          r"\(faults: overheat, cool_down, silence, silence_end\)"):
        vocabulary.check_fault("thermo", "sensor", "freeze", {}, "step 1")
    with pytest.raises(ConfigError, match=r"step 1: celsius: must be"):
        vocabulary.check_fault("thermo", "sensor", "overheat", {"celsius": 900.0}, "step 1")
    with pytest.raises(ConfigError, match=r"has no key 'humidity' \(keys: temperature, silent, requests\)"):
        vocabulary.check_key("thermo:sensor", "humidity", "step 1")
    assert vocabulary.units() == {"thermo:sensor.temperature": "°C"}
    peers.stop()


def test_a_kind_that_would_shadow_or_break_the_bench_is_refused() -> None:
    with pytest.raises(PluginError, match=r"simulator kind 'modbus': a built-in kind has that name"):
        register_simulator_kind("modbus", THERMO)
    with pytest.raises(PluginError, match=r"device kind 'canopen drive' is a built-in one"):
        register_simulator_kind("other", dataclasses.replace(THERMO, device_kinds={"canopen drive": DeviceKind()}))
    broken = DeviceKind(faults=(FaultKind("freeze", "cold", ends="thaw"),))
    with pytest.raises(PluginError, match=r"fault 'freeze' ends with 'thaw', which is not one of its faults"):
        register_simulator_kind("other", dataclasses.replace(THERMO, device_kinds={"cold": broken}))
    with pytest.raises(PluginError, match=r"expected a bench.kinds.SimulatorKind, got dict"):
        register_simulator_kind("other", {"settings": object})  # type: ignore[arg-type]
    assert simulator_kind("other") is None


def test_an_entry_point_that_does_not_load_is_a_config_error_naming_it(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    info = tmp_path / "broken_plugin-1.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: broken-plugin\nVersion: 1.0\n")
    (info / "entry_points.txt").write_text(f"[{SIMULATOR_KIND_GROUP}]\nghost = no_such_module_here:KIND\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(ConfigError, match=r"t.toml: bench.simulator\[0\]: kind: simulator kind 'ghost': loading "
                                          r"entry point 'no_such_module_here:KIND' of group "
                                          r"'ladder.bench_simulators' raised ModuleNotFoundError"):
        read_bench_settings({"simulator": [{"kind": "ghost"}]}, "t.toml")
