"""Driver-level tests: a CiA 402 drive driven from a plain 50 Hz loop against the simulated drive."""

from __future__ import annotations

import time

import pytest

from drivers.base import DriveNotFoundError, DriverError, DriveState, WantedState
from drivers.canopen.cia402 import Cia402State
from drivers.canopen.drive import Cia402Drive
from drivers.canopen.settings import Cia402DriveSettings
from drivers.canopen.sim import SimulatedCia402Drive
from drivers.config import ConfigError, settings_from_mapping

from .conftest import THIRD_PARTY_EDS, TickLoop

NODE = 5


def enabled_drive(simulation, network, open_drive, **settings):
    sim = simulation.add(SimulatedCia402Drive(NODE, settings.get("eds_path")))
    drive = open_drive(node_id=NODE, **settings)
    loop = TickLoop(network, [drive])
    drive.enable()
    loop.run_until(lambda: drive.state is DriveState.ENABLED, 15)
    return sim, drive, loop


def test_enable_goes_from_switch_on_disabled_to_operation_enabled_within_10_ticks(
    simulation, network, open_drive
):
    sim = simulation.add(SimulatedCia402Drive(NODE))
    drive = open_drive(node_id=NODE)
    loop = TickLoop(network, [drive])
    loop.tick()
    drive.read()
    assert sim.cia402_state is Cia402State.SWITCH_ON_DISABLED
    assert drive.cia402_state is Cia402State.SWITCH_ON_DISABLED
    assert drive.state is DriveState.DISABLED
    drive.enable()
    ticks = loop.run_until(lambda: drive.state is DriveState.ENABLED, 10)
    assert sim.cia402_state is Cia402State.OPERATION_ENABLED
    assert ticks <= 10


def test_velocity_command_is_reached_and_held(simulation, network, open_drive):
    sim, drive, loop = enabled_drive(simulation, network, open_drive)
    drive.set_velocity(1500.0)
    # 6000 rpm/s acceleration: 0.25 s ramp plus the first-order tail; 2 s is plenty
    loop.run_until(lambda: abs(drive.actual_velocity - 1500.0) <= 5.0, 100)
    for _ in range(5):
        loop.tick()
    drive.read()
    assert drive.actual_velocity == pytest.approx(1500.0, abs=1.0)
    assert sim.target_velocity == 1500


def test_velocity_scale_converts_rpm_to_drive_units(simulation, network, open_drive):
    sim, drive, loop = enabled_drive(
        simulation, network, open_drive, velocity_units_per_rpm=10.0
    )
    drive.set_velocity(300.0)
    loop.run_until(lambda: abs(drive.actual_velocity - 300.0) <= 0.5, 100)
    assert sim.target_velocity == 3000


def test_quick_stop_brakes_to_zero_and_stays_in_quick_stop(simulation, network, open_drive):
    sim, drive, loop = enabled_drive(simulation, network, open_drive)
    drive.set_velocity(1000.0)
    loop.run_until(lambda: abs(drive.actual_velocity - 1000.0) <= 5.0, 100)
    drive.quick_stop()
    ticks = loop.run_until(
        lambda: drive.state is DriveState.QUICK_STOP and drive.actual_velocity == 0.0, 50
    )
    # 20000 rpm/s quick-stop ramp: 1000 rpm in 50 ms, a few ticks
    assert ticks <= 10
    assert sim.cia402_state is Cia402State.QUICK_STOP_ACTIVE
    drive.enable()
    loop.run_until(lambda: drive.state is DriveState.ENABLED, 10)


def test_emcy_fault_is_reported_typed_then_reset_and_enabled_again(
    simulation, network, open_drive
):
    sim, drive, loop = enabled_drive(simulation, network, open_drive)
    drive.set_velocity(500.0)
    loop.run_until(lambda: abs(drive.actual_velocity - 500.0) <= 5.0, 100)
    sim.inject_fault(0x2310)
    loop.run_until(lambda: drive.state is DriveState.FAULT, 10)
    assert drive.fault is not None
    assert drive.fault.code == 0x2310
    assert "0x2310" in drive.fault.text and "current" in drive.fault.text.lower()
    for _ in range(3):  # no reset asked: it stays in FAULT
        loop.tick()
    drive.read()
    assert drive.state is DriveState.FAULT
    drive.reset_fault()
    loop.run_until(lambda: drive.state is DriveState.ENABLED, 10)
    assert drive.fault is None
    loop.run_until(lambda: abs(drive.actual_velocity - 500.0) <= 5.0, 100)
    assert drive.diagnostics()["emcy_received"] >= 1


