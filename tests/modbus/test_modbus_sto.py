"""Safe Torque Off on the simulated Modbus VFD, held to how ABB ACS580 / ACS880 drives report it
(their firmware manuals' fault list: 5091 "Safe torque off", the STO input open; codes are shown
in hexadecimal, so the fault-code register reads 0x5091):

=======================================  ===============================================
what happens                             what the drive does
=======================================  ===============================================
STO opens while running                  trips: status word's fault bit, fault code 0x5091,
                                         no torque (the motor runs down, not braked)
STO opens while stopped                  nothing to see yet
a start (enable bit) with STO open       trips with 0x5091
fault reset with STO still open          does not take: the trip stays
fault reset once STO is closed           clears; the drive starts again
=======================================  ===============================================

The drive's registers are read by modbus-tk (a Modbus stack not built on pymodbus); the driver
side checks that ``ModbusDrive`` names it ``STO active: drive cannot enable``."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from drivers.base import DriveState
from drivers.modbus.drive import ModbusDrive, ModbusDriveSettings
from drivers.modbus.sim import SimulatedDrive, SimulatedModbusServer

UNIT = 1
ABB_SAFE_TORQUE_OFF = 0x5091  # written out from the maker's fault list, not taken from the simulator
# The register map's defaults (drivers.modbus.registers.DriveRegisterMap), as a config would give them.
CONTROL, STATUS, FAULT_CODE = 0, 12, 13
ENABLE, FAULT_RESET = 1 << 0, 1 << 7
STATUS_ENABLED, STATUS_FAULT = 1 << 0, 1 << 3


@pytest.fixture
def drive() -> SimulatedDrive:
    return SimulatedDrive(device_id=UNIT)


@pytest.fixture
def server(drive: SimulatedDrive) -> Iterator[SimulatedModbusServer]:
    with SimulatedModbusServer([drive], tcp=("127.0.0.1", 0)) as server:
        yield server


@pytest.fixture
def master(modbus_tk, server) -> Iterator[object]:
    tcp_master = modbus_tk.modbus_tcp.TcpMaster("127.0.0.1", server.port, timeout_in_sec=2.0)
    yield tcp_master
    tcp_master.close()


def _status_and_fault(modbus_tk, master) -> tuple[int, int]:
    status, fault = master.execute(UNIT, modbus_tk.defines.READ_HOLDING_REGISTERS, STATUS, 2)
    return status, fault


def _control(modbus_tk, master, word: int) -> None:
    master.execute(UNIT, modbus_tk.defines.WRITE_SINGLE_REGISTER, CONTROL, output_value=word)


@pytest.mark.timeout(30)
def test_sto_opening_while_running_trips_with_the_abb_code(modbus_tk, master, drive):
    _control(modbus_tk, master, ENABLE)
    assert _status_and_fault(modbus_tk, master) == (STATUS_ENABLED, 0)

    drive.open_sto()
    status, fault = _status_and_fault(modbus_tk, master)
    assert status & STATUS_FAULT and not status & STATUS_ENABLED
    assert fault == ABB_SAFE_TORQUE_OFF

    _control(modbus_tk, master, FAULT_RESET)  # the input is still open
    _control(modbus_tk, master, 0)
    assert _status_and_fault(modbus_tk, master) == (STATUS_FAULT, ABB_SAFE_TORQUE_OFF)

    drive.close_sto()
    _control(modbus_tk, master, FAULT_RESET)
    _control(modbus_tk, master, ENABLE)
    assert _status_and_fault(modbus_tk, master) == (STATUS_ENABLED, 0)


@pytest.mark.timeout(30)
def test_a_start_with_sto_open_trips(modbus_tk, master, drive):
    drive.open_sto()
    assert _status_and_fault(modbus_tk, master) == (0, 0)  # stopped: nothing to see yet
    _control(modbus_tk, master, ENABLE)
    assert _status_and_fault(modbus_tk, master) == (STATUS_FAULT, ABB_SAFE_TORQUE_OFF)


def test_a_motor_whose_torque_is_off_runs_down_unbraked():
    now = [0.0]
    drive = SimulatedDrive(device_id=UNIT, clock=lambda: now[0])
    drive.on_write({"control": [ENABLE], "setpoint": drive.registers["setpoint"].encode(1500.0)})
    for _ in range(10):  # 1 s at 3000 rpm/s: at speed
        now[0] += 0.1
        drive.on_write({"control": [ENABLE]})
    assert drive.actual_rpm == pytest.approx(1500.0)
    drive.open_sto()
    now[0] += 0.1
    drive.values()
    # Disabled it runs down at the ramp rate (3000 rpm/s), a fault would brake it at 12000 rpm/s.
    assert drive.actual_rpm == pytest.approx(1500.0 - 300.0)


@pytest.mark.timeout(60)
def test_the_driver_names_sto_and_starts_again_only_after_the_release(ticks_never_wait, loop, drive, server):
    settings = ModbusDriveSettings.from_mapping({
        "name": "vfd",
        "link": {"port": server.port, "timeout_s": 0.5},
        "registers": {"sto_fault_code": ABB_SAFE_TORQUE_OFF},
    })
    vfd = ModbusDrive(settings)
    vfd.open()
    try:
        loop.reach_speed(vfd, 300.0)
        drive.open_sto()
        loop.until(vfd, lambda: vfd.state is DriveState.FAULT, 2.0)
        assert vfd.fault is not None and vfd.fault.code == ABB_SAFE_TORQUE_OFF
        assert vfd.fault.text.startswith("vfd: STO active: drive cannot enable")
        assert vfd.fault.detail == {"sto": True}

        vfd.reset_fault()
        loop.until(vfd, lambda: drive.fault_resets >= 1, 2.0)
        loop.until(vfd, lambda: False, 0.3)
        assert vfd.state is DriveState.FAULT and "STO active" in vfd.fault.text

        drive.close_sto()
        vfd.reset_fault()
        durations = loop.reach_speed(vfd, 300.0)
        assert vfd.state is DriveState.ENABLED and vfd.fault is None
        ticks_never_wait(durations)
    finally:
        vfd.close()
