"""``ladder check``: the reference carts and their packaged configs pass; a broken plugin and a
broken config each fail with exit code 2 and a message naming what is wrong and where."""

from __future__ import annotations

import re
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest

from bench.config import ScriptStep
from ladder import CartDefinition, upper_io
from ladder.session import check_script, run_script
from ladder.testing import SteppedHost

REPO = Path(__file__).resolve().parents[2]
CONFIGS = REPO / "carts" / "configs"


@pytest.mark.parametrize("cart", ["diff_drive", "modbus_vfd", "modbus_steer", "serial_drive"])
def test_check_lists_loops_fields_and_validates_every_packaged_config(ladder, cart):
    result = ladder("check", cart)
    assert result.returncode == 0, result
    for loop, interval in (("Control", 20), ("Battery", 200), ("Diagnostics", 1000)):
        assert f"loop {loop}: every {interval} ms" in result.stdout
    assert "upper_io enabled = True" in result.stdout
    assert f"{cart}.bench.toml: ok (bench simulators:" in result.stdout
    assert f"{cart}.real.toml: ok" in result.stdout


def test_check_on_a_broken_plugin_names_the_file_and_the_error(ladder, tmp_path: Path):
    plugin = tmp_path / "typo_cart.py"
    plugin.write_text(textwrap.dedent(
        """
        from carts.diff_drive import DiffDriveCart
        from ladder import LadderLogic, use_ladder_logic

        class TypoCart(DiffDriveCart):
            @use_ladder_logic(interval_ms=0)
            class Extra(LadderLogic["TypoCart"]):
                def operation(self, iteration):
                    pass
        """
    ))
    result = ladder("check", f"{plugin}:TypoCart")
    assert result.returncode == 2, result
    assert "loop Extra: use_ladder_logic parameter 'interval_ms'" in result.stderr, result
    assert "0" in result.stderr

    plugin.write_text("from carts.diff_drive import DiffDriveCart\nimport no_such_driver_package\n")
    result = ladder("check", f"{plugin}:TypoCart")
    assert result.returncode == 2, result
    assert "typo_cart.py" in result.stderr and "no_such_driver_package" in result.stderr, result


@pytest.mark.parametrize(
    "change, message",
    [
        # a value of the wrong type: file, table, key and value
        (("node_id = 2\n", 'node_id = "two"\n'), "right: node_id: expected int, got 'two'"),
        # an unknown key inside a table
        (("gear_ratio = 10.0\n", "gear_ratio = 10.0\ngear_ration = 12\n"), "cart: gear_ration: unknown setting"),
        # a range check of the cart's own settings
        (("battery_recovered_percent = 30\n", "battery_recovered_percent = 10\n"),
         "cart: battery_recovered_percent: must be above low_battery_percent (20.0)"),
        # an unknown table
        (("[battery]\n", "[batery]\n"), "batery: unknown table"),
        # a loop override for a loop the cart does not have
        (("[loops.Control]\n", "[loops.Contrl]\n"), "loops.Contrl: cart DiffDriveCart has no loop 'Contrl'"),
        # a python-can interface name that does not exist
        (('interface = "socketcan"', 'interface = "sockettcan"'), "unknown CAN interface 'sockettcan'"),
    ],
    ids=["wrong-type", "unknown-key", "range", "unknown-table", "unknown-loop", "unknown-interface"],
)
def test_check_on_a_broken_config_names_file_key_and_value(ladder, tmp_path: Path, change, message):
    original, broken = change
    text = (CONFIGS / "diff_drive.real.toml").read_text()
    assert original in text
    config = tmp_path / "cart.toml"
    config.write_text(text.replace(original, broken, 1))
    result = ladder("check", "diff_drive", "--config", str(config))
    assert result.returncode == 2, result
    assert f"ladder: {config}: " in result.stderr, result
    assert message in result.stderr, result


def test_check_shows_a_loop_interval_override(ladder, tmp_path: Path):
    config = tmp_path / "cart.toml"
    text = (CONFIGS / "diff_drive.real.toml").read_text()
    config.write_text(text.replace("[loops.Control]\ninterval_ms = 20", "[loops.Control]\ninterval_ms = 10"))
    result = ladder("check", "diff_drive", "--config", str(config))
    assert result.returncode == 0, result
    assert "loop Control: every 10 ms" in result.stdout


