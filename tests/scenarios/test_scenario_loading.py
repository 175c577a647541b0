"""A bad scenario file is refused when it is loaded, before anything starts, with an error that
names the file, the step and the key (and lists what there is); seeds decide the drawn values."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from ladder.scenario import ScenarioError, StepReport, load_scenario


def refused(write_scenario, body: str, **head) -> str:
    path = write_scenario(body, **head)
    with pytest.raises(ScenarioError) as caught:
        load_scenario(path)
    message = str(caught.value)
    assert message.startswith(str(path)), message
    return message


def test_a_step_that_does_nothing_is_refused_first(write_scenario):
    message = refused(write_scenario, """
        [[step]]
        at_s = 1
        [[step]]
        at_s = 2
        fault = { simulator = "can", device = "left", kind = "heartbeat_lost" }
    """)
    assert "step 1: does nothing: give set, fault or expect" in message


def test_an_unknown_fault_kind_lists_the_simulators_kinds(write_scenario):
    message = refused(write_scenario, """
        [[step]]
        at_s = 2
        fault = { simulator = "can", device = "left", kind = "heartbeat_lost" }
    """)
    assert "step 1.fault: kind: can:left (a canopen drive) has no fault 'heartbeat_lost'" in message
    assert "heartbeat_stop, heartbeat_resume, emcy" in message


def test_bad_fault_arguments_are_named(write_scenario):
    message = refused(write_scenario, """
        [[step]]
        at_s = 2
        fault = { simulator = "can", device = "left", kind = "emcy", code = "big" }
    """)
    assert "step 1.fault: code: expected int, got 'big'" in message
    message = refused(write_scenario, """
        [[step]]
        at_s = 2
        fault = { simulator = "can", device = "bms", kind = "state_of_charge", percent = 150 }
    """)
    assert "step 1.fault: percent: must be 0 .. 100, got 150.0" in message
    message = refused(write_scenario, """
        [[step]]
        at_s = 2
        fault = { simulator = "can", device = "left", kind = "heartbeat_stop", loudly = true }
    """)
    assert "step 1.fault: loudly: fault heartbeat_stop of can:left takes no argument loudly" in message


def test_unknown_simulator_and_device_are_named_with_what_there_is(write_scenario):
    message = refused(write_scenario, """
        [[step]]
        at_s = 2
        fault = { simulator = "canbus", device = "left", kind = "heartbeat_stop" }
    """)
    assert "step 1.fault: simulator: no simulator 'canbus' in the bench config (simulators: can)" in message
    message = refused(write_scenario, """
        [[step]]
        at_s = 2
        fault = { simulator = "can", device = "middle", kind = "heartbeat_stop" }
    """)
    assert "device: simulator 'can' has no device 'middle' (devices: can:left, can:right, can:bms)" in message
    message = refused(write_scenario, """
        [[step]]
        at_s = 2
        fault = { simulator = "can", kind = "heartbeat_stop" }
    """)
    assert "device: several devices of simulator 'can' take fault 'heartbeat_stop'" in message


def test_writes_are_checked_with_the_fields_rules(write_scenario):
    message = refused(write_scenario, """
        [[step]]
        at_s = 1
        set = { linear_velocity_cmd = 9.0 }
    """)
    assert "step 1.set.linear_velocity_cmd: 9.0 is above maximum 2.0" in message
    message = refused(write_scenario, """
        [[step]]
        at_s = 1
        set = { linear_velocity = 0.5 }
    """)
    assert "step 1.set.linear_velocity: not an upper_io field of DiffDriveCart" in message


def test_expectations_are_checked(write_scenario):
    cases = {
        '{ field = "speed", equals = 0, within_s = 1 }': "step 1.expect.field: 'speed' is no field of DiffDriveCart",
        '{ device = "can:left", key = "rpm", equals = 0, within_s = 1 }':
            "step 1.expect: key: can:left (a canopen drive) has no key 'rpm' (keys: powered, enabled, cia402_state",
        '{ field = "linear_velocity", equals = 0 }': "step 1.expect: say when: within_s",
        '{ field = "linear_velocity", within_s = 1 }': "step 1.expect: say what must hold",
        '{ field = "linear_velocity", equals = 0, within_s = 9 }':
            "step 1.expect: its window ends at 10 s, after the run's end (duration_s 5)",
        '{ toast = "(unclosed", within_s = 1 }': "step 1.expect.toast: not a regular expression",
        '{ loop = "Steering", restarts = 0 }': "step 1.expect.loop: 'Steering' is no loop of DiffDriveCart",
        '{ loop = "Control", lateness_p99_ms = { most = 5 } }': "step 1.expect.lateness_p99_ms.most: unknown key",
        '{ field = "linear_velocity", equals = 0, within_s = 1, throughout_s = 1 }': "give one of within_s",
    }
    for expectation, expected in cases.items():
        message = refused(write_scenario, f"[[step]]\nat_s = 1\nexpect = {expectation}\n")
        assert expected in message, (expectation, message)


def test_a_fault_end_or_a_step_after_the_run_is_refused(write_scenario):
    assert "step 1.fault.for_s: the fault ends at 6 s, not before the run's end" in refused(write_scenario, """
        [[step]]
        at_s = 4
        fault = { simulator = "can", device = "left", kind = "heartbeat_stop", for_s = 2 }
    """)
    assert "step 1.fault.for_s: fault emcy has no end" in refused(write_scenario, """
        [[step]]
        at_s = 1
        fault = { simulator = "can", device = "left", kind = "emcy", code = 0x4210, for_s = 1 }
    """)
    assert "step 1.at_s: 7 s is not before the run's end" in refused(write_scenario, """
        [[step]]
        at_s = 7
        set = { enabled = false }
    """)


def test_the_scenario_table_is_checked(write_scenario, tmp_path):
    assert "scenario.durations: unknown key" in refused(write_scenario, "", extra_head="durations = 3\n")
    path = tmp_path / "no_cart.scenario.toml"
    path.write_text('[scenario]\nname = "x"\nduration_s = 3\n')
    with pytest.raises(ScenarioError, match=re.escape(f"{path}: scenario.cart: missing")):
        load_scenario(path)
    path.write_text('[scenario]\nname = "x"\ncart = "no_such_cart"\nduration_s = 3\n')
    with pytest.raises(ScenarioError, match="scenario.cart: cart 'no_such_cart'"):
        load_scenario(path)
    assert "step 1.at_s: missing" in refused(write_scenario, "[[step]]\nset = { enabled = false }\n")


def test_config_changes_are_checked_by_the_cart(write_scenario):
    message = refused(write_scenario, "[config]\ncart = { low_battery_delay_ms = -5 }\n")
    assert "scenario.config:" in message and "low_battery_delay_ms" in message


def test_drawn_values_come_from_the_seed(write_scenario):
    path = write_scenario("""
        [[step]]
        at_s = { between = [1.0, 3.0] }
        fault = { simulator = "can", device = "left", kind = "emcy", code = { choice = [0x4210, 0x2310, 0x3210] } }
    """)
    first, again, other = (load_scenario(path, seed=seed) for seed in (11, 11, 12))
    assert first.randomised and first.seed == 11
    assert first.steps[0].at_s == again.steps[0].at_s and 1.0 <= first.steps[0].at_s <= 3.0
    assert first.steps[0].fault.arguments == again.steps[0].fault.arguments
    assert (first.steps[0].at_s, first.steps[0].fault.arguments) != (other.steps[0].at_s, other.steps[0].fault.arguments)
    unseeded = load_scenario(path)
    assert isinstance(unseeded.seed, int)  # chosen, and reported with the verdict
    assert load_scenario(path, seed=unseeded.seed).steps[0].at_s == unseeded.steps[0].at_s
    assert "drawn with seed" in StepReport(first.steps[0]).describe()


def test_every_reference_scenario_loads():
    scenarios = sorted((Path(__file__).resolve().parents[2] / "carts" / "scenarios").glob("*.scenario.toml"))
    assert len(scenarios) >= 12
    for path in scenarios:
        scenario = load_scenario(path)
        assert scenario.expectations and scenario.duration_s <= 10, path


def test_unknown_is_read_as_the_unknown_value_and_takes_no_tolerance(write_scenario):
    from ladder.scenario.model import UNKNOWN_VALUE

    path = write_scenario("""
        [[step]]
        at_s = 1
        expect = [
            { field = "linear_velocity", equals = "unknown", within_s = 1 },
            { field = "linear_velocity", not_equals = "unknown", throughout_s = 1 },
        ]
    """)
    expectations = load_scenario(path).steps[0].expect
    assert [(c.operator, c.operand) for e in expectations for c in e.comparisons] == [
        ("equals", UNKNOWN_VALUE), ("not_equals", UNKNOWN_VALUE)]
    message = refused(write_scenario, """
        [[step]]
        at_s = 1
        expect = { field = "linear_velocity", equals = "unknown", tolerance = 0.1, within_s = 1 }
    """)
    assert "step 1.expect.tolerance: applies to equals / not_equals with a number only" in message
