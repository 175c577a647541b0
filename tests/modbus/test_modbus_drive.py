"""The Modbus drive against the simulated drive: TCP on loopback, RTU on a pty pair."""

from __future__ import annotations

import logging
import math

import pytest

from drivers.base import DriveNotFoundError, DriveState, WantedState
from drivers.config import ConfigError
from drivers.modbus.drive import ModbusDrive, ModbusDriveSettings
from drivers.modbus.registers import ModbusExceptionError
from drivers.modbus.sim import COMM_TIMEOUT_FAULT, DriveDynamics, SimulatedDrive, SimulatedModbusServer


def test_tcp_50hz_loop_drives_to_speed_and_reads_it_back(
    ticks_never_wait, loop, tcp_drive: ModbusDrive, sim_drive: SimulatedDrive
) -> None:
    durations = loop.reach_speed(tcp_drive, 1500.0)
    assert tcp_drive.state is DriveState.ENABLED
    assert tcp_drive.actual_velocity == pytest.approx(1500.0, abs=1.0)
    assert sim_drive.setpoint_rpm == pytest.approx(1500.0)
    # 3000 rpm/s: 0.5 s of ramp, so the loop saw intermediate speeds, not a jump.
    assert len(durations) >= 20
    ticks_never_wait(durations)
    tcp_drive.set_velocity(-800.0)
    loop.reach_speed(tcp_drive, -800.0)
    assert tcp_drive.actual_velocity == pytest.approx(-800.0, abs=1.0)
    assert tcp_drive.diagnostics()["errors"] == 0


@pytest.mark.timeout(60)
def test_rtu_on_pty_50hz_loop_drives_to_speed(ticks_never_wait, loop, pty_pair, sim_drive: SimulatedDrive) -> None:
    with SimulatedModbusServer([sim_drive], rtu_port=pty_pair.device_end, baudrate=115200):
        drive = ModbusDrive(
            ModbusDriveSettings.from_mapping(
                {"name": "rtu-vfd", "link": {"transport": "rtu", "serial_port": pty_pair.driver_end}}
            )
        )
        drive.open()
        try:
            durations = loop.reach_speed(drive, 1200.0)
            assert drive.actual_velocity == pytest.approx(1200.0, abs=1.0)
            ticks_never_wait(durations)
            assert drive.diagnostics()["errors"] == 0
        finally:
            drive.close()
        assert sim_drive.control == 0 and sim_drive.setpoint_rpm == 0.0


@pytest.mark.timeout(90)
def test_server_killed_mid_run_loop_keeps_ticking_and_reconnects(ticks_never_wait, loop, sim_process_factory, tcp_port: int) -> None:
    port = tcp_port
    server = sim_process_factory("drive", "--tcp", f"127.0.0.1:{port}").start()
    drive = ModbusDrive(
        ModbusDriveSettings.from_mapping(
            {"name": "vfd", "link": {"port": port, "reconnect_max_s": 0.5}}
        )
    )
    drive.open()
    try:
        loop.reach_speed(drive, 1000.0)
        assert drive.state is DriveState.ENABLED
        server.kill()

        durations = loop.until(drive, lambda: drive.state is DriveState.OFFLINE, 3.0)
        assert drive.state is DriveState.OFFLINE
        assert drive.actual_velocity == 0.0
        # Keep ticking while it is down: every tick stays short, errors are counted and shown.
        attempts_before = drive.diagnostics()["link_errors"]
        durations += loop.until(drive, lambda: False, 1.5)
        ticks_never_wait(durations)
        down = drive.diagnostics()
        # Reconnects back off (0.05, 0.1, 0.2, 0.4, 0.5 s ...) instead of one attempt per tick.
        assert 1 <= down["link_errors"] - attempts_before <= 8
        assert down["online"] is False and down["link_errors"] >= 1
        assert down["last_error"] and "vfd" in down["last_error"]

        sim_process_factory("drive", "--tcp", f"127.0.0.1:{port}").start()
        durations = loop.until_back_disabled(drive)  # not re-enabled on its own
        durations += loop.reach_speed(drive, 1000.0)  # enable() again
        assert drive.state is DriveState.ENABLED
        assert drive.actual_velocity == pytest.approx(1000.0, abs=1.0)
        ticks_never_wait(durations)
        assert drive.diagnostics()["reconnects"] >= 1
    finally:
        drive.close()