def test_a_bench_config_with_a_bad_simulator_is_refused_before_anything_starts(ladder, tmp_path: Path):
    config = tmp_path / "bench.toml"
    text = (CONFIGS / "modbus_vfd.bench.toml").read_text()
    config.write_text(text.replace('kind = "modbus"', 'kind = "modbuss"'))
    result = ladder("bench", "modbus_vfd", "--config", str(config), "--duration", "1", "--no-dashboard")
    assert result.returncode == 2, result
    assert f"{config}: bench.simulator[0]: kind: unknown simulator 'modbuss'" in result.stderr, result


def test_a_bench_script_naming_no_upper_io_field_is_refused(ladder, tmp_path: Path):
    config = tmp_path / "bench.toml"
    text = (CONFIGS / "serial_drive.bench.toml").read_text()
    config.write_text(text.replace("set = { speed_cmd = 0.6 }", "set = { speed = 0.6 }"))
    result = ladder("check", "serial_drive", "--config", str(config))
    assert result.returncode == 2, result
    assert "bench.script[0].set: speed: not an upper_io field of SerialDriveCart" in result.stderr, result


@pytest.mark.parametrize(
    "cart, variant, change, message",
    [
        ("serial_drive", "real", ("max_speed_mps = 1.5\n", "max_speed_mps = nan\n"),
         "cart: max_speed_mps: must be a finite number, got nan"),
        ("serial_drive", "real", ("timeout_s = 0.05\n", "timeout_s = inf\n"),
         "traction: timeout_s: must be a finite number, got inf"),
        ("modbus_vfd", "real", ("timeout_s = 0.05", "timeout_s = -inf"),
         "traction.link: timeout_s: must be a finite number, got -inf"),
        ("diff_drive", "real", ("gear_ratio = 10.0\n", "gear_ratio = 1e300\n"),
         "cart: gear_ratio: must be a number from -1e+09 to 1e+09, got 1e+300"),
        ("serial_drive", "real", ("checksum = true\n", "checksum = true\nstatus_every = 1" + "0" * 30 + "\n"),
         "traction: status_every: must be a whole number from -9223372036854775808 to 9223372036854775807"),
        ("modbus_vfd", "real", ("scale = 0.01", "scale = nan"),
         "traction.registers.actual: scale: must be a finite number, got nan"),
        ("serial_drive", "real", ("max_speed_mps = 1.5\n", "max_speed_mps = 1.5\nlow_battery_speed_factor = 4.0\n"),
         "cart: low_battery_speed_factor: must be 0 .. 1, got 4.0"),
        # a loop interval the loop thread cannot wait (1e300 ms killed it at run time)
        ("diff_drive", "real", ("[loops.Control]\ninterval_ms = 20", "[loops.Control]\ninterval_ms = 1e300"),
         "loops.Control: interval_ms: must be"),
        ("diff_drive", "real", ("[loops.Control]\ninterval_ms = 20",
                                "[loops.Control]\ninterval_ms = 20\nresume_retry_delay = inf"),
         "loops.Control: resume_retry_delay: must be"),
        ("diff_drive", "bench", ("at_s = 1.0\n", "at_s = nan\n"),
         "bench.script[0]: at_s: must be a finite number, got nan"),
        ("diff_drive", "bench", ("bms_state_of_charge = 80.0\n", "bms_state_of_charge = 180.0\n"),
         "bench.simulator[0]: bms_state_of_charge: must be 0 .. 100, got 180.0"),
    ],
    ids=["nan-speed", "inf-timeout", "inf-in-inline-table", "huge-float", "huge-int", "nan-register-scale",
         "declared-range", "huge-interval", "inf-retry-delay", "nan-script-time", "bench-range"],
)
def test_check_refuses_non_finite_and_absurd_numbers(ladder, tmp_path: Path, cart, variant, change, message):
    original, broken = change
    text = (CONFIGS / f"{cart}.{variant}.toml").read_text()
    assert original in text
    config = tmp_path / "cart.toml"
    config.write_text(text.replace(original, broken, 1))
    result = ladder("check", cart, "--config", str(config))
    assert result.returncode == 2, result
    assert result.stderr.count("\n") == 1 and "Traceback" not in result.stderr, result
    assert result.stderr.startswith(f"ladder: {config}: "), result
    assert message in result.stderr, result


