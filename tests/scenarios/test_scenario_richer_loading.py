"""The richer scenario keys, read at load: repeating steps and ramps, tables of rows, response
checks (when), after-shutdown expectations, loop faults and refused writes. Each bad value is
refused before anything runs, naming the file, the row, the step and the key."""

from __future__ import annotations

from pathlib import Path

import pytest

from ladder.scenario import ScenarioError, load_scenario, load_scenarios
from ladder.scenario.model import table_rows

pytestmark = pytest.mark.timeout(60)


def refused(write_scenario, body: str, **head) -> str:
    path = write_scenario(body, **head)
    with pytest.raises(ScenarioError) as caught:
        load_scenarios(path)
    message = str(caught.value)
    assert message.startswith(str(path)), message
    return message


# --- repeating steps and ramps ------------------------------------------------------------------

def test_a_heartbeat_of_writes_is_one_step_with_its_repeat_times(write_scenario):
    scenario = load_scenario(write_scenario("""
        [[step]]
        at_s = 1.0
        every_s = 0.5
        until_s = 3.0
        set = { enabled = true }
    """))
    step = scenario.steps[0]
    assert step.count == 5
    assert step.repeat_times() == [1.0, 1.5, 2.0, 2.5, 3.0]
    assert [step.values(index) for index in range(5)] == [{"enabled": True}] * 5
    assert "every 0.5 s, 5 times" in step.describe_actions()


def test_a_ramp_is_linear_from_the_first_to_the_last_repeat(write_scenario):
    scenario = load_scenario(write_scenario("""
        [[step]]
        at_s = 1.0
        every_s = 0.1
        count = 5
        set = { linear_velocity_cmd = { ramp = [0, 1.2] }, angular_velocity_cmd = 0.5 }
    """))
    step = scenario.steps[0]
    assert [step.values(index)["linear_velocity_cmd"] for index in range(5)] == pytest.approx([0.0, 0.3, 0.6, 0.9, 1.2])
    assert all(step.values(index)["angular_velocity_cmd"] == 0.5 for index in range(5))
    assert step.set == step.values(0)
    assert "linear_velocity_cmd = ramp 0 .. 1.2" in step.describe_actions()


def test_every_ramped_value_is_checked_with_the_fields_rules(write_scenario):
    message = refused(write_scenario, """
        [[step]]
        at_s = 1.0
        every_s = 0.1
        count = 3
        set = { linear_velocity_cmd = { ramp = [1.0, 3.0] } }
    """)
    # repeat 2 is 2.0 (the maximum, allowed); repeat 3 is 3.0
    assert "step 1.set.linear_velocity_cmd.ramp: repeat 3 of 3 (3.0): " in message
    assert "2" in message.split("repeat 3 of 3")[1]