def test_silent_and_slow_server_never_block_the_tick(
    ticks_never_wait, loop, tcp_server: SimulatedModbusServer
) -> None:
    # The default 100 ms transaction timeout, so the silence is a link error before the
    # feedback goes stale (the tcp_drive fixture allows 500 ms).
    drive = ModbusDrive(ModbusDriveSettings.from_mapping({"name": "vfd", "link": {"port": tcp_server.port}}))
    drive.open()
    try:
        loop.reach_speed(drive, 500.0)
        tcp_server.silent = True
        durations = loop.until(drive, lambda: drive.state is DriveState.OFFLINE, 3.0)
        assert drive.state is DriveState.OFFLINE
        assert drive.diagnostics()["link_errors"] >= 1
        tcp_server.silent = False
        tcp_server.delay_s = 0.03  # answers later than a tick
        durations += loop.until_back_disabled(drive)
        durations += loop.reach_speed(drive, 700.0, seconds=10.0)
        assert drive.actual_velocity == pytest.approx(700.0, abs=1.0)
        ticks_never_wait(durations)
    finally:
        drive.close()


def test_exception_responses_are_typed_errors_naming_register_and_reason(
    loop, tcp_drive: ModbusDrive, tcp_server: SimulatedModbusServer, sim_drive: SimulatedDrive
) -> None:
    with pytest.raises(ModbusExceptionError) as read_only:
        tcp_drive.write_register("actual", 100.0)
    assert (read_only.value.register, read_only.value.address, read_only.value.code) == ("actual", 10, 2)
    assert "illegal data address" in str(read_only.value) and "vfd" in str(read_only.value)

    with pytest.raises(ModbusExceptionError) as out_of_range:
        tcp_drive.write_register("setpoint", 9000.0)
    assert (out_of_range.value.register, out_of_range.value.code) == ("setpoint", 3)
    assert "illegal data value" in str(out_of_range.value)

    # In the cyclic exchange a refusal is counted and kept, and the loop goes on.
    sim_drive.device_failure = True
    loop.until(tcp_drive, lambda: tcp_drive.diagnostics()["device_errors"] >= 3, 2.0)
    error = tcp_drive.last_error
    assert isinstance(error, ModbusExceptionError) and error.code == 4
    assert "server device failure" in tcp_drive.diagnostics()["last_error"]
    sim_drive.device_failure = False


def test_register_map_with_an_unmapped_address_is_refused_at_open(
    tcp_server: SimulatedModbusServer,
) -> None:
    drive = ModbusDrive(
        ModbusDriveSettings.from_mapping(
            {"link": {"port": tcp_server.port}, "registers": {"status": {"address": 40}}}
        )
    )
    with pytest.raises(ModbusExceptionError) as refused:
        drive.open()
    assert refused.value.register == "status" and refused.value.address == 40
    drive.close()


def test_open_with_no_server_names_the_drive_and_address(tcp_port: int) -> None:
    port = tcp_port
    drive = ModbusDrive(ModbusDriveSettings.from_mapping({"name": "nobody", "link": {"port": port}}))
    with pytest.raises(DriveNotFoundError, match=rf"nobody.*127\.0\.0\.1:{port}"):
        drive.open()
    drive.close()


def test_fault_bit_is_reported_and_reset_by_an_edge(
    ticks_never_wait, loop, tcp_drive: ModbusDrive, sim_drive: SimulatedDrive
) -> None:
    loop.reach_speed(tcp_drive, 300.0)
    sim_drive.inject_fault(0x2310)
    loop.until(tcp_drive, lambda: tcp_drive.state is DriveState.FAULT, 2.0)
    assert tcp_drive.state is DriveState.FAULT
    assert tcp_drive.fault is not None and tcp_drive.fault.code == 0x2310
    tcp_drive.reset_fault()
    durations = loop.reach_speed(tcp_drive, 300.0)
    assert tcp_drive.state is DriveState.ENABLED and tcp_drive.fault is None
    ticks_never_wait(durations)