@pytest.mark.parametrize(
    "value, message",
    [
        ('"fast"', "bench.script[0].set: speed_cmd: expected float, got 'fast'"),
        ('"0.6"', "bench.script[0].set: speed_cmd: expected float, got '0.6'"),  # TOML has numbers
        ("nan", "bench.script[0].set: speed_cmd: expected a finite float, got nan"),
        ("true", "bench.script[0].set: speed_cmd: expected float, got True"),
        ("[0.6]", "bench.script[0].set: speed_cmd: expected float, got [0.6]"),
        ("9.0", "bench.script[0].set: speed_cmd: 9.0 is above maximum 2.0"),
    ],
    ids=["word", "number-as-text", "nan", "bool", "array", "above-maximum"],
)
def test_a_bench_script_value_is_checked_with_the_fields_rules(ladder, tmp_path: Path, value, message):
    config = tmp_path / "bench.toml"
    text = (CONFIGS / "serial_drive.bench.toml").read_text()
    config.write_text(text.replace("set = { speed_cmd = 0.6 }", f"set = {{ speed_cmd = {value} }}"))
    result = ladder("check", "serial_drive", "--config", str(config))
    assert result.returncode == 2, result
    assert result.stderr == f"ladder: {config}: {message}\n", result


def test_a_bench_script_bool_field_takes_only_true_or_false(ladder, tmp_path: Path):
    config = tmp_path / "bench.toml"
    text = (CONFIGS / "serial_drive.bench.toml").read_text()
    config.write_text(text.replace("set = { speed_cmd = 0.6 }", "set = { speed_cmd = 0.6, enabled = 1 }"))
    result = ladder("check", "serial_drive", "--config", str(config))
    assert result.returncode == 2, result
    assert result.stderr == f"ladder: {config}: bench.script[0].set: enabled: expected bool, got 1\n", result


def test_the_bench_script_writes_each_value_as_its_fields_type():
    """A whole number in TOML for a float field is written as that float, never as an int."""

    class Cart(CartDefinition):
        speed_cmd = upper_io(0.0, minimum=-2.0, maximum=2.0)
        gear = upper_io(1)

    script = (ScriptStep(at_s=0.0, set={"speed_cmd": 1, "gear": 2.0}),)
    check_script(Cart, script, "bench.toml")
    with SteppedHost(Cart) as host:
        run_script(host, script, time.monotonic(), threading.Event())
        assert host.cart.speed_cmd == 1.0 and type(host.cart.speed_cmd) is float
        assert host.cart.gear == 2 and type(host.cart.gear) is int


def test_the_bench_peers_command_names_an_unreadable_config_in_one_line(tmp_path: Path):
    config = tmp_path / "bench.toml"
    config.write_bytes("speed = 1\n".encode("utf-16"))
    result = subprocess.run([sys.executable, "-m", "bench", "peers", "--config", str(config)],
                            cwd=REPO, capture_output=True, text=True, timeout=60)
    assert result.returncode == 2, result.stderr
    assert result.stderr == f"simulators: {config}: is UTF-16 text (it starts with a UTF-16 byte-order mark); " \
                            "TOML files must be UTF-8\n"


# --- one format for every config error: FILE: TABLE: KEY: message ------------------------------

ERROR_LINE = re.compile(r"^ladder: (?P<file>[^:]+): (?P<table>[^:]+): (?P<key>[^:]+): (?P<message>.+)$", re.M)


