"""End to end: a small cart under CartHost (real loop threads, real clock) driving the simulated drive.

The main scenario runs on ``virtual`` and, marked ``vcan``, on a real SocketCAN ``vcan0`` (the VM
stage, where ``LADDER_TEST_TIME_FACTOR`` is 20 because Python runs ~18x slower there).

Timing is judged only on a normal host (time factor 1): the "enabled within ~10 ticks" and "lost
within two heartbeat periods" bounds. Elsewhere the same sequence is proven with every period the
test sets scaled by the factor, so that the ratios between them stay those of the host:

- the control loop interval (20 ms on the host): in the VM a tick costs ~18x its host CPU, so an
  unscaled 50 Hz loop would run near or past its budget beside the simulated drive and two
  receive threads on two emulated cores; with the queueing overrun policy its latency would then
  grow without bound and every wait would race it. Scaled, the loop keeps its host duty cycle and
  a heartbeat period stays five ticks;
- the drive's heartbeat (100 ms) and the controller's heartbeat and its watch on the drive, which
  would otherwise trip on scheduling stalls of the emulated machine (a 169 ms heartbeat gap was
  seen there with a 150 ms timeout);
- the DaemonVal time, SDO, boot and close timeouts.

Every wait is on a condition (re-checked after each control tick) with a deadline scaled by the
factor, and a timed-out wait reports the drive's and the loop's state.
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
from ladder import (
    CartDefinition,
    CartHost,
    CartInitError,
    LadderLogic,
    lower_io,
    monitor,
    upper_io,
    use_ladder_logic,
)
from tests.support import time_factor

FACTOR = time_factor()
TIMING_IS_JUDGED = FACTOR == 1  # only on a normal host, never in the emulated VM
CONTROL_INTERVAL_MS = 20 * FACTOR
HEARTBEAT_MS = round(100 * FACTOR)
CONTROLLER_HEARTBEAT_MS = round(100 * FACTOR)
CONTROLLER_HEARTBEAT_TIMEOUT_MS = round(500 * FACTOR)
FOLLOW_TOLERANCE_RPM = 30.0
FOLLOW_TIME_MS = 400 * FACTOR
NODE = 4


class CanOpenTestCart(CartDefinition):
    """One CiA 402 drive on a control loop (50 Hz at time factor 1); commands arrive as upper IO."""

    rpm_command = upper_io(0.0)
    request = upper_io(("disable", 0))  # (what, sequence): a new tuple is a new request
    reset = upper_io(False)
    rpm_actual = lower_io(0.0)
    drive_state = lower_io(DriveState.OFFLINE)
    following = monitor(True)

    def init(self) -> None:
        self.lock = threading.Lock()
        self.log: list[tuple[float, int, str, Any]] = []  # (monotonic time, tick, event, value)
        self.ticked = threading.Condition()  # notified at the end of every control tick
        self.ticks = 0
        self.network = CanOpenNetwork(
            settings_from_mapping(CanOpenNetworkSettings, self.config["network"], "config network")
        )
        self.network.open()
        self.drive = Cia402Drive(
            self.network,
            settings_from_mapping(Cia402DriveSettings, self.config["drive"], "config drive"),
        )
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

    def events(self, event: str | None = None) -> list[tuple[float, int, str, Any]]:
        with self.lock:
            return [entry for entry in self.log if event is None or entry[2] == event]

    @use_ladder_logic(interval_ms=CONTROL_INTERVAL_MS)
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

            self.daemon_val(
                drive.velocity_command, drive.actual_velocity, FOLLOW_TOLERANCE_RPM, FOLLOW_TIME_MS,
                on_follow,
            )
            state = drive.state
            if state is not cart.drive_state:
                cart.record(iteration, "state", state)
                if state in (DriveState.OFFLINE, DriveState.FAULT):
                    cart.toast(f"{drive.name}: {state.value}", level="warning")
            drive.write()
            cart.network.send_sync()
            cart.rpm_actual = drive.actual_velocity
            cart.drive_state = state
            with cart.ticked:
                cart.ticks += 1
                cart.ticked.notify_all()


class Scenario:
    """The running host, its cart and the simulated drive, with waits on the control ticks."""

    def __init__(self, host: CartHost, sim: SimulatedCia402Drive) -> None:
        self.host = host
        self.sim = sim
        self.toasts: list[str] = []
        host.toasts.subscribe(lambda toast: self.toasts.append(toast.text))

    @property
    def cart(self) -> CanOpenTestCart:
        """The cart (built by ``host.start()``)."""
        return self.host.cart

    def wait_for(self, condition: Callable[[], bool], timeout: float, what: str) -> None:
        """Wait until ``condition()`` holds, checking after each control tick.

        ``timeout`` is in host seconds, multiplied by the time factor. On a timeout the error
        names ``what`` and says where the drive, the simulated drive and the loop were.
        """
        limit = timeout * FACTOR
        with self.cart.ticked:
            if self.cart.ticked.wait_for(condition, limit):
                return
        raise AssertionError(f"timed out after {limit:g} s waiting for {what}; {self.describe()}")

    def wait_ticks(self, count: int) -> None:
        """Wait until ``count`` more control ticks have run."""
        target = self.cart.ticks + count
        self.wait_for(lambda: self.cart.ticks >= target, 1 + 0.1 * count, f"{count} control ticks")

    def reached(self, rpm: float) -> Callable[[], bool]:
        """A condition: the cart's actual velocity is within 5 rpm of ``rpm``."""
        return lambda: abs(self.cart.rpm_actual - rpm) <= 5.0

    def describe(self) -> str:
        """Where the cart, the simulated drive and the control loop are, for a failure message."""
        cart, sim = self.cart, self.sim
        diagnostics = cart.drive.diagnostics()
        diagnostics.pop("bus", None)
        loop = self.host.stats()["Control"]
        recent = [(round(at, 3), tick, event, getattr(value, "value", value))
                  for at, tick, event, value in cart.events()[-8:]]
        return (
            f"cart: state {cart.drive_state.value}, rpm {cart.rpm_actual:g} "
            f"(command {cart.rpm_command:g}); simulated drive: {sim.cia402_state.value}, "
            f"velocity {sim.velocity:g}, target {sim.target_velocity}; drive diagnostics: "
            f"{diagnostics}; loop: {loop.ticks} ticks, {loop.overruns} overruns, lateness p99 "
            f"{loop.lateness.p99_ms:.1f} / max {loop.lateness.max_ms:.1f} ms, duration p99 "
            f"{loop.duration.p99_ms:.1f} / max {loop.duration.max_ms:.1f} ms, {loop.restarts} "
            f"restarts, last error {loop.last_error}; recent events {recent}; toasts {self.toasts[-5:]}"
        )

    def loop_summary(self) -> str:
        """The control loop's tick count, overruns, lateness and duration."""
        loop = self.host.stats()["Control"]
        return (
            f"Control loop at {loop.interval_ms:g} ms (time factor {FACTOR:g}): {loop.ticks} ticks, "
            f"{loop.overruns} overruns, lateness p50 {loop.lateness.p50_ms:.2f} / p99 "
            f"{loop.lateness.p99_ms:.2f} / max {loop.lateness.max_ms:.2f} ms, duration p50 "
            f"{loop.duration.p50_ms:.2f} / p99 {loop.duration.p99_ms:.2f} / max "
            f"{loop.duration.max_ms:.2f} ms"
        )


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
def simulated_drive() -> Iterator[Callable[[CanBusSettings], SimulatedCia402Drive]]:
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
        "network": {"bus": bus, "controller_heartbeat_ms": CONTROLLER_HEARTBEAT_MS},
        "drive": {
            "node_id": NODE,
            "name": "left",
            "heartbeat_period_ms": HEARTBEAT_MS,
            "controller_heartbeat_timeout_ms": CONTROLLER_HEARTBEAT_TIMEOUT_MS,
            "boot_timeout_s": 2.0 * FACTOR,
            "sdo_timeout_s": 0.3 * FACTOR,
            "close_timeout_s": 0.5 * FACTOR,
            # The simulated drive shares this process: under load a TPDO can come as late as a
            # heartbeat (see the heartbeat timeout), so 15 SYNCs rather than the default 3.
            "tpdo_timeout_syncs": 15,
            **drive,
        },
    }


