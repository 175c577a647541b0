"""``ladder check`` (and ``ladder run``) refuse what can only fail at start-up: exit 2, one line.

Seen before: ``ladder check`` said ``ok`` to two drives on one node id, a BMS on a drive's id and a
``controller_node_id`` equal to a device's (heartbeat 0x701 then shared); ``ladder run`` failed only
at start-up with exit 1, so systemd restarted it forever. An unresolved ``${can.channel}`` in a
config without ``[bench]`` passed ``check`` and failed ``run``; a plugin raising
KeyboardInterrupt at import exited 130 with a traceback.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
CONFIGS = REPO / "carts" / "configs"


def ladder(*arguments: str, cwd: Path = REPO) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "ladder", *arguments], cwd=cwd, capture_output=True, text=True,
                          timeout=60)


def one_line_exit_2(result: subprocess.CompletedProcess[str]) -> str:
    assert result.returncode == 2, (result.returncode, result.stdout[-1000:], result.stderr[-2000:])
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in result.stderr, result.stderr[-2000:]
    return lines[0]


def edited(tmp_path: Path, config: str, old: str, new: str) -> Path:
    text = (CONFIGS / config).read_text()
    assert old in text, (config, old)
    path = tmp_path / config
    path.write_text(text.replace(old, new, 1))
    return path


def table_line(config: str, table: str, key: str) -> str:
    """The line ``key = ...`` in ``[table]`` of a packaged config, as written."""
    inside = False
    for line in (CONFIGS / config).read_text().splitlines():
        if line.startswith("["):
            inside = line.strip() == f"[{table}]"
        elif inside and line.split("=")[0].strip() == key:
            return line
    raise AssertionError(f"{config} has no {key} in [{table}]")


@pytest.mark.timeout(120)
@pytest.mark.parametrize("table, key, value, named", [
    ("right", "node_id", "1", "right: node_id: 1 is [left]'s too"),
    ("battery", "node_id", "2", "battery: node_id: 2 is [right]'s too"),
    ("can", "controller_node_id", "1", "left: node_id: 1 is can.controller_node_id (this controller)'s too"),
])
def test_node_id_collisions_on_one_can_bus_are_refused(tmp_path: Path, table: str, key: str, value: str, named: str):
    for config in ("diff_drive.real.toml", "diff_drive.bench.toml"):
        line = table_line(config, table, key)
        path = edited(tmp_path, config, line, f"{key} = {value}")
        message = one_line_exit_2(ladder("check", "diff_drive", "--config", str(path)))
        assert named in message and str(path) in message, message
    run = ladder("run", "diff_drive", "--config", str(edited(tmp_path, "diff_drive.real.toml",
                                                             table_line("diff_drive.real.toml", table, key),
                                                             f"{key} = {value}")))
    assert named in one_line_exit_2(run), "ladder run refuses it before starting, as a config error"


@pytest.mark.timeout(60)
def test_unit_id_collisions_on_one_modbus_line_are_refused(tmp_path: Path):
    # the BMS moved onto the VFD's RS-485 line, at the VFD's unit: its answers would pass for the VFD's
    path = edited(tmp_path, "modbus_vfd.real.toml",
                  'link = { transport = "tcp", host = "192.168.10.20", port = 502, device_id = 2 }',
                  'link = { transport = "rtu", serial_port = "/dev/ttyUSB0", baudrate = 115200, device_id = 1 }')
    message = one_line_exit_2(ladder("check", "modbus_vfd", "--config", str(path)))
    assert "battery.link: device_id: 1 is [traction]'s too, on rtu:/dev/ttyUSB0" in message, message
    moved = edited(tmp_path, "modbus_vfd.real.toml",
                   'link = { transport = "tcp", host = "192.168.10.20", port = 502, device_id = 2 }',
                   'link = { transport = "rtu", serial_port = "/dev/ttyUSB0", baudrate = 115200, device_id = 2 }')
    assert ladder("check", "modbus_vfd", "--config", str(moved)).returncode == 0, "unit 2 on that line is fine"


@pytest.mark.timeout(60)
def test_a_placeholder_left_in_a_config_without_a_bench_is_refused(tmp_path: Path):
    path = edited(tmp_path, "diff_drive.real.toml", 'bus = { interface = "socketcan", channel = "can0" }',
                  'bus = { interface = "socketcan", channel = "${can.channel}" }')
    message = one_line_exit_2(ladder("check", "diff_drive", "--config", str(path)))
    assert "can.bus.channel: '${can.channel}' is a bench placeholder" in message, message
    assert "can.bus.channel" in one_line_exit_2(ladder("run", "diff_drive", "--config", str(path)))


@pytest.mark.timeout(60)
def test_a_plugin_interrupting_its_own_import_is_one_line(tmp_path: Path):
    plugin = tmp_path / "interrupting.py"
    plugin.write_text("raise KeyboardInterrupt\n")
    message = one_line_exit_2(ladder("check", f"{plugin}:Cart", cwd=tmp_path))
    assert "raised KeyboardInterrupt" in message, message
