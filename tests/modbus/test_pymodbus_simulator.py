"""The Modbus drive against pymodbus's OWN simulator (JSON device config), not a peer of ours."""

from __future__ import annotations

import pytest

from drivers.base import DriveState
from drivers.modbus.drive import ModbusDrive, ModbusDriveSettings
from drivers.modbus.registers import ModbusExceptionError


def make_drive(port: int) -> ModbusDrive:
    return ModbusDrive(
        ModbusDriveSettings.from_mapping(
            {"name": "pm-vfd", "link": {"port": port, "reconnect_max_s": 0.5}}
        )
    )


@pytest.mark.timeout(90)
def test_drive_to_speed_exceptions_and_restart_against_pymodbus_simulator(ticks_never_wait, loop, pymodbus_simulator) -> None:
    drive = make_drive(pymodbus_simulator.port)
    drive.open()
    try:
        durations = loop.reach_speed(drive, 1234.0)
        assert drive.actual_velocity == pytest.approx(1234.0, abs=0.01)
        ticks_never_wait(durations)

        with pytest.raises(ModbusExceptionError) as read_only:
            drive.write_register("status", 1)
        assert (read_only.value.register, read_only.value.address, read_only.value.code) == ("status", 12, 2)

        pymodbus_simulator.kill()
        durations = loop.until(drive, lambda: drive.state is DriveState.OFFLINE, 3.0)
        assert drive.state is DriveState.OFFLINE and drive.diagnostics()["link_errors"] >= 1
        pymodbus_simulator.start()
        durations += loop.until_back_disabled(drive)  # not re-enabled on its own
        durations += loop.reach_speed(drive, -400.0)  # enable() again
        assert drive.actual_velocity == pytest.approx(-400.0, abs=0.01)
        assert drive.diagnostics()["reconnects"] >= 1
        ticks_never_wait(durations)
    finally:
        drive.close()


def test_unmapped_register_refused_by_pymodbus_simulator(pymodbus_simulator) -> None:
    drive = ModbusDrive(
        ModbusDriveSettings.from_mapping(
            {"link": {"port": pymodbus_simulator.port}, "registers": {"fault_code": {"address": 30}}}
        )
    )
    with pytest.raises(ModbusExceptionError) as refused:
        drive.open()
    assert (refused.value.register, refused.value.address, refused.value.code) == ("fault_code", 30, 2)
    drive.close()