@pytest.mark.parametrize(
    "cart, change, table, key, message",
    [
        ("modbus_vfd", ('"${vfd.port}"', '"${vfd.prot}"'), "traction.link", "port",
         "${vfd.prot} names no simulator value (known: ${vfd.host}, ${vfd.port})"),
        ("serial_drive", ('"${odrive.port}"', '"${odrive.path}"'), "traction", "port",
         "${odrive.path} names no simulator value (known: ${odrive.port})"),
        ("modbus_vfd", ('kind = "modbus"', 'kind = "modbuss"'), "bench.simulator[0]", "kind",
         "unknown simulator 'modbuss' (known: canopen, modbus, serial)"),
        ("modbus_vfd", ('drive_table = "traction"', 'drive_table = "tracton"'), "bench.simulator[0]",
         "drive_table", "names cart table [tracton], which the config does not have"),
        ("diff_drive", ("node_id = 2\n", 'node_id = "two"\n'), "right", "node_id", "expected int, got 'two'"),
    ],
    ids=["placeholder-in-a-nested-table", "placeholder", "simulator", "simulator-table", "cart-setting"],
)
@pytest.mark.parametrize("command", ["check", "bench"])
def test_every_config_error_reads_file_table_key_message(ladder, tmp_path: Path, command, cart, change,
                                                         table, key, message):
    original, broken = change
    text = (CONFIGS / f"{cart}.bench.toml").read_text()
    assert original in text
    config = tmp_path / "bench.toml"
    config.write_text(text.replace(original, broken, 1))
    extra = ["--duration", "1", "--no-dashboard"] if command == "bench" else []
    result = ladder(command, cart, "--config", str(config), *extra)
    assert result.returncode == 2, result
    found = ERROR_LINE.search(result.stderr)
    assert found, result
    assert found.groupdict() == {"file": str(config), "table": table, "key": key, "message": message}, result
    assert "Traceback" not in result.stderr


def test_placeholders_in_lists_and_at_the_top_level_name_where_they_are():
    from bench import substitute
    from drivers.config import ConfigError

    values = {"can": {"channel": "bench-bus"}}
    assert substitute({"can": {"bus": {"channel": "${can.channel}"}}}, values, "f.toml") == {
        "can": {"bus": {"channel": "bench-bus"}}}
    for config, where in [
        ({"can": {"bus": {"channel": "${can.chanel}"}}}, "f.toml: can.bus: channel: "),
        ({"axis": {"ports": ["/dev/a", "${can.x}"]}}, "f.toml: axis: ports[1]: "),
        ({"port": "${odrive.port}"}, "f.toml: port: "),
    ]:
        with pytest.raises(ConfigError) as raised:
            substitute(config, values, "f.toml")
        assert str(raised.value).startswith(where), str(raised.value)
        assert str(raised.value).endswith("names no simulator value (known: ${can.channel})")


# --- ladder run: a config is needed; a drive that does not answer is one line ------------------


def test_run_without_a_config_is_a_usage_error_not_an_init_failure(ladder):
    result = ladder("run", "diff_drive")
    assert result.returncode == 2, result  # systemd does not restart on 2
    assert "ladder: run needs --config FILE (the deployment config); for simulated drives use ladder bench" in result.stderr
    assert "init()" not in result.stderr


def test_drives_that_do_not_answer_are_one_line_exit_1_and_no_summary(ladder, tmp_path: Path):
    text = (CONFIGS / "diff_drive.bench.toml").read_text()
    config = tmp_path / "no_drives.toml"
    cart_part = text[: text.index("[bench]")].replace("${can.interface}", "virtual")
    config.write_text(cart_part.replace("${can.channel}", "diff-drive-bench"))  # the bench's bus, nothing on it
    result = ladder("run", "diff_drive", "--config", str(config))
    print(result.stderr)
    assert result.returncode == 1, result
    failures = [line for line in result.stderr.splitlines() if "init() failed" in line]
    assert len(failures) == 1 and failures[0].startswith(
        "ladder: cart DiffDriveCart: init() failed: CiA 402 drive 'left' (node 1) on virtual:diff-drive-bench "
        "sent no boot-up"), result
    assert "Traceback" not in result.stderr and result.stdout == "", result
    assert "drives stopped and links closed" in result.stderr  # shutdown() still ran
