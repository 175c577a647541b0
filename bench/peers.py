"""Where a bench's simulators run: in the cart's process or a child process of their own, the bus
that carries a virtual CAN bus across, and :class:`BenchPeers`, the handle a run starts, substitutes,
injects faults into, samples and stops."""


from __future__ import annotations

import collections
import dataclasses
import json
import logging
import os
import select
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict
from typing import Any

from bench.config import (
    BenchSettings,
    CanOpenSimulatorSettings,
    ModbusSimulatorSettings,
    SerialSimulatorSettings,
    SimulatorSettings,
    read_bench_settings,
    substitute,
)
from bench.control import CanOpenControl, ModbusControl, SerialControl, SimulatorControl
from bench.faults import BenchVocabulary, devices_of
from bench.kinds import StartedSimulator, registered_by_entry_point, simulator_kind
from drivers.base import DriverError
from drivers.canbus import CanBusSettings

logger = logging.getLogger("ladder.bench")

READY_TIMEOUT_S = 20.0
#: How long a command to the child process (a fault) may take to be answered.
CONTROL_TIMEOUT_S = 10.0

#: The SocketCAN channel a virtual bench bus moves to when this machine has it up.
VCAN_CHANNEL = "vcan0"


def cross_process_can_bus() -> dict[str, Any] | None:
    """The SocketCAN bus a virtual bench bus moves to (``vcan0`` when up), or None: a hub then."""
    from drivers.canbus import kernel_has_socketcan, network_interface_is_up

    if kernel_has_socketcan() and network_interface_is_up(VCAN_CHANNEL):
        return {"interface": "socketcan", "channel": VCAN_CHANNEL}
    return None


# --- the simulators themselves -----------------------------------------------------------------


def control_message(line: str) -> dict[str, Any] | None:
    """A JSON-lines control message from the child (a reply or a sample), or None for other output."""
    if not line.startswith("{"):
        return None
    try:
        message = json.loads(line)
    except ValueError:
        return None
    return message if isinstance(message, dict) else None


def _start_canopen(settings: CanOpenSimulatorSettings, workdir: str, cart_config: Mapping[str, Any],
                   served: bool = False) -> StartedSimulator:
    """``served``: carry the (virtual) bus to this user's other processes through a CAN hub."""
    from drivers.canbus import open_can_bus
    from drivers.canhub import CanHub
    from drivers.canopen.sim import SimulatedBms, SimulatedCia402Drive, Simulation

    bus = CanBusSettings.from_mapping(settings.bus, f"simulator {settings.name}: bus")
    reached = bus
    hub = None
    if served:
        hub = CanHub(bus.channel).start()
        reached = hub.client_settings
    try:
        simulation = Simulation(open_can_bus(bus)).start()
    except BaseException:
        if hub is not None:
            hub.stop()
        raise
    drives = []
    try:
        for node_id in settings.drives:
            drives.append(simulation.add(SimulatedCia402Drive(node_id, power_loss_stop=settings.drives_power_loss)))
        for node_id in settings.bms:
            simulation.add(SimulatedBms(node_id, state_of_charge=settings.bms_state_of_charge,
                                        time_scale=settings.bms_time_scale))
    except BaseException:
        simulation.stop()
        if hub is not None:
            hub.stop()
        raise

    def stop() -> None:
        simulation.stop()
        if hub is not None:
            hub.stop()

    def watch() -> dict[str, tuple[bool, float]]:
        return {
            f"{settings.name}:drive{drive.node_id}": (
                drive.cia402_state.name == "OPERATION_ENABLED", float(drive.target_velocity))
            for drive in drives
        }

    control = CanOpenControl(devices_of(settings, cart_config), simulation)
    return StartedSimulator(settings.name, {"channel": reached.channel, "interface": reached.interface}, stop, watch,
                    control)


def _register_map(cart_config: Mapping[str, Any], table: str | None, map_type: type, where: str) -> Any:
    if table is None:
        return None
    from drivers.modbus.registers import register_map_from_config

    return register_map_from_config(cart_config, table, map_type, where)


