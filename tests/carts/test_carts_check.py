"""``ladder check``: the reference carts and their packaged configs pass; a broken plugin and a
broken config each fail with exit code 2 and a message naming what is wrong and where."""

from __future__ import annotations

import textwrap
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
CONFIGS = REPO / "carts" / "configs"


@pytest.mark.parametrize("cart", ["diff_drive", "modbus_vfd", "serial_drive"])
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