@pytest.mark.parametrize("body, expected", [
    ("every_s = 0.5\nset = { enabled = true }",
     "step 1.every_s: say how long it repeats: until_s (seconds after the loops started) or count"),
    ("every_s = 0.5\ncount = 3\nuntil_s = 4\nset = { enabled = true }", "; got until_s, count"),
    ("count = 3\nset = { enabled = true }", "step 1.count: belongs to a repeating step: give every_s too"),
    ("until_s = 3\nset = { enabled = true }", "step 1.until_s: belongs to a repeating step: give every_s too"),
    ("every_s = 0.5\ncount = 0\nset = { enabled = true }", "step 1.count: expected a whole number >= 1, got 0"),
    ("every_s = 0.5\ncount = 2.5\nset = { enabled = true }", "step 1.count: expected a whole number >= 1, got 2.5"),
    ("every_s = 0\ncount = 2\nset = { enabled = true }", "step 1.every_s: must be at least 0.005, got 0"),
    ("every_s = 0.5\nuntil_s = 0.5\nset = { enabled = true }", "step 1.until_s: 0.5 s is before the step's at_s (1 s)"),
    ("every_s = 1\ncount = 5\nset = { enabled = true }",
     "step 1.count: the last repeat is at 5 s, not before the run's end (duration_s 5)"),
    ("every_s = 0.5\ncount = 2\nexpect = { no_toast = 'x' }", "step 1.every_s: a repeating step repeats its writes: give set"),
    ("set = { linear_velocity_cmd = { ramp = [0, 1] } }",
     "step 1.set.linear_velocity_cmd.ramp: a ramp needs a repeating step (every_s with until_s or count)"),
    ("every_s = 0.5\ncount = 2\nset = { linear_velocity_cmd = { ramp = [0] } }",
     "step 1.set.linear_velocity_cmd.ramp: expected [first, last] (numbers), got [0]"),
    ("every_s = 0.5\ncount = 2\nset = { linear_velocity_cmd = { slope = 1 } }",
     "step 1.set.linear_velocity_cmd.slope: unknown key (known: ramp)"),
    ("every_s = 0.5\ncount = 2\nset = { linear_velocity = { ramp = [0, 1] } }",
     "step 1.set.linear_velocity: not an upper_io field of DiffDriveCart"),
    ("every_s = 0.5\ncount = 2\nset = { enabled = true }\nfault = { simulator = 'can', device = 'left', kind = 'reboot' }",
     "step 1.fault: a repeating step (every_s) writes values only"),
])
def test_a_bad_repetition_is_named(write_scenario, body, expected):
    assert expected in refused(write_scenario, "[[step]]\nat_s = 1\n" + body + "\n")


# --- tables -------------------------------------------------------------------------------------

TABLE = """
    [table]
    columns = ["speed", "fault_at_s"]
    rows = [[0.5, 1.0], [1.0, 2.0]]

    [[step]]
    at_s = 0.5
    set = { linear_velocity_cmd = "${speed}" }
    expect = { field = "stop_reason", matches = "speed ${speed}|x", within_s = 1 }

    [[step]]
    at_s = "${fault_at_s}"
    fault = { simulator = "can", device = "left", kind = "heartbeat_stop", for_s = 0.5 }
"""


def test_a_table_is_one_scenario_per_row_with_its_values_in_place(write_scenario):
    path = write_scenario(TABLE)
    scenarios = load_scenarios(path)
    assert [s.row for s in scenarios] == [1, 2]
    assert [s.row_name for s in scenarios] == ["speed=0.5, fault_at_s=1", "speed=1, fault_at_s=2"]
    assert [s.name for s in scenarios] == ["test scenario [speed=0.5, fault_at_s=1]",
                                           "test scenario [speed=1, fault_at_s=2]"]
    # a placeholder that is the whole value keeps the row's type; inside text it is text
    assert [s.steps[0].set["linear_velocity_cmd"] for s in scenarios] == [0.5, 1.0]
    assert [s.steps[1].at_s for s in scenarios] == [1.0, 2.0]
    assert scenarios[0].steps[0].expect[0].comparisons[0].operand == "speed 0.5|x"
    assert [s.stem for s in scenarios] == ["test-row1", "test-row2"]
    assert load_scenario(path, row=2).steps[1].at_s == 2.0
    assert table_rows({"table": {"columns": ["a"], "rows": [[1]], "names": ["first"]}, "x": "${a}"}, "f") == ["first"]


def test_a_row_is_checked_like_a_file_and_its_errors_name_the_row(write_scenario):
    message = refused(write_scenario, TABLE.replace("[1.0, 2.0]]", "[2.5, 2.0]]"))
    assert ": row 2 (speed=2.5, fault_at_s=2): step 1.set.linear_velocity_cmd: " in message


