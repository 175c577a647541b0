"""End to end: a small cart under CartHost (real loop threads, real clock) driving the simulated drive.

The main scenario runs on ``virtual`` and, marked ``vcan``, on a real SocketCAN ``vcan0`` (the VM
stage). Timing bounds are only judged on a normal host (time factor 1).
"""

from __future__ import annotations

import threading
import time
import uuid
from collections.abc import Callable, Iterator
from typing import Any

import pytest

from drivers.base import DriveNotFoundError, DriveState
from drivers.canbus import CanBusSettings, kernel_has_socketcan, network_interface_is_up, open_can_bus
from drivers.canopen.drive import Cia402Drive
from drivers.canopen.network import CanOpenNetwork
from drivers.canopen.settings import CanOpenNetworkSettings, Cia402DriveSettings
from drivers.canopen.sim import SimulatedCia402Drive, Simulation
from drivers.config import settings_from_mapping
from drivers.testing import time_factor
from ladder import CartDefinition, CartHost, CartInitError, LadderLogic, lower_io, monitor, upper_io, use_ladder_logic

HEARTBEAT_MS = 100
NODE = 4


class CanOpenTestCart(CartDefinition):
    """One CiA 402 drive on a 50 Hz control loop; commands arrive as upper IO."""

    rpm_command = upper_io(0.0)
    request = upper_io(("disable", 0))  # (what, sequence): a new tuple is a new request
    reset = upper_io(False)
    rpm_actual = lower_io(0.0)
    drive_state = lower_io(DriveState.OFFLINE)
    following = monitor(True)

    def init(self) -> None:
        self.network = CanOpenNetwork(
            settings_from_mapping(CanOpenNetworkSettings, self.config["network"], "config network")
        )
        self.network.open()
        self.drive = Cia402Drive(
            self.network,
            settings_from_mapping(Cia402DriveSettings, self.config["drive"], "config drive"),
        )
        self.lock = threading.Lock()
        self.log: list[tuple[float, int, str, Any]] = []  # (monotonic time, tick, event, value)
        self.drive.open()

    def shutdown(self) -> None:
        drive = getattr(self, "drive", None)
        if drive is not None:
            drive.close()
        network = getattr(self, "network", None)
        if network is not None:
            network.close()

    def record(self, tick: int, event: str, value: Any = None) -> None:
        with self.lock:
            self.log.append((time.monotonic(), tick, event, value))

    def events(self, event: str) -> list[tuple[float, int, str, Any]]:
        with self.lock:
            return [entry for entry in self.log if entry[2] == event]

    @use_ladder_logic(interval_ms=20)
    class Control(LadderLogic["CanOpenTestCart"]):
        def operation(self, iteration: int) -> None:
            cart = self.cart
            drive = cart.drive
            drive.read()
            actions = {"enable": drive.enable, "disable": drive.disable, "quick_stop": drive.quick_stop}
            if iteration == 0:  # trigger_if_changed only records on the first tick
                actions[cart.request[0]]()
            self.trigger_if_changed(
                lambda: cart.request,
                lambda request: (cart.record(iteration, "request", request[0]), actions[request[0]]()),
            )
            self.switcher_trigger(cart.reset, drive.reset_fault)
            drive.set_velocity(cart.rpm_command)

            def on_follow(agree: bool) -> None:
                cart.following = agree
                cart.record(iteration, "following", agree)
                cart.toast(f"{drive.name}: {'follows again' if agree else 'does not follow'}")

            self.daemon_val(drive.velocity_command, drive.actual_velocity, 30.0, 400.0, on_follow)
            state = drive.state
            if state is not cart.drive_state:
                cart.record(iteration, "state", state)
                if state in (DriveState.OFFLINE, DriveState.FAULT):
                    cart.toast(f"{drive.name}: {state.value}", level="warning")
            drive.write()
            cart.network.send_sync()
            cart.rpm_actual = drive.actual_velocity
            cart.drive_state = state


def wait_for(condition: Callable[[], bool], timeout: float, what: str) -> None:
    """Poll ``condition`` (read from the loop thread's fields) until it holds or time is up."""
    deadline = time.monotonic() + timeout * time_factor()
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(0.005)


def bus_settings(kind: str) -> CanBusSettings:
    if kind == "virtual":
        return CanBusSettings(interface="virtual", channel=f"cart-{uuid.uuid4().hex[:8]}")
    if not kernel_has_socketcan():
        pytest.skip("this kernel has no SocketCAN (run in the vcan VM stage)")
    if not network_interface_is_up("vcan0"):
        pytest.skip("vcan0 is missing or down (sudo ./vcan_setup.sh vcan0)")
    return CanBusSettings(interface="socketcan", channel="vcan0")


@pytest.fixture(params=["virtual", pytest.param("vcan", marks=pytest.mark.vcan)])
def bus(request: pytest.FixtureRequest) -> CanBusSettings:
    return bus_settings(request.param)


@pytest.fixture
def cart_bus() -> CanBusSettings:
    return bus_settings("virtual")


@pytest.fixture
def simulated_drive(request: pytest.FixtureRequest) -> Iterator[Callable[[CanBusSettings], SimulatedCia402Drive]]:
    simulations: list[Simulation] = []

    def start(settings: CanBusSettings) -> SimulatedCia402Drive:
        simulation = Simulation(open_can_bus(settings)).start()
        simulations.append(simulation)
        return simulation.add(SimulatedCia402Drive(NODE))

    yield start
    for simulation in simulations:
        simulation.stop()