def _start_modbus(settings: ModbusSimulatorSettings, workdir: str, cart_config: Mapping[str, Any]) -> StartedSimulator:
    from drivers.modbus.registers import BatteryRegisterMap, DriveRegisterMap
    from drivers.modbus.sim import DriveDynamics, SimulatedBattery, SimulatedDrive, SimulatedModbusServer

    where = f"simulator {settings.name}"
    peers: list[Any] = []
    drive = None
    if settings.simulated_drive_id is not None:
        drive = SimulatedDrive(
            registers=_register_map(cart_config, settings.drive_table, DriveRegisterMap, where),
            dynamics=DriveDynamics(acceleration_rpm_s=settings.acceleration_rpm_s),
            device_id=settings.simulated_drive_id,
        )
        peers.append(drive)
    if settings.simulated_servo_id is not None:
        from drivers.modbus.position_sim import SimulatedServo
        from drivers.modbus.registers import ServoRegisterMap

        peers.append(SimulatedServo(
            registers=_register_map(cart_config, settings.servo_table, ServoRegisterMap, where),
            device_id=settings.simulated_servo_id,
        ))
    if settings.bms_id is not None:
        peers.append(SimulatedBattery(
            registers=_register_map(cart_config, settings.bms_table, BatteryRegisterMap, where),
            device_id=settings.bms_id, state_of_charge=settings.bms_state_of_charge,
            time_scale=settings.bms_time_scale,
        ))
    pair = None
    if settings.transport == "tcp":
        server = SimulatedModbusServer(peers, tcp=(settings.host, settings.port)).start()
        values: dict[str, Any] = {"host": settings.host, "port": server.port}
        address = (settings.host, server.port)

        def make_server() -> Any:  # server_up: the same peers at the same address
            return SimulatedModbusServer(peers, tcp=address).start()
    else:
        from drivers.serial.ptypair import PtyPair

        pair = PtyPair(workdir, settings.name).start()
        server = SimulatedModbusServer(peers, rtu_port=pair.device_end, baudrate=settings.baudrate).start()
        values = {"serial_port": pair.driver_end}

        def make_server() -> Any:
            return SimulatedModbusServer(peers, rtu_port=pair.device_end, baudrate=settings.baudrate).start()

    named_peers = {name: peer for name, peer in zip(
        [name for name, given in (("drive", settings.simulated_drive_id), ("servo", settings.simulated_servo_id),
                                   ("bms", settings.bms_id)) if given is not None], peers)}
    control = ModbusControl(devices_of(settings, cart_config), server, named_peers, make_server)

    def stop() -> None:
        control.stop()  # the server running now (a server_up fault may have replaced the first)
        if pair is not None:
            pair.stop()

    def watch() -> dict[str, tuple[bool, float]]:
        if drive is None:
            return {}
        return {f"{settings.name}:drive": (drive.enabled, float(drive.setpoint_rpm))}

    started = StartedSimulator(settings.name, values, stop, watch, control)
    if drive is not None:
        # Writes are seen where they land, not at the tracer's next poll: a cart's last write
        # before it exits must be timed before that exit.
        original_on_write = drive.on_write

        def on_write(words: dict[str, list[int]]) -> Any:
            result = original_on_write(words)
            if started.on_change is not None:
                started.on_change(watch())
            return result

        drive.on_write = on_write  # type: ignore[method-assign]
    return started


def _start_serial(settings: SerialSimulatorSettings, workdir: str, cart_config: Mapping[str, Any]) -> StartedSimulator:
    from drivers.serial.protocol import AXIS_CLOSED_LOOP
    from drivers.serial.ptypair import PtyPair
    from drivers.serial.sim import SimulatedSerialDrive

    pair = PtyPair(workdir, settings.name).start()
    try:
        simulator = SimulatedSerialDrive(pair.device_end, settings.baudrate, settings.acceleration_rpm_s).start()
    except BaseException:
        pair.stop()
        raise

    control = SerialControl(devices_of(settings, cart_config), simulator, pair)

    def watch() -> dict[str, tuple[bool, float]]:
        with simulator.lock:
            return {
                f"{settings.name}:axis{motor}": (
                    simulator.axis_state[motor] == AXIS_CLOSED_LOOP,
                    round(simulator.command_turns_s[motor] * 60.0, 3),  # rpm
                )
                for motor in (0, 1)
            }

    return StartedSimulator(settings.name, {"port": pair.driver_end}, control.stop, watch, control)


_STARTERS = {"canopen": _start_canopen, "modbus": _start_modbus, "serial": _start_serial}