def test_fault_without_emcy_still_gives_a_fault(simulation, network, open_drive):
    sim, drive, loop = enabled_drive(simulation, network, open_drive)
    sim.fault_code = 0x5530
    sim.cia402_state = Cia402State.FAULT  # a drive that faults and says nothing
    loop.run_until(lambda: drive.state is DriveState.FAULT, 10)
    assert drive.fault is not None and "no EMCY" in drive.fault.text


@pytest.mark.timeout(30)
def test_heartbeat_loss_is_reported_and_zeroed_within_two_periods_then_recovers(
    simulation, network, open_drive
):
    period_s = 0.1
    sim, drive, loop = enabled_drive(simulation, network, open_drive, heartbeat_period_ms=100)
    drive.set_velocity(800.0)
    loop.run_until(lambda: abs(drive.actual_velocity - 800.0) <= 5.0, 100)
    stopped_at = time.monotonic()
    sim.stop_heartbeat()
    loop.run_until(lambda: drive.state is DriveState.OFFLINE, 50)
    noticed_after = time.monotonic() - stopped_at
    assert noticed_after <= 2 * period_s + 0.02, noticed_after  # + one tick of the loop
    assert drive.velocity_command == 0.0
    assert drive.wanted_state is WantedState.DISABLED
    assert "heartbeat" in drive.diagnostics()["offline_reason"]
    loop.tick()
    loop.tick()
    assert sim.target_velocity == 0  # the zeroed command reached the drive
    assert sim.cia402_state is Cia402State.SWITCH_ON_DISABLED

    sim.resume_heartbeat()
    loop.run_until(lambda: drive.state is DriveState.DISABLED, 100)
    assert drive.diagnostics()["recovered"] == 1
    for _ in range(5):  # recovered but not re-enabled until asked
        loop.tick()
    drive.read()
    assert drive.state is DriveState.DISABLED
    drive.enable()
    drive.set_velocity(200.0)
    loop.run_until(lambda: drive.state is DriveState.ENABLED, 10)
    loop.run_until(lambda: abs(drive.actual_velocity - 200.0) <= 5.0, 100)


@pytest.mark.timeout(30)
def test_power_cycled_drive_goes_offline_and_comes_back_configured(
    simulation, network, open_drive
):
    sim, drive, loop = enabled_drive(simulation, network, open_drive)
    sim.go_silent()
    loop.run_until(lambda: drive.state is DriveState.OFFLINE, 30)
    sim.resume(reboot=True)  # boots with default PDO mapping and no heartbeat: must be redone
    loop.run_until(lambda: drive.state is DriveState.DISABLED, 150)
    drive.enable()
    drive.set_velocity(-300.0)
    loop.run_until(lambda: abs(drive.actual_velocity + 300.0) <= 5.0, 100)


def test_unexpected_bootup_makes_the_drive_offline_and_it_is_reconfigured(
    simulation, network, open_drive
):
    sim, drive, loop = enabled_drive(simulation, network, open_drive)
    sim.power_on()  # a reset behind our back: boot-up, defaults
    loop.run_until(lambda: drive.diagnostics()["lost"] == 1, 10)
    loop.run_until(lambda: drive.diagnostics()["recovered"] == 1, 150)
    assert drive.state is DriveState.DISABLED  # recovered, not re-enabled on its own
    drive.enable()
    loop.run_until(lambda: drive.state is DriveState.ENABLED, 10)


def test_a_drive_that_never_boots_gives_a_clear_error(simulation, network):
    simulation.add(SimulatedCia402Drive(9), power_on=False)
    drive = Cia402Drive(network, Cia402DriveSettings(node_id=9, name="left", boot_timeout_s=0.3))
    started = time.monotonic()
    with pytest.raises(DriveNotFoundError) as raised:
        drive.open()
    assert time.monotonic() - started < 2.0
    message = str(raised.value)
    assert "'left'" in message and "node 9" in message and "boot-up" in message
    assert network.description in message
    drive.read()
    drive.write()  # a half-opened drive is inert, not a crash
    assert drive.state is DriveState.OFFLINE
    drive.close()


def test_drive_with_third_party_eds_is_driven_by_index(simulation, network, open_drive):
    sim, drive, loop = enabled_drive(
        simulation, network, open_drive, eds_path=THIRD_PARTY_EDS
    )
    assert sim.node.object_dictionary[0x6041].name == "StatWord"
    assert 0x2000 in sim.node.object_dictionary  # vendor objects are simply ignored
    drive.set_velocity(700.0)
    loop.run_until(lambda: abs(drive.actual_velocity - 700.0) <= 5.0, 100)


