"""The simulators' command lines take the bench's own checks: a bad argument is exit 2 with one
line, a bad command on standard input is an ``error ...`` line and the interface goes on.

Seen before: in ``ladder sim canopen`` one bad stdin command (``fault 1 99999999999999999999999``)
killed the command interface for the rest of the run; ``--eds /etc/passwd``, a non-UTF-8
``--config`` and ``--pty-dir /nonexistent`` were tracebacks; ``--bms-state-of-charge 150|nan``,
``--bms-time-scale 0|inf``, ``--acceleration nan|-1`` and ``--baudrate 0`` were accepted; the
Modbus simulator answered ``fault -1`` with ``ok`` and set nothing, and ``delay 1e309`` silenced it.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from tests.support import start_ready_process

REPO = Path(__file__).resolve().parents[2]
LADDER = [sys.executable, "-m", "ladder", "sim"]


def bad(arguments: list[str], tmp_path: Path) -> str:
    result = subprocess.run(LADDER + arguments, cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert result.returncode == 2, (arguments, result.returncode, result.stderr[-2000:])
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in result.stderr, (arguments, result.stderr[-2000:])
    return lines[0]


@pytest.mark.timeout(120)
@pytest.mark.parametrize("arguments, named", [
    (["canopen", "--drive", "1", "--eds", "/etc/passwd"], "--eds /etc/passwd: not an EDS file"),
    (["canopen", "--bms", "10", "--bms-state-of-charge", "150"], "--bms-state-of-charge"),
    (["canopen", "--bms", "10", "--bms-state-of-charge", "nan"], "--bms-state-of-charge"),
    (["canopen", "--bms", "10", "--bms-time-scale", "0"], "--bms-time-scale"),
    (["canopen", "--bms", "10", "--bms-time-scale", "inf"], "--bms-time-scale"),
    (["canopen", "--drive", "1", "--bitrate", "0"], "--bitrate"),
    (["modbus", "drive", "--tcp", "127.0.0.1:0", "--acceleration", "nan"], "--acceleration"),
    (["modbus", "drive", "--tcp", "127.0.0.1:0", "--acceleration", "-1"], "--acceleration"),
    (["modbus", "drive", "--rtu", "/tmp/x", "--baudrate", "0"], "--baudrate"),
    (["modbus", "bms", "--tcp", "127.0.0.1:0", "--state-of-charge", "150"], "--state-of-charge"),
    (["modbus", "drive", "--tcp", "0.0.0.0:0"], "loopback address only"),
    (["serial", "--pty-dir", "/nonexistent"], "--pty-dir /nonexistent: no such folder"),
    (["serial", "--pty-dir", ".", "--baudrate", "0"], "--baudrate"),
    (["serial", "--pty-dir", ".", "--acceleration-rpm-s", "nan"], "--acceleration-rpm-s"),
], ids=lambda value: " ".join(value) if isinstance(value, list) else None)
def test_a_bad_argument_is_one_line_and_exit_2(tmp_path: Path, arguments: list[str], named: str):
    line = bad(arguments, tmp_path)
    assert named in line, line


@pytest.mark.timeout(60)
def test_a_config_that_is_not_utf8_is_one_line(tmp_path: Path):
    config = tmp_path / "cart.toml"
    config.write_bytes("[traction]\nname = \"caf\u00e9\"\n".encode("latin-1"))
    line = bad(["modbus", "drive", "--tcp", "127.0.0.1:0", "--config", str(config), "--table", "traction"], tmp_path)
    assert "not UTF-8" in line, line


def ask(process, command: str) -> str:
    """Send one command; its answer (the next line that answers it)."""
    start = len(process.lines)
    process.popen.stdin.write(command + "\n")
    process.popen.stdin.flush()
    return process.wait_for_line(lambda line: line.startswith(("ok ", "error ")), 10.0, start=start)


@pytest.mark.timeout(60)
def test_canopen_bad_commands_are_error_lines_and_the_interface_goes_on():
    with start_ready_process(LADDER + ["canopen", "--interface", "virtual", "--channel", "sim-commands",
                                       "--drive", "1"], stdin=subprocess.PIPE) as process:
        for command in ("fault 1 99999999999999999999999", "emcy 1 0x10000", "offset 1 nan", "fault 9",
                        "heartbeat 1 sideways", "jump 1"):
            answer = ask(process, command)
            assert answer.startswith("error "), (command, answer)
        assert ask(process, "heartbeat 1 off") == "ok heartbeat 1 off"
        assert ask(process, "fault 1 0x2310") == "ok fault 1 0x2310"


@pytest.mark.timeout(60)
def test_modbus_bad_commands_are_error_lines_and_change_nothing():
    with start_ready_process(LADDER + ["modbus", "drive", "--tcp", "127.0.0.1:0"], stdin=subprocess.PIPE) as process:
        for command in ("fault -1", "fault 0", "fault 0x10000", "delay 1e309", "delay -5", "delay nan",
                        "stall sideways", "silent maybe"):
            answer = ask(process, command)
            assert answer.startswith("error "), (command, answer)
        assert ask(process, "delay 10") == "ok delay 10"
        assert ask(process, "fault 0x2222") == "ok fault 0x2222"