def _start_plugin_kind(settings: Any, workdir: str, cart_config: Mapping[str, Any]) -> StartedSimulator:
    kind = simulator_kind(settings.kind)
    if kind is None:
        raise DriverError(f"simulator {settings.name}: no simulator kind {settings.kind!r} is known in this process")
    started = kind.start(settings, workdir, cart_config)
    if not isinstance(started, StartedSimulator):
        raise DriverError(f"simulator {settings.name}: the {settings.kind} kind's start() returned "
                          f"{type(started).__name__}, not a bench.kinds.StartedSimulator")
    return started


def _runs_in_child(simulator: Any) -> bool:
    """Whether a simulator may go to the child process: a built-in kind's own rule, or a plugin
    kind from the entry point group that says it may."""
    if simulator.kind in _STARTERS:
        return not simulator.needs_cart_process
    kind = simulator_kind(simulator.kind)
    return kind is not None and kind.separate_process and registered_by_entry_point(simulator.kind)


def start_simulators(simulators: Sequence[SimulatorSettings], workdir: str, cart_config: Mapping[str, Any],
                     hubs: Sequence[str] = ()) -> list[StartedSimulator]:
    """Start each simulator; ``hubs``: the CANopen simulators whose virtual bus a CAN hub carries
    to this user's other processes (:mod:`drivers.canhub`)."""
    started: list[StartedSimulator] = []
    try:
        for simulator in simulators:
            if isinstance(simulator, CanOpenSimulatorSettings) and simulator.name in hubs:
                started.append(_start_canopen(simulator, workdir, cart_config, served=True))
            elif simulator.kind in _STARTERS:
                started.append(_STARTERS[simulator.kind](simulator, workdir, cart_config))  # type: ignore[arg-type]
            else:
                started.append(_start_plugin_kind(simulator, workdir, cart_config))
    except BaseException:
        for running in reversed(started):
            running.stop()
        raise
    return started


