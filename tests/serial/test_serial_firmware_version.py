"""The driver checks the firmware version at open() and refuses what it does not speak.

Before 0.5.4 replies differ (``r axis0.error`` answered ``0d``, ``w axis0.requested_state 8``
answered ``not implemented``), before 0.5.2 there is no ``sc``, before 0.5 velocities were
counts/s. Nothing but queries (a fence, the three version reads) may reach a refused controller.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import pytest

from drivers.base import DriveNotFoundError, DriveState
from drivers.serial.drive import FirmwareNotSupportedError, SerialDrive, SerialDriveSettings
from drivers.serial.ptypair import PtyPair
from drivers.serial.sim import SimulatedSerialDrive, build_parser, main
from tests.support import PYTHON, start_ready_process

pytestmark = pytest.mark.timeout(60)


def drive_on(pair: PtyPair, **settings: object) -> SerialDrive:
    """Patient timeouts: the simulated controller shares this process, which may be descheduled."""
    return SerialDrive(SerialDriveSettings.from_mapping(
        {"name": "x", "port": pair.driver_end, "timeout_s": 0.5, "stale_after_s": 1.0, **settings}
    ))


@pytest.mark.parametrize(
    ("firmware", "needs"),
    [
        ((0, 4, 12), "needs 0.5.4 or newer"),
        ((0, 5, 1), "needs 0.5.4 or newer"),
        ((0, 5, 3), "needs 0.5.4 or newer"),
        ((0, 6, 0), "needs 0.5.4 up to 0.5.x; 0.6 reports faults in axis0.active_errors"),
    ],
)
def test_unsupported_firmware_is_refused_at_open_naming_found_and_needed(
    serial_pair: PtyPair, firmware: tuple[int, int, int], needs: str
) -> None:
    with SimulatedSerialDrive(serial_pair.device_end, firmware=firmware) as simulator:
        drive = drive_on(serial_pair)
        with pytest.raises(FirmwareNotSupportedError) as raised:
            drive.open()
        found = ".".join(map(str, firmware))
        assert str(raised.value) == (
            f"serial drive 'x' on {serial_pair.driver_end}: firmware {found} is not supported ({needs})"
        )
        assert isinstance(raised.value, DriveNotFoundError) and raised.value.version == firmware
        # Only queries reached it (a fence and the three version reads): no command at all.
        assert simulator.requests == 4
        assert list(simulator.velocity_commands) == [] and list(simulator.state_requests) == []
        drive.close()


@pytest.mark.parametrize("firmware", [(0, 5, 4), (0, 5, 6)])
def test_supported_firmware_opens_and_is_reported(serial_pair: PtyPair, firmware, loop) -> None:
    with SimulatedSerialDrive(serial_pair.device_end, firmware=firmware):
        drive = drive_on(serial_pair)
        drive.open()
        try:
            assert drive.diagnostics()["firmware"] == ".".join(map(str, firmware))
            loop.reach_speed(drive, 300.0)
            assert drive.state is DriveState.ENABLED
        finally:
            drive.close()


@pytest.mark.timeout(60)
def test_a_controller_with_old_firmware_after_an_outage_keeps_the_drive_offline(
    serial_pair: PtyPair, loop
) -> None:
    with SimulatedSerialDrive(serial_pair.device_end):
        drive = drive_on(serial_pair, reconnect_max_s=0.2)
        drive.open()
        loop.reach_speed(drive, 300.0)
    serial_pair.stop()
    loop.until(drive, lambda: drive.state is DriveState.OFFLINE, 3.0)
    serial_pair.start()
    with SimulatedSerialDrive(serial_pair.device_end, firmware=(0, 5, 1)) as replaced:
        loop.until(drive, lambda: "firmware 0.5.1 is not supported" in str(drive.last_error), 5.0)
        assert "firmware 0.5.1 is not supported (needs 0.5.4 or newer)" in str(drive.last_error)
        assert drive.state is DriveState.OFFLINE
        # Told idle at zero (the safe thing for any controller), never enabled.
        assert all(velocity == 0.0 for _, velocity in replaced.velocity_commands)
        assert replaced.axis_state[0] != 8
    drive.close()


def test_the_simulator_command_serves_the_firmware_version_it_is_given(tmp_path: Path) -> None:
    simulator = start_ready_process(
        [PYTHON, "-m", "drivers.serial.sim", "--pty-dir", str(tmp_path), "--firmware", "0.4.12"],
        ready=lambda line: line.startswith("ready "), name="serial sim",
    )
    try:
        port = next(line for line in simulator.lines if line.startswith("ready ")).split(" ", 1)[1]
        drive = SerialDrive(SerialDriveSettings.from_mapping({"name": "x", "port": port}))
        with pytest.raises(FirmwareNotSupportedError, match=re.escape("firmware 0.4.12 is not supported")):
            drive.open()
        drive.close()
    finally:
        simulator.stop()


def test_simulator_help_names_its_program_and_every_mode(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exited:
        main(["--help"], prog="ladder sim serial")
    assert exited.value.code == 0
    text = capsys.readouterr().out
    assert text.startswith("usage: ladder sim serial ")
    for word in ("--pty-dir", "--port", "--garbage", "--silent", "--firmware", "--baudrate",
                 "--acceleration-rpm-s", "pty pair", "requested_state"):
        assert word in text, word
    actions = build_parser("ladder sim serial")._actions
    assert len(actions) >= 8 and all(action.help for action in actions), [a.dest for a in actions if not a.help]


def test_simulator_refuses_a_bad_firmware_version(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exited:
        main(["--pty-dir", os.devnull, "--firmware", "0.5"], prog="ladder sim serial")
    assert exited.value.code == 2
    assert "firmware version must be MAJOR.MINOR.REVISION" in capsys.readouterr().err
