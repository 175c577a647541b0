"""End to end under CartHost (real threads, real clock): a 50 Hz drive loop with a DaemonVal on
setpoint vs actual, and a 5 Hz BMS loop, against the simulated Modbus peers and pymodbus's own."""

from __future__ import annotations

import threading
from typing import Any

import pytest

from drivers.base import DriveState
from drivers.modbus.battery import ModbusBattery, ModbusBatterySettings
from drivers.modbus.drive import ModbusDrive, ModbusDriveSettings
from drivers.modbus.sim import SimulatedBattery, SimulatedDrive, SimulatedModbusServer
from ladder import CartDefinition, CartHost, LadderLogic, lower_io, monitor, upper_io, use_ladder_logic


class ModbusTestCart(CartDefinition):
    """One Modbus drive and optionally a Modbus BMS; trips to disabled when the drive stops following."""

    v_cmd = upper_io(0.0)
    v_est = lower_io(0.0)
    soc = lower_io(float("nan"))
    volts = lower_io(float("nan"))
    trips = monitor(0)

    def init(self) -> None:
        self.at_speed = threading.Event()
        self.tripped = threading.Event()
        self.recovered = threading.Event()
        self.battery_read = threading.Event()
        self.drive = ModbusDrive(ModbusDriveSettings.from_mapping(self.config["drive"], "test cart drive"))
        self.drive.open()
        self.battery = None
        if "battery" in self.config:
            self.battery = ModbusBattery(ModbusBatterySettings.from_mapping(self.config["battery"], "test cart battery"))
            self.battery.open()
        self.drive.enable()

    def shutdown(self) -> None:
        if getattr(self, "drive", None) is not None:
            self.drive.close()
        if getattr(self, "battery", None) is not None:
            self.battery.close()

    def on_follow(self, agree: bool) -> None:
        if agree:
            self.recovered.set()
            return
        self.trips += 1
        self.drive.disable()  # a drive that does not follow is not left enabled
        self.tripped.set()

    @use_ladder_logic(interval_ms=20)
    class DriveLoop(LadderLogic["ModbusTestCart"]):
        def operation(self, iteration: int) -> None:
            cart = self.cart
            cart.drive.read()
            cart.v_est = cart.drive.actual_velocity
            if cart.drive.state is DriveState.ENABLED:
                self.daemon_val(cart.v_cmd, cart.v_est, 50.0, 400.0, cart.on_follow)
            if cart.v_cmd and abs(cart.v_est - cart.v_cmd) < 1.0:
                cart.at_speed.set()
            if not cart.tripped.is_set():
                # As the reference carts do: a drive that came back from a loss (on a loaded
                # machine a late answer can make the feedback stale) is enabled again.
                cart.drive.enable()
            cart.drive.set_velocity(cart.v_cmd)
            cart.drive.write()

    @use_ladder_logic(interval_ms=200)
    class BatteryLoop(LadderLogic["ModbusTestCart"]):
        def operation(self, iteration: int) -> None:
            battery = self.cart.battery
            if battery is None:
                return
            battery.read()
            if battery.online:
                self.cart.soc = battery.state_of_charge
                self.cart.volts = battery.voltage
                self.cart.battery_read.set()


def run_trip_scenario(config: dict[str, Any], stall, unstall) -> CartHost:
    host = CartHost(ModbusTestCart, config=config)
    toasts: list[Any] = []
    host.toasts.subscribe(toasts.append)
    host.start()
    try:
        cart = host.cart
        cart.v_cmd = 1000.0
        assert cart.at_speed.wait(10), f"never reached speed: trips={cart.trips} v_est={cart.v_est} {cart.drive.diagnostics()}"
        assert not cart.tripped.is_set()
        stall()
        assert cart.tripped.wait(10), "DaemonVal did not trip when the drive stopped following"
        assert cart.trips == 1
        assert cart.drive.wanted_state.value == "disabled"
        unstall()
        stats = host.stats()["DriveLoop"]
        assert stats.errors == 0 and stats.restarts == 0
        assert stats.ticks >= 20  # at least the 400 ms of disagreement before the trip
    finally:
        host.stop()
    assert toasts == []
    return host


@pytest.mark.timeout(60)
def test_daemon_val_trips_when_simulated_drive_stops_following_and_bms_is_read() -> None:
    sim_drive = SimulatedDrive()
    sim_battery = SimulatedBattery(state_of_charge=80.0, load_a=20.0, time_scale=600.0)
    with SimulatedModbusServer([sim_drive, sim_battery], tcp=("127.0.0.1", 0)) as server:
        config = {
            "drive": {"name": "left", "link": {"port": server.port}},
            "battery": {"name": "bms", "link": {"port": server.port, "device_id": 2}},
        }
        holder: dict[str, CartHost] = {}

        def stall() -> None:
            sim_drive.stall = True

        host = run_trip_scenario(config, stall, lambda: None)
        holder["host"] = host
        cart = host.cart
        assert cart.battery_read.is_set()
        assert 50.0 < cart.soc <= 80.0  # it discharges (time runs 600x in the BMS model)
        assert 40.0 < cart.volts < 55.0  # a 13-cell Li-ion pack
    # shutdown() left the simulated drive disabled at zero.
    assert sim_drive.control == 0 and sim_drive.setpoint_rpm == 0.0


@pytest.mark.timeout(60)
def test_daemon_val_trips_against_pymodbus_own_simulator(pymodbus_simulator) -> None:
    port = pymodbus_simulator.port
    run_trip_scenario(
        {"drive": {"name": "pm-left", "link": {"port": port}}},
        lambda: pymodbus_simulator.set_stall(True),
        lambda: pymodbus_simulator.set_stall(False),
    )