class BenchPeers:
    """The simulators of one bench run, in this process or a child process."""

    def __init__(self, settings: BenchSettings, cart_config: Mapping[str, Any], source: str) -> None:
        self.settings = settings
        self.cart_config = dict(cart_config)
        self.source = source
        self.values: dict[str, dict[str, Any]] = {}
        self.where: dict[str, str] = {}  # simulator name -> "cart process" / "child process <pid>"
        self._workdir = tempfile.TemporaryDirectory(prefix="ladder-bench-")
        self._local: list[StartedSimulator] = []
        self._child: subprocess.Popen[str] | None = None
        self._controls: dict[str, SimulatorControl] = {}  # simulators in this process, by name
        self._remote: set[str] = set()  # simulators in the child process
        self._child_lock = threading.Lock()  # one command at a time on the child's stdin
        self._replies: dict[int, tuple[threading.Event, list[dict[str, Any]]]] = {}
        self._next_request = 0
        self._child_samples: collections.deque[tuple[float, dict[str, dict[str, Any]]]] = collections.deque(
            maxlen=100_000)
        self._latest_child_sample: dict[str, dict[str, Any]] = {}
        self._hubs: list[str] = []  # CANopen simulators whose virtual bus a CAN hub carries here
        self._stopping = False
        #: Why the simulators' child process ended on its own ("simulator can died (signal 9)"),
        #: None while it runs or after stop() ended it.
        self.failure: str | None = None
        self._death_listeners: list[Any] = []

    def _place(self) -> tuple[list[SimulatorSettings], list[SimulatorSettings]]:
        """The simulators for this process and those for the child, as they will run there."""
        mode = self.settings.simulators_in
        local: list[SimulatorSettings] = []
        remote: list[SimulatorSettings] = []
        for simulator in self.settings.simulators:
            if mode == "cart":
                local.append(simulator)
            elif _runs_in_child(simulator):
                remote.append(simulator)
            elif simulator.kind not in _STARTERS:
                local.append(simulator)  # a plugin kind the child process could not find, or that asks not to
            elif isinstance(simulator, CanOpenSimulatorSettings) and simulator.reached_by_placeholder(self.cart_config):
                vcan = cross_process_can_bus()
                if vcan is not None:
                    remote.append(dataclasses.replace(simulator, bus=vcan))
                    logger.info("simulator %s: its virtual bus runs on SocketCAN %s", simulator.name,
                                vcan["channel"])
                else:
                    remote.append(simulator)
                    self._hubs.append(simulator.name)
            else:
                level = logging.WARNING if mode == "process" else logging.INFO
                logger.log(
                    level,
                    "simulator %s runs in the cart's process: the cart names its bus %s:%s itself "
                    "(${%s.interface} / ${%s.channel} would let it run in a process of its own)",
                    simulator.name, simulator.bus.get("interface"), simulator.bus.get("channel"),
                    simulator.name, simulator.name,
                )
                local.append(simulator)
        return local, remote

    def start(self) -> BenchPeers:
        """Start every simulator; returns once all of them are serving."""
        local, remote = self._place()
        try:
            if remote:
                self._start_child(remote)
            self._local = start_simulators(local, self._workdir.name, self.cart_config)
        except BaseException:
            self.stop()
            raise
        for started in self._local:
            self.values[started.name] = started.values
            self.where[started.name] = "cart process"
            if started.control is not None:
                self._controls[started.name] = started.control
        return self

    def _start_child(self, simulators: Sequence[SimulatorSettings]) -> None:
        spec = json.dumps({
            "simulators": [asdict(simulator) for simulator in simulators],
            "workdir": self._workdir.name,
            "cart_config": self.cart_config,
            "hubs": self._hubs,
        })
        child = subprocess.Popen(
            [sys.executable, "-m", "bench", "peers", "--spec", spec, "--control"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
            # A session of its own: a Ctrl-C at the terminal reaches the bench, which stops the
            # cart first and the simulators after it (they end with their stdin, too).
            start_new_session=True,
        )
        self._child = child
        assert child.stdout is not None
        deadline = time.monotonic() + READY_TIMEOUT_S
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise DriverError(f"bench simulators did not get ready within {READY_TIMEOUT_S:.0f} s")
            readable, _, _ = select.select([child.stdout], [], [], remaining)
            if not readable:
                continue
            line = child.stdout.readline()
            if not line:
                raise DriverError(
                    f"bench simulators exited with code {child.wait()} before getting ready "
                    "(their error is above)"
                )
            if line.startswith("ready "):
                self.values.update(json.loads(line[len("ready "):]))
                break
        for simulator in simulators:
            self.where[simulator.name] = f"child process {child.pid}"
            if simulator.name in self._hubs:
                served = self.values.get(simulator.name, {}).get("channel")
                self.where[simulator.name] += f" (its virtual CAN bus served at {served})"
            self._remote.add(simulator.name)
        threading.Thread(target=self._drain, args=(child,), name="bench-peers-output", daemon=True).start()

    def _drain(self, child: subprocess.Popen[str]) -> None:
        """Read the child's output: replies to commands, device samples, other lines (logged)."""
        assert child.stdout is not None
        for line in child.stdout:
            message = control_message(line)
            if message is None:
                logger.debug("simulators: %s", line.rstrip())
            elif "sample" in message:
                self._latest_child_sample = message["devices"]
                self._child_samples.append((float(message["sample"]), message["devices"]))
            elif "id" in message:
                waiting = self._replies.get(message["id"])
                if waiting is not None:
                    waiting[1].append(message)
                    waiting[0].set()
        for event, _ in list(self._replies.values()):
            event.set()  # the child is gone: nobody will answer
        if self._stopping:
            return
        code = child.wait()
        how = f"signal {-code}" if code < 0 else f"exit code {code}"
        names = ", ".join(sorted(self._remote)) or "of the child process"
        self.failure = f"simulator {names} died ({how})"
        logger.error("%s: the devices it simulated are gone", self.failure)
        for listener in list(self._death_listeners):
            try:
                listener(self.failure)
            except Exception:  # noqa: BLE001 - one listener's failure does not silence the others
                logger.exception("a listener of the simulators' death failed")

    def on_death(self, listener: Any) -> None:
        """Call ``listener(text)`` (on a thread of its own) if the simulators' child process ends
        on its own, text being :attr:`failure`; at once if it already has."""
        self._death_listeners.append(listener)
        if self.failure is not None:
            listener(self.failure)

    def _ask_child(self, command: dict[str, Any], timeout_s: float = CONTROL_TIMEOUT_S) -> dict[str, Any]:
        child = self._child
        if child is None or child.stdin is None or child.poll() is not None:
            raise DriverError("the bench simulators' process is not running")
        with self._child_lock:
            self._next_request += 1
            request = self._next_request
            waiting: tuple[threading.Event, list[dict[str, Any]]] = (threading.Event(), [])
            self._replies[request] = waiting
            try:
                child.stdin.write(json.dumps({"id": request, **command}) + "\n")
                child.stdin.flush()
            except (BrokenPipeError, OSError) as error:
                self._replies.pop(request, None)
                raise DriverError(f"the bench simulators' process does not take commands: {error}") from None
        try:
            if not waiting[0].wait(timeout_s) or not waiting[1]:
                raise DriverError(f"the bench simulators' process did not answer {command.get('command')!r} "
                                  f"within {timeout_s:g} s")
        finally:
            self._replies.pop(request, None)
        reply = waiting[1][0]
        if "error" in reply:
            raise DriverError(f"bench simulators: {reply['error']}")
        return reply

    @property
    def child_pid(self) -> int | None:
        """The process id of the simulators' child process, None when none runs."""
        child = self._child
        return child.pid if child is not None and child.poll() is None else None

    @property
    def vocabulary(self) -> BenchVocabulary:
        """The devices, faults and observable keys of this bench's simulators."""
        return BenchVocabulary(self.settings.simulators, self.cart_config)

    def inject(self, simulator: str, device: str | None, kind: str, **arguments: Any) -> float:
        """Inject fault ``kind`` into ``device`` of ``simulator`` (see :mod:`bench.faults`),
        wherever the simulator runs; returns the ``time.monotonic()`` at which it took effect.

        A fault the simulator does not offer, or bad arguments, raise a ConfigError (a ValueError)
        naming the key and listing what there is; a simulator that cannot do it, a DriverError.
        """
        call = self.vocabulary.check_fault(simulator, device, kind, arguments, f"fault {kind!r}")
        device_name = call.device.partition(":")[2]
        if simulator in self._controls:
            self._controls[simulator].inject(device_name, call.kind, call.arguments)
            return time.monotonic()
        reply = self._ask_child({"command": "inject", "simulator": simulator, "device": device_name,
                                 "kind": call.kind, "arguments": call.arguments})
        return float(reply["time"])

    def start_sampling(self, interval_s: float) -> None:
        """Have the child process send every device's state each ``interval_s`` (0 stops it);
        simulators in this process are read when :meth:`take_samples` is called."""
        if self._remote:
            self._ask_child({"command": "sample", "interval_s": interval_s})

    def take_samples(self) -> list[tuple[float, dict[str, dict[str, Any]]]]:
        """Device states since the last call, as ``(time.monotonic(), {device: state})``: one
        reading of the simulators in this process now, and the child's samples received since."""
        samples = []
        while self._child_samples:
            samples.append(self._child_samples.popleft())
        if self._controls:
            now = time.monotonic()
            devices: dict[str, dict[str, Any]] = {}
            for control in self._controls.values():
                devices.update(control.observe())
            samples.append((now, devices))
        return samples

    def observe(self, fresh: bool = False) -> dict[str, dict[str, Any]]:
        """Every simulated device's state: read now in this process, the latest sample from the
        child (when sampling and not ``fresh``, else asked for now)."""
        devices: dict[str, dict[str, Any]] = {}
        if self._remote:
            latest = None if fresh else self._latest_child_sample
            devices.update(latest or self._ask_child({"command": "observe"})["devices"])
        for control in self._controls.values():
            devices.update(control.observe())
        return devices

    def substitute(self, cart_config: Mapping[str, Any]) -> dict[str, Any]:
        """The cart's config with the simulators' ``${NAME.KEY}`` values filled in."""
        return substitute(dict(cart_config), self.values, self.source)

    def stop(self) -> None:
        """Stop every simulator; idempotent."""
        self._stopping = True
        for started in reversed(self._local):
            try:
                started.stop()
            except Exception:  # noqa: BLE001 - stop the others too
                logger.exception("stopping simulator %s", started.name)
        self._local = []
        child, self._child = self._child, None
        if child is not None:
            if child.poll() is None:
                child.send_signal(signal.SIGTERM)
                try:
                    child.wait(5.0)
                except subprocess.TimeoutExpired:
                    child.kill()
                    child.wait(5.0)
            if child.stdin is not None:
                child.stdin.close()
        self._workdir.cleanup()

    def __enter__(self) -> BenchPeers:
        return self.start()

    def __exit__(self, *exc_info: object) -> None:
        self.stop()


def start_bench(table: Mapping[str, Any], cart_config: Mapping[str, Any], source: str) -> tuple[BenchPeers, BenchSettings]:
    """Parse ``[bench]`` and start its simulators (the ``ladder bench`` entry point)."""
    settings = read_bench_settings(table, source, cart_config)
    return BenchPeers(settings, cart_config, source).start(), settings