@pytest.mark.parametrize(
    ("mapping", "named"),
    [
        ({"link": {"port": 70000}}, "port"),
        ({"link": {"transport": "rtu"}}, "serial_port"),
        ({"link": {"transport": "rtu", "serial_port": "/dev/ttyUSB0", "device_id": 0}}, "broadcast address"),
        ({"registers": {"setpoint": {"address": 1, "width": 24}}}, "width"),
        ({"registers": {"actual": {"address": 0}}}, "overlap"),
        ({"registers": {"control": {"address": 0}}}, "control"),
        ({"speed": 3}, "speed"),
        ({"registers": {"fault_texts": {"E23": "overcurrent"}}}, "fault_texts: key 'E23'"),
        ({"registers": {"actual": {"address": 65535, "width": 32}}}, "outside 0..65534"),
    ],
)
def test_bad_settings_are_clear_errors(mapping: dict, named: str) -> None:
    with pytest.raises(ConfigError, match=named):
        ModbusDriveSettings.from_mapping(mapping, "cart.toml [drives.left]")


@pytest.mark.timeout(120)
@pytest.mark.parametrize("pty_vanishes", [False, True], ids=["server-killed", "server-and-pty-gone"])
def test_rtu_server_killed_mid_run_loop_keeps_ticking_and_reconnects(
    ticks_never_wait, loop, sim_process_factory, pty_pair, pty_vanishes: bool
) -> None:
    def start_server():
        return sim_process_factory("drive", "--rtu", pty_pair.device_end).start()

    server = start_server()
    drive = ModbusDrive(
        ModbusDriveSettings.from_mapping(
            {
                "name": "rtu-vfd",
                "link": {"transport": "rtu", "serial_port": pty_pair.driver_end, "reconnect_max_s": 0.5},
            }
        )
    )
    drive.open()
    try:
        loop.reach_speed(drive, 1000.0)
        assert drive.state is DriveState.ENABLED
        errors_before = drive.diagnostics()["errors"]
        server.kill()
        if pty_vanishes:
            pty_pair.stop()

        durations = loop.until(drive, lambda: drive.state is DriveState.OFFLINE, 3.0)
        assert drive.state is DriveState.OFFLINE and drive.actual_velocity == 0.0
        durations += loop.until(drive, lambda: False, 1.0)  # keeps ticking while it is down
        ticks_never_wait(durations)
        down = drive.diagnostics()
        assert down["online"] is False
        assert down["link_errors"] >= 2 and down["errors"] > errors_before
        assert "rtu-vfd" in down["last_error"]

        if pty_vanishes:
            pty_pair.start()
        start_server()
        durations = loop.until_back_disabled(drive)  # not re-enabled on its own
        durations += loop.reach_speed(drive, 1000.0)  # enable() again
        assert drive.state is DriveState.ENABLED
        assert drive.actual_velocity == pytest.approx(1000.0, abs=1.0)
        ticks_never_wait(durations)
        # Back for good: a further second of ticks adds no error.
        errors_back = drive.diagnostics()["errors"]
        loop.until(drive, lambda: False, 1.0)
        assert drive.diagnostics()["errors"] == errors_back
        assert drive.state is DriveState.ENABLED
    finally:
        drive.close()


@pytest.mark.timeout(60)
def test_rtu_exception_codes_are_typed_errors_and_fault_texts_come_from_config(
    loop, pty_pair, sim_drive: SimulatedDrive
) -> None:
    with SimulatedModbusServer([sim_drive], rtu_port=pty_pair.device_end):
        drive = ModbusDrive(
            ModbusDriveSettings.from_mapping(
                {
                    "name": "rtu-vfd",
                    "link": {"transport": "rtu", "serial_port": pty_pair.driver_end},
                    "registers": {"fault_texts": {"0x2310": "overcurrent", "29952": "comm timeout"}},
                }
            )
        )
        drive.open()
        try:
            with pytest.raises(ModbusExceptionError) as read_only:
                drive.write_register("status", 1)
            assert (read_only.value.register, read_only.value.address, read_only.value.code) == ("status", 12, 2)
            with pytest.raises(ModbusExceptionError) as out_of_range:
                drive.write_register("setpoint", -7000.0)
            assert (out_of_range.value.register, out_of_range.value.code) == ("setpoint", 3)
            assert "rtu-vfd" in str(out_of_range.value) and "illegal data value" in str(out_of_range.value)

            loop.reach_speed(drive, 200.0)
            sim_drive.inject_fault(0x2310)
            loop.until(drive, lambda: drive.state is DriveState.FAULT, 2.0)
            assert drive.fault is not None and drive.fault.text == "overcurrent"
            assert drive.diagnostics()["errors"] == 0  # refused requests above were not cyclic
        finally:
            drive.close()