@pytest.mark.parametrize("table, expected", [
    ('columns = ["speed"]\nrows = [[0.5]]', ": row 1 (speed=0.5): step 2.at_s: ${fault_at_s} names no column of "
                                            "[table] (columns: speed)"),
    ('columns = ["speed", "fault_at_s", "extra"]\nrows = [[0.5, 1.0, 3]]',
     "table.columns: extra is used nowhere (write ${extra} where its value goes)"),
    ('columns = ["speed", "fault_at_s"]\nrows = [[0.5]]', "table.rows[1]: expected 2 values (speed, fault_at_s), got [0.5]"),
    ('columns = ["speed", "fault_at_s"]\nrows = []', "table.rows: expected a list of rows"),
    ('columns = ["speed", "speed"]\nrows = [[0.5, 1]]', "table.columns: a column is named twice"),
    ('columns = ["speed", "fault at"]\nrows = [[0.5, 1]]', "table.columns: expected a list of names"),
    ('columns = ["speed", "fault_at_s"]\nrows = [[0.5, 1.0], [0.5, 1.0]]', "table.rows: two rows have one name"),
    ('columns = ["speed", "fault_at_s"]\nrows = [[0.5, 1.0]]\nnames = ["a", "b"]',
     "table.names: expected 1 non-empty names (one per row)"),
    ('columns = ["speed", "fault_at_s"]\nrows = [[0.5, [1]]]',
     "table.rows[1]: fault_at_s: expected a number, text or boolean, got [1]"),
    ('columns = ["speed", "fault_at_s"]\nrows = [[0.5, 1.0]]\nwidth = 3', "table.width: unknown key"),
])
def test_a_bad_table_is_named(write_scenario, table, expected):
    body = TABLE.replace('columns = ["speed", "fault_at_s"]\n    rows = [[0.5, 1.0], [1.0, 2.0]]', table)
    message = refused(write_scenario, body)
    assert expected in message, message


def test_an_unknown_placeholder_names_the_key_and_the_columns(write_scenario):
    message = refused(write_scenario, TABLE.replace('"${fault_at_s}"', '"${fault_s}"').replace(
        'rows = [[0.5, 1.0], [1.0, 2.0]]', 'rows = [[0.5, 1.0], [1.0, 2.0]]\n    names = ["slow", "fast"]'))
    assert "table.columns: fault_at_s is used nowhere" in message
    body = TABLE.replace('matches = "speed ${speed}|x"', 'matches = "${sped}|${fault_at_s}"')
    message = refused(write_scenario, body)
    assert ": row 1 (speed=0.5, fault_at_s=1): step 1.expect.matches: ${sped} names no column of [table] " \
           "(columns: speed, fault_at_s)" in message


def test_one_scenario_of_a_table_file_needs_its_row(write_scenario):
    path = write_scenario(TABLE)
    with pytest.raises(ScenarioError, match="table: has 2 rows: load_scenarios\\(\\) reads every row"):
        load_scenario(path)
    with pytest.raises(ScenarioError, match=r"table: no row 3 \(rows 1 to 2\)"):
        load_scenario(path, row=3)
    plain = write_scenario("[[step]]\nat_s = 1\nset = { enabled = true }\n", name="plain.scenario.toml")
    with pytest.raises(ScenarioError, match="row 1: the file has no \\[table\\]"):
        load_scenario(plain, row=1)
    assert len(load_scenarios(plain)) == 1


# --- when, after shutdown ------------------------------------------------------------------------

def test_a_response_check_reads_its_condition(write_scenario):
    scenario = load_scenario(write_scenario("""
        [[step]]
        at_s = 1
        expect = [
            { field = "linear_velocity", equals = 0, within_s = 0.5, when = { toast = "drive lost", level = "error" } },
            { device = "can:right", key = "enabled", equals = false, throughout_s = 1, when = { field = "low_battery", equals = true } },
            { toast = "stopped", within_s = 1, when = { device = "can:left", key = "heartbeat", equals = false } },
        ]
    """))
    first, second, third = scenario.steps[0].expect
    assert (first.when.subject, first.when.series, first.when.level) == ("toast", "drive lost", "error")
    assert second.when.series == "low_battery" and second.when.comparisons[0].operand is True
    assert third.when.series == "can:left.heartbeat"
    assert "from when a toast matching 'drive lost' at level error (first at or after the step)" in first.describe()