def cart_config(settings: CanBusSettings, **drive: Any) -> dict[str, Any]:
    bus = {"interface": settings.interface, "channel": settings.channel}
    return {
        "network": {"bus": bus},
        "drive": {"node_id": NODE, "name": "left", "heartbeat_period_ms": HEARTBEAT_MS, **drive},
    }


@pytest.mark.timeout(120)
def test_cart_enables_drives_stops_faults_and_survives_heartbeat_loss(bus, simulated_drive):
    factor = time_factor()
    sim = simulated_drive(bus)
    toasts: list[str] = []
    host = CartHost(CanOpenTestCart, config=cart_config(bus))
    host.toasts.subscribe(lambda toast: toasts.append(toast.text))
    host.start()
    try:
        cart = host.cart
        wait_for(lambda: cart.drive_state is DriveState.DISABLED, 2, "DISABLED after start")
        assert sim.cia402_state.value == "switch on disabled"

        # enable: SWITCH ON DISABLED -> OPERATION ENABLED within ~10 ticks
        cart.request = ("enable", 1)
        wait_for(lambda: cart.drive_state is DriveState.ENABLED, 2, "ENABLED")
        asked = cart.events("request")[-1][1]
        enabled = [e for e in cart.events("state") if e[3] is DriveState.ENABLED][0][1]
        assert enabled - asked <= (10 if factor == 1 else 10 * factor)  # the VM is ~18x slower

        # velocity commanded and reached
        cart.rpm_command = 1200.0
        wait_for(lambda: abs(cart.rpm_actual - 1200.0) <= 5.0, 3, "1200 rpm reached")

        # quick stop: brakes to zero, stays in QUICK STOP
        cart.request = ("quick_stop", 2)
        wait_for(
            lambda: cart.drive_state is DriveState.QUICK_STOP and cart.rpm_actual == 0.0,
            2, "quick stop at zero",
        )
        cart.request = ("enable", 3)
        wait_for(lambda: abs(cart.rpm_actual - 1200.0) <= 5.0, 3, "1200 rpm again")

        # EMCY fault -> typed fault -> reset edge -> enabled again
        sim.inject_fault(0x4310)  # excess temperature
        wait_for(lambda: cart.drive_state is DriveState.FAULT, 2, "FAULT")
        fault = cart.drive.fault
        assert fault is not None and fault.code == 0x4310 and "temperature" in fault.text.lower()
        cart.reset = True
        wait_for(lambda: cart.drive_state is DriveState.ENABLED, 2, "ENABLED after fault reset")
        cart.reset = False
        wait_for(lambda: abs(cart.rpm_actual - 1200.0) <= 5.0, 3, "1200 rpm after reset")

        # heartbeat loss: reported and commands zeroed within two periods, then recovery
        stopped = time.monotonic()
        sim.stop_heartbeat()
        wait_for(lambda: cart.drive_state is DriveState.OFFLINE, 2, "OFFLINE")
        offline_at = [e for e in cart.events("state") if e[3] is DriveState.OFFLINE][-1][0]
        if factor == 1:
            assert offline_at - stopped <= 2 * HEARTBEAT_MS / 1000
        assert cart.drive.velocity_command == 0.0
        wait_for(lambda: sim.target_velocity == 0, 1, "zero velocity at the drive")
        assert any("offline" in text for text in toasts)
        sim.resume_heartbeat()
        wait_for(lambda: cart.drive_state is DriveState.DISABLED, 5, "back DISABLED")
        time.sleep(0.2)  # ten ticks: it must stay DISABLED until asked (nothing to wait for)
        assert cart.drive_state is DriveState.DISABLED
        cart.request = ("enable", 4)
        wait_for(lambda: abs(cart.rpm_actual - 1200.0) <= 5.0, 3, "1200 rpm after recovery")
        assert host.stats()["Control"].restarts == 0
    finally:
        host.stop()
    assert sim.cia402_state.value == "switch on disabled"  # shutdown left it disabled


@pytest.mark.timeout(60)
def test_daemon_val_trips_when_the_drive_stops_following_and_recovers(cart_bus, simulated_drive):
    sim = simulated_drive(cart_bus)
    toasts: list[str] = []
    with CartHost(CanOpenTestCart, config=cart_config(cart_bus)) as host:
        host.toasts.subscribe(lambda toast: toasts.append(toast.text))
        cart = host.cart
        cart.request = ("enable", 1)
        cart.rpm_command = 600.0
        wait_for(lambda: abs(cart.rpm_actual - 600.0) <= 5.0, 3, "600 rpm")
        assert cart.events("following") == []  # the step response is shorter than 400 ms

        sim.stop_following()  # a stuck axle
        cart.rpm_command = 900.0
        wait_for(lambda: not cart.following, 2, "DaemonVal trip")
        trip = cart.events("following")[-1]
        assert trip[3] is False
        sim.follow()
        wait_for(lambda: cart.following, 2, "DaemonVal recovery")
        assert cart.events("following")[-1][3] is True

        sim.follow_with_offset(100.0)  # follows, but 100 rpm off
        wait_for(lambda: not cart.following, 2, "trip on offset")
        sim.follow()
        wait_for(lambda: cart.following, 2, "recovery from offset")
        assert [e[3] for e in cart.events("following")] == [False, True, False, True]
        assert sum("does not follow" in text for text in toasts) == 2


def test_cart_with_a_drive_that_never_boots_fails_to_start_clearly(cart_bus):
    host = CartHost(CanOpenTestCart, config=cart_config(cart_bus, boot_timeout_s=0.3))
    with pytest.raises(CartInitError) as raised:
        host.start()
    cause = raised.value.__cause__
    assert isinstance(cause, DriveNotFoundError)
    assert "'left' (node 4)" in str(cause) and "boot-up" in str(cause)
    host.stop()