def test_eds_without_required_objects_is_refused_naming_them(
    simulation, network, open_drive, tmp_path
):
    source = open(THIRD_PARTY_EDS).read()
    broken = tmp_path / "no_velocity.eds"
    broken.write_text(source.replace("[60FF]", "[5FFF]").replace("=0x60FF\n", "=0x5FFF\n"))
    simulation.add(SimulatedCia402Drive(NODE))
    with pytest.raises(DriverError, match=r"lacks required object\(s\) 0x60FF"):
        open_drive(node_id=NODE, eds_path=str(broken))
    with pytest.raises(DriverError, match=r"EDS file .*missing\.eds"):
        open_drive(node_id=NODE, eds_path=str(tmp_path / "missing.eds"))


def test_two_drives_share_one_sync_per_tick(simulation, network, open_drive):
    sims = [simulation.add(SimulatedCia402Drive(node)) for node in (5, 6)]
    drives = [open_drive(node_id=node) for node in (5, 6)]
    loop = TickLoop(network, drives)
    syncs_before = network.syncs_sent
    for drive, rpm in zip(drives, (400.0, -400.0)):
        drive.enable()
        drive.set_velocity(rpm)
    loop.run_until(
        lambda: all(abs(abs(d.actual_velocity) - 400.0) <= 5.0 for d in drives), 100
    )
    assert network.syncs_sent - syncs_before == loop.ticks
    assert [s.target_velocity for s in sims] == [400, -400]


def test_close_disables_the_drive_and_stops_its_pdos(simulation, network, open_drive):
    sim, drive, loop = enabled_drive(simulation, network, open_drive)
    drive.set_velocity(300.0)
    loop.run_until(lambda: abs(drive.actual_velocity - 300.0) <= 5.0, 100)
    started = time.monotonic()
    drive.close()
    assert time.monotonic() - started <= drive.settings.close_timeout_s + 0.2
    assert sim.cia402_state is Cia402State.SWITCH_ON_DISABLED
    deadline = time.monotonic() + 1.0
    while sim.nmt_state != "PRE-OPERATIONAL" and time.monotonic() < deadline:
        time.sleep(0.005)  # the NMT frame is handled on the simulation's receive thread
    assert sim.nmt_state == "PRE-OPERATIONAL"
    drive.close()  # idempotent


# CiA 402 part 2, 0x6007 abort connection option code: what the drive does when its connection
# to the controller aborts (here: the controller's heartbeat stops, watched by 0x1016), and the
# state it is left in (a drive maker's manual, Bonfiglioli ACTIVE CUBE's CM-CAN: 2 and 3 end in
# "switch on disabled").
ABORT_CONNECTION = {
    "no_action": (0, Cia402State.OPERATION_ENABLED),
    "fault": (1, Cia402State.FAULT),  # "fault signal"
    "disable_voltage": (2, Cia402State.SWITCH_ON_DISABLED),  # "disable voltage command"
    "quick_stop": (3, Cia402State.SWITCH_ON_DISABLED),  # "quick stop command", then disabled
}
HEARTBEAT_ERROR = 0x8130  # CiA 301 EMCY "life guard error or heartbeat error"


@pytest.mark.parametrize("option", ABORT_CONNECTION)
def test_the_drive_acts_on_its_own_when_the_controller_heartbeat_stops_as_0x6007_says(
    simulation, network, open_drive, other_master, option
):
    code, end_state = ABORT_CONNECTION[option]
    sim, drive, loop = enabled_drive(
        simulation, network, open_drive, controller_heartbeat_timeout_ms=200, abort_connection_option=option
    )
    drive.set_velocity(600.0)
    loop.run_until(lambda: sim.velocity > 500, 100)
    # What the driver wrote, read back by python canopen's own master.
    node = other_master.add_node(NODE, "drivers/canopen/data/cia402_velocity_drive.eds")
    assert node.sdo[0x6007].raw == code
    # CiA 301: a heartbeat consumer watches from the first heartbeat it receives. Open and
    # enable take ~60 ms and the controller beats every 100 ms, so the drive may not have heard
    # one yet (the cause of this test failing now and then): wait for it, then stop beating.
    assert sim.controller_heartbeat_received.wait(2.0), "the drive never heard the controller"
    emergencies = []
    node.emcy.add_callback(emergencies.append)
    network._controller_heartbeat.stop()  # the controller "dies" (its heartbeat stops)
    deadline = time.monotonic() + 2.0
    while time.monotonic() < deadline and not emergencies:
        time.sleep(0.01)
    assert [e.code for e in emergencies] == [HEARTBEAT_ERROR]  # CiA 301's heartbeat event, always
    if code == 0:
        assert sim.cia402_state is Cia402State.OPERATION_ENABLED and sim.velocity > 500
        return
    deadline = time.monotonic() + 2.0
    while time.monotonic() < deadline and (sim.cia402_state is not end_state or abs(sim.velocity) > 0.5):
        sim.advance(time.monotonic())
        time.sleep(0.01)
    assert sim.cia402_state is end_state
    assert abs(sim.velocity) <= 0.5  # stopped: on the quick stop ramp, coasting, or from FAULT
    if code == 1:
        assert sim.fault_code == HEARTBEAT_ERROR