@pytest.mark.parametrize("when, expected", [
    ('{ }', "step 1.expect.when: name exactly one of field, device (with key), loop (with key), toast; got none"),
    ('{ field = "speed", equals = 1 }', "step 1.expect.when.field: 'speed' is no field of DiffDriveCart"),
    ('{ field = "low_battery" }', "step 1.expect.when: say what must hold"),
    ('{ toast = "(" }', "step 1.expect.when.toast: not a regular expression"),
    ('{ toast = "x", equals = 1 }', "step 1.expect.when.equals: unknown key (known: toast, level)"),
    ('{ device = "can:left", equals = 1 }', "step 1.expect.when.key: missing: which of the device's values"),
    ('{ loop = "Control", key = "speed", equals = 1 }',
     "step 1.expect.when.key: a loop's timeline has no key 'speed' (keys: state, iteration, ticks, restarts, errors)"),
    ('"soon"', "step 1.expect.when: expected a table, got 'soon'"),
])
def test_a_bad_condition_is_named(write_scenario, when, expected):
    message = refused(write_scenario, f"""
        [[step]]
        at_s = 1
        expect = {{ field = "linear_velocity", equals = 0, within_s = 0.5, when = {when} }}
    """)
    assert expected in message, message


def test_end_of_run_loop_statistics_take_no_condition(write_scenario):
    message = refused(write_scenario, """
        [[step]]
        at_s = 0
        expect = { loop = "Control", restarts = 0, when = { toast = "x" } }
    """)
    assert "step 1.expect.when: unknown key" in message


def test_every_scenario_checks_the_drives_after_shutdown_unless_turned_off(write_scenario):
    body = "[[step]]\nat_s = 1\nset = { enabled = true }\n"
    scenario = load_scenario(write_scenario(body))
    assert [(e.series, e.comparisons[0].describe()) for e in scenario.after_shutdown] == [
        ("can:left.enabled", "== False"), ("can:left.commanded_velocity", "== 0"),
        ("can:right.enabled", "== False"), ("can:right.commanded_velocity", "== 0"),
    ]
    assert all(e.step == 0 and e.mode == "after_shutdown" for e in scenario.after_shutdown)
    assert scenario.expectations[-4:] == list(scenario.after_shutdown)
    off = load_scenario(write_scenario(body + "[after_shutdown]\ndrives_safe = false\n", name="off.scenario.toml"))
    assert off.after_shutdown == ()
    own = load_scenario(write_scenario(body + """
        [after_shutdown]
        drives_safe = false
        expect = [{ device = "can:left", key = "cia402_state", equals = "SWITCH_ON_DISABLED" },
                  { field = "stop_reason", equals = "" }]
    """, name="own.scenario.toml"))
    assert [e.describe() for e in own.after_shutdown] == [
        "can:left.cia402_state == 'SWITCH_ON_DISABLED' after shutdown()", "stop_reason == '' after shutdown()"]


def test_the_serial_and_modbus_benches_know_their_drives(write_scenario):
    serial = load_scenario(write_scenario("[[step]]\nat_s = 1\nset = { enabled = true }\n", cart="serial_drive"))
    assert {e.series for e in serial.after_shutdown} == {
        "odrive:axis0.enabled", "odrive:axis0.commanded_velocity", "odrive:axis1.enabled",
        "odrive:axis1.commanded_velocity"}
    steer = load_scenario(write_scenario("[[step]]\nat_s = 1\nset = { enabled = true }\n", cart="modbus_steer"))
    assert {e.series for e in steer.after_shutdown} == {
        "vfd:drive.enabled", "vfd:drive.commanded_velocity", "vfd:servo.enabled"}


@pytest.mark.parametrize("table, expected", [
    ("drives_safe = 1", "after_shutdown.drives_safe: expected true or false, got 1"),
    ("safe = true", "after_shutdown.safe: unknown key (known: drives_safe, expect)"),
    ('expect = { device = "can:left", key = "enabled", equals = false, within_s = 1 }',
     "after_shutdown.expect.within_s: unknown key"),
    ('expect = { toast = "x" }', "after_shutdown.expect: name exactly one of field, device (with key); got none"),
    ('expect = { device = "can:left", key = "speed", equals = 0 }', "can:left (a canopen drive) has no key 'speed'"),
    ('expect = { field = "stop_reason" }', "after_shutdown.expect: say what must hold"),
])
def test_a_bad_after_shutdown_table_is_named(write_scenario, table, expected):
    message = refused(write_scenario, f"[[step]]\nat_s = 1\nset = {{ enabled = true }}\n[after_shutdown]\n{table}\n")
    assert expected in message, message


