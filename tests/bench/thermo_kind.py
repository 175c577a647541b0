"""A simulator kind of a plugin's own, as a plugin author would write one: a UDP thermometer on
loopback (answers ``T?`` with ``T=<celsius>``), and a tiny cart that reads it.

``THERMO`` is the :class:`bench.kinds.SimulatorKind`; the tests register it from Python and
through an entry point (``thermo_plugin-1.0.dist-info/entry_points.txt`` on ``sys.path``).
"""

from __future__ import annotations

import socket
import threading
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

from bench.control import SimulatorControl
from bench.kinds import Argument, Device, DeviceKind, FaultKind, SimulatorKind, StartedSimulator
from drivers.config import Range
from ladder import CartDefinition, LadderLogic, lower_io, monitor, use_ladder_logic


@dataclass(frozen=True)
class ThermoSettings:
    """A UDP thermometer on loopback."""

    kind: str = "thermo"
    name: str = "thermo"
    celsius: float = 21.5

    RANGES: ClassVar[dict[str, Range]] = {"celsius": Range(-50, 150)}


class Thermometer:
    """Answers each ``T?`` datagram with ``T=<celsius>`` (nothing while silent)."""

    def __init__(self, celsius: float) -> None:
        self.celsius = celsius
        self.silent = False
        self.requests = 0
        self.lock = threading.Lock()
        self.socket = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.socket.bind(("127.0.0.1", 0))
        self.port = self.socket.getsockname()[1]
        self._stopping = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="thermometer", daemon=True)

    def start(self) -> Thermometer:
        self._thread.start()
        return self

    def _serve(self) -> None:
        # Waits a tenth of a second at a time: a socket closed under a blocked recvfrom() does not
        # wake it, and its descriptor, reused by another socket, would be read in its place.
        self.socket.settimeout(0.1)
        while not self._stopping.is_set():
            try:
                request, sender = self.socket.recvfrom(64)
            except TimeoutError:
                continue
            with self.lock:
                self.requests += 1
                answer = None if self.silent or request != b"T?" else f"T={self.celsius:.2f}".encode()
            if answer is not None:
                self.socket.sendto(answer, sender)

    def stop(self) -> None:
        self._stopping.set()
        if self._thread.is_alive():
            self._thread.join(2.0)
        self.socket.close()


class ThermoControl(SimulatorControl):
    def __init__(self, devices: list[Device], thermometer: Thermometer) -> None:
        super().__init__(devices)
        self.thermometer = thermometer
        self.normal_celsius = thermometer.celsius

    def _apply(self, device: Device, kind: str, arguments: Mapping[str, Any]) -> None:
        with self.thermometer.lock:
            if kind == "overheat":
                self.thermometer.celsius = arguments["celsius"]
            elif kind == "cool_down":
                self.thermometer.celsius = self.normal_celsius
            elif kind == "silence":
                self.thermometer.silent = True
            elif kind == "silence_end":
                self.thermometer.silent = False

    def _observe(self, device: Device) -> dict[str, Any]:
        with self.thermometer.lock:
            return {"temperature": self.thermometer.celsius, "silent": self.thermometer.silent,
                    "requests": self.thermometer.requests}

    def stop(self) -> None:
        self.thermometer.stop()


def start_thermo(settings: ThermoSettings, workdir: str, cart_config: Mapping[str, Any]) -> StartedSimulator:
    thermometer = Thermometer(settings.celsius).start()
    control = ThermoControl(thermo_devices(settings, cart_config), thermometer)
    return StartedSimulator(settings.name, {"host": "127.0.0.1", "port": thermometer.port}, control.stop,
                            control=control)


def thermo_devices(settings: ThermoSettings, cart_config: Mapping[str, Any]) -> list[Device]:
    return [Device(settings.name, "sensor", "udp thermometer")]


THERMO = SimulatorKind(
    settings=ThermoSettings,
    start=start_thermo,
    devices=thermo_devices,
    device_kinds={"udp thermometer": DeviceKind(
        faults=(
            FaultKind("overheat", "the reading jumps to a temperature",
                      (Argument("celsius", float, range=Range(-50, 150)),), ends="cool_down"),
            FaultKind("cool_down", "the reading is back to the configured one"),
            FaultKind("silence", "nothing is answered", ends="silence_end"),
            FaultKind("silence_end", "answers come again"),
        ),
        keys=("temperature", "silent", "requests"),
        units={"temperature": "°C"},
    )},
    placeholder_values=lambda settings: {"host": "127.0.0.1", "port": 40000},
    separate_process=True,
    description="a UDP thermometer on loopback",
)


class ThermoCart(CartDefinition):
    """Reads the thermometer at 20 Hz; says so when it is too hot."""

    temperature = lower_io(0.0, unit="°C")
    too_hot = lower_io(False)
    answers = monitor(0)

    def init(self) -> None:
        table = self.config["thermometer"]
        self.address = (table["host"], int(table["port"]))
        self.limit = float(table.get("limit_celsius", 60.0))
        self.link = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.link.settimeout(0.03)

    def shutdown(self) -> None:
        link = getattr(self, "link", None)
        if link is not None:
            link.close()

    @use_ladder_logic(interval_ms=50)
    class Read(LadderLogic["ThermoCart"]):
        def operation(self, iteration: int) -> None:
            cart = self.cart
            cart.link.sendto(b"T?", cart.address)
            try:
                answer = cart.link.recv(64)
            except TimeoutError:
                return
            cart.answers += 1
            cart.temperature = float(answer.decode().removeprefix("T="))
            too_hot = cart.temperature > cart.limit
            if too_hot and not cart.too_hot:
                cart.toast(f"too hot: {cart.temperature:g} °C", level="warning")
            cart.too_hot = too_hot