def test_a_bad_abort_connection_option_is_named():
    with pytest.raises(ConfigError, match="abort_connection_option: must be one of no_action, fault, "
                                          "disable_voltage, quick_stop .*got 'brake'"):
        settings_from_mapping(Cia402DriveSettings, {"node_id": 3, "abort_connection_option": "brake"}, "cart.toml")
    with pytest.raises(ConfigError, match="abort_connection_option: .*got 4"):
        settings_from_mapping(Cia402DriveSettings, {"node_id": 3, "abort_connection_option": 4}, "cart.toml")
    assert Cia402DriveSettings(node_id=3, abort_connection_option=-5).abort_connection_code == -5


def test_bus_errors_are_counted_and_never_raised(simulation, network, open_drive):
    sim, drive, loop = enabled_drive(simulation, network, open_drive)
    network.network.bus.shutdown()  # sends now fail with a CanError
    for _ in range(3):
        drive.read()
        drive.write()
        network.send_sync()
    diagnostics = drive.diagnostics()
    assert diagnostics["bus"]["send_errors"] >= 6
    assert diagnostics["rpdo_send_failed"] == 3
    assert "Error" in diagnostics["bus"]["last_send_error"]


def test_bad_settings_name_the_key_and_value():
    where = "cart.toml [drives.left]"
    with pytest.raises(ConfigError, match=r"cart.toml \[drives.left\]: node_id: .*200"):
        settings_from_mapping(Cia402DriveSettings, {"node_id": 200}, where)
    with pytest.raises(ConfigError, match="heartbeat_timeout_ms"):
        settings_from_mapping(
            Cia402DriveSettings,
            {"node_id": 3, "heartbeat_period_ms": 100, "heartbeat_timeout_ms": 50},
            where,
        )
    with pytest.raises(ConfigError, match="velocity_scale"):
        settings_from_mapping(Cia402DriveSettings, {"node_id": 3, "velocity_scale": 2}, where)
    settings = settings_from_mapping(
        Cia402DriveSettings, {"node_id": 3, "velocity_units_per_rpm": 4}, where
    )
    assert settings.velocity_units_per_rpm == 4.0 and settings.heartbeat_timeout_s == 0.15


def test_set_velocity_refuses_non_numbers(simulation, network, open_drive):
    simulation.add(SimulatedCia402Drive(NODE))
    drive = open_drive(node_id=NODE)
    with pytest.raises(ValueError, match="node 5.*nan"):
        drive.set_velocity(float("nan"))
    assert drive.velocity_command == 0.0


def test_an_sdo_request_that_got_no_answer_is_sent_again(simulation, network, open_drive):
    """A request lost on the bus (or answered too late) is sent again, ``sdo_tries`` in all."""

    class ForgetfulDrive(SimulatedCia402Drive):
        """Ignores the first SDO request after each boot-up, as if it never arrived."""

        def __init__(self, node_id: int) -> None:
            super().__init__(node_id)
            self.ignored = 0
            self._ignore_next = False

        def _reset(self, application: bool) -> None:
            self._ignore_next = True
            super()._reset(application)

        def _on_sdo(self, can_id: int, data: bytes, timestamp: float) -> None:
            if self._ignore_next:
                self._ignore_next = False
                self.ignored += 1
                return
            super()._on_sdo(can_id, data, timestamp)

    patient = simulation.add(ForgetfulDrive(7))
    open_drive(node_id=7, sdo_timeout_s=0.1)
    assert patient.ignored >= 1
    simulation.add(ForgetfulDrive(8))
    with pytest.raises(DriverError, match="No SDO response"):
        open_drive(node_id=8, sdo_timeout_s=0.1, sdo_tries=1)


def test_a_drive_whose_eds_has_no_0x6007_is_said_once_and_still_runs(simulation, network, open_drive, caplog):
    with caplog.at_level("WARNING", logger="ladder.drivers.canopen"):
        sim, drive, loop = enabled_drive(simulation, network, open_drive, eds_path=THIRD_PARTY_EDS)
        sim.power_on()  # a reboot: the drive is set up again (a recovery)
        loop.run_until(lambda: drive.diagnostics()["recovered"] == 1, 150)
    said = [r.getMessage() for r in caplog.records if "0x6007" in r.getMessage()]
    assert said == [f"{drive.describe()}: its EDS has no 0x6007 (abort connection option code): what the drive "
                    "does when it stops hearing this controller is its own default"]