@pytest.mark.timeout(120 if TIMING_IS_JUDGED else 300)
def test_cart_enables_drives_stops_faults_and_survives_heartbeat_loss(bus, simulated_drive):
    sim = simulated_drive(bus)
    host = CartHost(CanOpenTestCart, config=cart_config(bus))
    scenario = Scenario(host, sim)
    host.start()
    try:
        cart = scenario.cart
        wait_for = scenario.wait_for
        wait_for(lambda: cart.drive_state is DriveState.DISABLED, 2, "DISABLED after start")
        assert sim.cia402_state.value == "switch on disabled"

        # enable: SWITCH ON DISABLED -> OPERATION ENABLED (within ~10 ticks, judged on a host)
        cart.request = ("enable", 1)
        wait_for(lambda: cart.drive_state is DriveState.ENABLED, 2, "ENABLED")
        asked = cart.events("request")[-1][1]
        enabled = [e for e in cart.events("state") if e[3] is DriveState.ENABLED][0][1]
        assert enabled > asked
        if TIMING_IS_JUDGED:
            assert enabled - asked <= 10

        # velocity commanded and reached
        cart.rpm_command = 1200.0
        wait_for(scenario.reached(1200.0), 3, "1200 rpm reached")

        # quick stop: brakes to zero, stays in QUICK STOP
        cart.request = ("quick_stop", 2)
        wait_for(
            lambda: cart.drive_state is DriveState.QUICK_STOP and cart.rpm_actual == 0.0,
            2, "quick stop at zero",
        )
        scenario.wait_ticks(5)
        assert cart.drive_state is DriveState.QUICK_STOP and cart.rpm_actual == 0.0
        cart.request = ("enable", 3)
        wait_for(scenario.reached(1200.0), 3, "1200 rpm again")

        # EMCY fault -> typed fault -> reset edge -> enabled again
        sim.inject_fault(0x4310)  # excess temperature
        wait_for(lambda: cart.drive_state is DriveState.FAULT, 2, "FAULT")
        fault = cart.drive.fault
        assert fault is not None and fault.code == 0x4310 and "temperature" in fault.text.lower()
        wait_for(lambda: any("fault" in text for text in scenario.toasts), 2, "the FAULT toast")
        cart.reset = True
        wait_for(lambda: cart.drive_state is DriveState.ENABLED, 2, "ENABLED after fault reset")
        cart.reset = False
        assert cart.drive.fault is None
        wait_for(scenario.reached(1200.0), 3, "1200 rpm after reset")

        # heartbeat loss: reported and commands zeroed (within two periods, judged on a host),
        # then recovery
        stopped = time.monotonic()
        sim.stop_heartbeat()
        wait_for(lambda: cart.drive_state is DriveState.OFFLINE, 2, "OFFLINE")
        offline_at = [e for e in cart.events("state") if e[3] is DriveState.OFFLINE][-1][0]
        if TIMING_IS_JUDGED:
            assert offline_at - stopped <= 2 * HEARTBEAT_MS / 1000
        assert cart.drive.velocity_command == 0.0
        assert "no heartbeat" in cart.drive.diagnostics()["offline_reason"]
        wait_for(lambda: sim.target_velocity == 0, 1, "zero velocity at the drive")
        wait_for(lambda: any("offline" in text for text in scenario.toasts), 2, "the OFFLINE toast")
        sim.resume_heartbeat()
        wait_for(lambda: cart.drive_state is DriveState.DISABLED, 5, "back DISABLED")
        recovered_at = len(cart.events("state"))
        scenario.wait_ticks(10)  # it must stay DISABLED until asked
        assert cart.drive_state is DriveState.DISABLED
        assert [e for e in cart.events("state")[recovered_at:] if e[3] is not DriveState.DISABLED] == []
        cart.request = ("enable", 4)
        wait_for(scenario.reached(1200.0), 3, "1200 rpm after recovery")
        assert host.stats()["Control"].restarts == 0
        print(f"enabled {enabled - asked} ticks after the request; OFFLINE "
              f"{(offline_at - stopped) * 1000:.0f} ms after the last heartbeat was stopped "
              f"(heartbeat {HEARTBEAT_MS} ms); {scenario.loop_summary()}")
    finally:
        host.stop()
    assert sim.cia402_state.value == "switch on disabled"  # shutdown left it disabled


@pytest.mark.timeout(60 if TIMING_IS_JUDGED else 300)
def test_daemon_val_trips_when_the_drive_stops_following_and_recovers(cart_bus, simulated_drive):
    sim = simulated_drive(cart_bus)
    with CartHost(CanOpenTestCart, config=cart_config(cart_bus)) as host:
        scenario = Scenario(host, sim)
        cart = scenario.cart
        wait_for = scenario.wait_for
        cart.request = ("enable", 1)
        cart.rpm_command = 600.0
        wait_for(scenario.reached(600.0), 3, "600 rpm")
        assert cart.events("following") == []  # the step response is shorter than FOLLOW_TIME_MS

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
        wait_for(lambda: sum("does not follow" in text for text in scenario.toasts) == 2, 2,
                 "two 'does not follow' toasts")


def test_cart_with_a_drive_that_never_boots_fails_to_start_clearly(cart_bus):
    host = CartHost(CanOpenTestCart, config=cart_config(cart_bus, boot_timeout_s=0.3))
    with pytest.raises(CartInitError) as raised:
        host.start()
    cause = raised.value.__cause__
    assert isinstance(cause, DriveNotFoundError)
    assert "'left' (node 4)" in str(cause) and "boot-up" in str(cause)
    host.stop()