# --- loop faults, loop series, refused writes -----------------------------------------------------

def test_a_loop_fault_reads_its_loop_and_how_long(write_scenario):
    scenario = load_scenario(write_scenario("""
        [[step]]
        at_s = 1
        fault = { loop = "Control", kind = "raise" }
        expect = { loop = "Control", key = "state", equals = "restarting", throughout_s = 0.5, after_s = 0.1 }
        [[step]]
        at_s = 3
        fault = { loop = "Battery", kind = "raise", for_s = 0.5, message = "bms read broke" }
    """))
    once, timed = scenario.steps[0].fault, scenario.steps[1].fault
    assert (once.loop, once.count, once.for_s) == ("Control", 1, None)
    assert (timed.loop, timed.count, timed.for_s, timed.message) == ("Battery", None, 0.5, "bms read broke")
    assert scenario.steps[0].expect[0].series == "loop:Control.state"
    assert once.describe() == "fault loop Control raise 1 tick(s)"


@pytest.mark.parametrize("fault, expected", [
    ('{ loop = "Planner", kind = "raise" }', "step 1.fault.loop: 'Planner' is no loop of DiffDriveCart "
                                             "(loops: Control, Battery, Diagnostics)"),
    ('{ loop = "Control", kind = "hang" }', 'step 1.fault.kind: a loop fault\'s kind is "raise"'),
    ('{ loop = "Control", kind = "raise", count = 1, for_s = 1 }', "step 1.fault: give count (ticks that raise) or for_s"),
    ('{ loop = "Control", kind = "raise", count = 0 }', "step 1.fault.count: expected a whole number >= 1, got 0"),
    ('{ loop = "Control", kind = "raise", for_s = 9 }', "step 1.fault.for_s: the fault ends at 10 s, not before"),
    ('{ loop = "Control", kind = "raise", device = "left" }', "step 1.fault.device: unknown key"),
])
def test_a_bad_loop_fault_is_named(write_scenario, fault, expected):
    assert expected in refused(write_scenario, f"[[step]]\nat_s = 1\nfault = {fault}\n")


def test_a_refused_write_is_not_checked_at_load_but_its_field_is(write_scenario):
    scenario = load_scenario(write_scenario("""
        [[step]]
        at_s = 1
        set = { linear_velocity_cmd = 2.5 }
        refused = true
    """))
    assert scenario.steps[0].refused and scenario.steps[0].set == {"linear_velocity_cmd": 2.5}
    assert scenario.steps[0].describe_actions() == "set (to be refused) linear_velocity_cmd = 2.5"
    message = refused(write_scenario, "[[step]]\nat_s = 1\nset = { linear_velocity_cmd = 2.5 }\n")
    assert "step 1.set.linear_velocity_cmd: " in message and "2.5" in message
    for body, expected in [
        ("set = { stop_reason = 'x' }\nrefused = true", "step 1.set.stop_reason: not an upper_io field"),
        ("refused = true\nexpect = { no_toast = 'x' }", "step 1.refused: refused = true needs a set"),
        ("refused = 'yes'\nset = { enabled = 1 }", "step 1.refused: expected true or false, got 'yes'"),
        ("refused = true\nset = { enabled = 1 }\nevery_s = 0.5\ncount = 2",
         "step 1.refused: a refused write is one step: it cannot repeat"),
    ]:
        assert expected in refused(write_scenario, "[[step]]\nat_s = 1\n" + body + "\n")


def test_the_reference_scenarios_all_load(tmp_path: Path):
    for path in sorted((Path(__file__).resolve().parents[2] / "carts" / "scenarios").glob("*.scenario.toml")):
        assert load_scenarios(path), path