def open_drive_on_own_server(watchdog_s: float) -> tuple[SimulatedDrive, SimulatedModbusServer, ModbusDrive]:
    """A simulated device, a server the test may stop and start again on its port, an open drive."""
    sim_drive = SimulatedDrive(dynamics=DriveDynamics(watchdog_s=watchdog_s))
    server = SimulatedModbusServer([sim_drive], tcp=("127.0.0.1", 0)).start()
    drive = ModbusDrive(
        ModbusDriveSettings.from_mapping({"name": "vfd", "link": {"port": server.port, "reconnect_max_s": 0.2}})
    )
    try:
        drive.open()
    except Exception:
        server.stop()
        raise
    return sim_drive, server, drive


@pytest.mark.timeout(60)
def test_link_down_longer_than_drive_watchdog_comes_back_faulted_not_enabled(loop) -> None:
    sim_drive, server, drive = open_drive_on_own_server(watchdog_s=0.3)
    port = server.port
    try:
        loop.reach_speed(drive, 800.0)
        server.stop()  # nothing reaches the drive: its own watchdog (0.3 s) must stop it
        loop.until(drive, lambda: drive.state is DriveState.OFFLINE, 3.0)
        loop.until(drive, lambda: False, 0.5)
        server = SimulatedModbusServer([sim_drive], tcp=("127.0.0.1", port)).start()

        loop.until(drive, lambda: drive.state is DriveState.FAULT, 3.0)
        assert drive.state is DriveState.FAULT and drive.fault is not None
        assert drive.fault.code == COMM_TIMEOUT_FAULT
        loop.until(drive, lambda: False, 0.5)  # the driver does not reset on its own
        assert drive.state is DriveState.FAULT and not sim_drive.enabled
        assert sim_drive.fault_resets == 0 and abs(drive.actual_velocity) < 800.0

        drive.reset_fault()
        loop.reach_speed(drive, 800.0)
        assert drive.state is DriveState.ENABLED and sim_drive.fault_resets == 1
    finally:
        drive.close()
        server.stop()


@pytest.mark.timeout(60)
def test_lost_drive_forgets_its_commands_and_comes_back_disabled_until_enabled(
    ticks_never_wait, loop, caplog: pytest.LogCaptureFixture
) -> None:
    # No comm watchdog on the device: it would run on at 800 rpm for ever if the driver resumed.
    sim_drive, server, drive = open_drive_on_own_server(watchdog_s=60.0)
    port = server.port
    try:
        loop.reach_speed(drive, 800.0)
        server.stop()
        drive.reset_fault()  # asked just before the loss is forgotten with the rest
        caplog.set_level(logging.WARNING, logger="ladder.drivers.modbus")
        durations = loop.until(drive, lambda: drive.state is DriveState.OFFLINE, 3.0)
        assert drive.wanted_state is WantedState.DISABLED and drive.velocity_command == 0.0
        lost = [r for r in caplog.records if r.name == "ladder.drivers.modbus" and "forgotten" in r.getMessage()]
        assert len(lost) == 1 and "'vfd' lost (link down: vfd: " in lost[0].getMessage()
        durations += loop.until(drive, lambda: False, 0.3)
        assert sim_drive.enabled  # nothing reached the device while the link was down

        server = SimulatedModbusServer([sim_drive], tcp=("127.0.0.1", port)).start()
        durations += loop.until_back_disabled(drive)
        # The first words after the outage were "disabled, zero", not the enable in force before.
        assert not sim_drive.enabled and sim_drive.control == 0 and sim_drive.setpoint_rpm == 0.0
        assert sim_drive.fault_resets == 0
        ticks_never_wait(durations)

        drive.enable()
        drive.set_velocity(600.0)
        loop.until(drive, lambda: drive.state is DriveState.ENABLED and abs(drive.actual_velocity - 600.0) < 1.0, 5.0)
        assert drive.state is DriveState.ENABLED and sim_drive.setpoint_rpm == pytest.approx(600.0)
    finally:
        drive.close()
        server.stop()


def test_set_velocity_refuses_non_finite_numbers(tcp_drive: ModbusDrive) -> None:
    tcp_drive.set_velocity(100.0)
    for bad in (math.nan, math.inf, -math.inf, "100", True):
        with pytest.raises(ValueError, match=r"drive 'vfd'.*finite number"):
            tcp_drive.set_velocity(bad)
    assert tcp_drive._command_rpm == 100.0  # unchanged by the refused values
