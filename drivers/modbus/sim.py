"""Simulated Modbus peers: a velocity drive and a BMS, served by pymodbus over TCP or RTU.

The register layout comes from the same :class:`DriveRegisterMap` / :class:`BatteryRegisterMap`
the driver uses, so a config entry for a new device also gives its simulator. Built on
pymodbus 3.16's ``SimDevice`` / ``SimData`` (the non-deprecated datastore); the model is
integrated lazily on each access, so no task ticks while nobody asks.

Behaviour of the drive:

- control word bit ``control_enable_bit`` enables, ``control_quick_stop_bit`` brakes at the
  quick-stop ramp, a rising edge of ``control_fault_reset_bit`` clears a fault;
- actual speed ramps toward the setpoint at ``acceleration_rpm_s``; disabled, it coasts down
  at the same rate; a fault, a stall (``stall``) or quick stop bring it to zero;
- the status word reports enabled / quick stop / fault bits, the fault-code register the code;
- no write for ``watchdog_s`` while enabled → fault ``COMM_TIMEOUT_FAULT`` (as real VFDs do);
- exception codes: a function other than those in :data:`SUPPORTED_FUNCTIONS` → 0x01; a read
  of 0 or more than 125 registers, a write of 0 or more than 123 → 0x03; an address outside
  the map → 0x02 (illegal data address); a write to a read-only register → 0x02 (pymodbus's
  read-only convention); a setpoint beyond ``max_rpm`` → 0x03 (illegal data value);
  ``device_failure`` set → 0x04;
- Safe Torque Off as ABB ACS580 / ACS880 drives report it (their firmware manuals' fault 5091
  "Safe torque off"): :meth:`SimulatedDrive.open_sto` takes the power stage off at once (the
  motor coasts) and trips with fault code 0x5091 (or the map's ``sto_fault_code``) if it was
  running, and again on any enable while the input is open; a fault reset does not take until
  :meth:`SimulatedDrive.close_sto`;
- fault injection: :meth:`SimulatedDrive.inject_fault`, ``stall``; on any peer
  :meth:`~_Peer.raise_exception` (an exception code for requests touching a named register) and
  ``silent`` (that station answers nothing; on TCP its gateway answers 0x0B), on a BMS
  :meth:`SimulatedBattery.set_state_of_charge` and ``voltage_sag_v``; on the server ``silent``
  (answers are dropped, though requests still act on the drive: a broken return path), ``delay_s`` (answers come late) and :meth:`SimulatedModbusServer.hold`
  (answers wait until :meth:`~SimulatedModbusServer.release`, for tests that need the driver's
  exchange to be busy at a known moment);
- what the driver sent is kept: ``control_words`` and ``setpoints`` (each written, in order,
  recent ones) and ``fault_resets`` (rising edges of the reset bit).

Unit ids: see :class:`SimulatedModbusServer` (no reply on RTU for another unit, 0x0B on TCP).

Command line (also ``ladder sim modbus``; ``--help`` describes every mode and command)::

    python -m drivers.modbus.sim drive --tcp 127.0.0.1:5020
    python -m drivers.modbus.sim drive --tcp 127.0.0.1:5020 --config carts/configs/modbus_vfd.real.toml --table traction
    python -m drivers.modbus.sim bms --rtu /tmp/ttyB

It prints ``ready <address>`` once serving, then reads commands on stdin (``fault <code>``,
``reset``, ``stall on|off``, ``silent on|off``, ``delay <ms>``) until SIGTERM/SIGINT.
"""

from __future__ import annotations

import argparse
import asyncio
import ipaddress
import logging
import signal
import sys
import threading
import time
import tomllib
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from pymodbus.constants import ExcCodes
from pymodbus.framer import FramerType
from pymodbus.pdu import ExceptionResponse, ModbusPDU
from pymodbus.server import ModbusSerialServer, ModbusTcpServer
from pymodbus.simulator import DataType, SimData, SimDevice

from drivers.config import ConfigError
from drivers.modbus.registers import BatteryRegisterMap, DriveRegisterMap, RegisterSpec, register_map_from_config
from drivers.sim_commands import ArgumentParser, command_number, number_in, serve_commands

logger = logging.getLogger("ladder.drivers.modbus.sim")

COMM_TIMEOUT_FAULT = 0x7500
#: ABB ACS580 / ACS880 fault 5091 "Safe torque off" (ABB drives show fault codes in hexadecimal).
STO_FAULT = 0x5091
_HOLDING_CODES = {3, 6, 16, 22, 23}

#: The function codes the simulated peers implement: read holding registers (3), read input
#: registers (4), write single register (6), write multiple registers (16), as a VFD or BMS that
#: offers only these. Any other is answered with exception 0x01 (illegal function).
SUPPORTED_FUNCTIONS = frozenset({3, 4, 6, 16})
_WRITE_FUNCTIONS = frozenset({6, 16})
_SILENT = "silent"


def _layout(registers: dict[str, RegisterSpec]) -> tuple[list[SimData], list[SimData]]:
    holding: list[SimData] = []
    inputs: list[SimData] = []
    for spec in registers.values():
        block = holding if spec.table == "holding" else inputs
        block.append(
            SimData(
                address=spec.address,
                count=spec.count,
                datatype=DataType.REGISTERS,
                readonly=not spec.writable,
            )
        )
    # SimDevice needs every table non-empty; a lone invalid register answers 0x02 like a gap.
    empty_marker = [SimData(address=0xFFFE, datatype=DataType.INVALID)]
    return holding or empty_marker, inputs or empty_marker


def _bit_tables() -> tuple[list[SimData], list[SimData]]:
    # The drive has no coils or discrete inputs, but SimDevice wants one block of each.
    return [SimData(address=0, values=False, datatype=DataType.BITS)], [
        SimData(address=0, values=False, datatype=DataType.BITS)
    ]


#: The exception codes a station may answer (Modbus Application Protocol V1.1b3, 7).
EXCEPTION_CODES = frozenset(int(code) for code in ExcCodes)


def _check_exception(peer: _Peer, register: str, code: int) -> None:
    if register not in peer.registers:
        raise ValueError(f"no register {register!r} (registers: {', '.join(peer.registers)})")
    if code not in EXCEPTION_CODES:
        known = ", ".join(f"{value:#04x}" for value in sorted(EXCEPTION_CODES))
        raise ValueError(f"exception code {code!r} is not a Modbus exception code ({known})")


class _Peer:
    """Shared plumbing: publish model values into the register block on each access."""

    registers: dict[str, RegisterSpec]

    def __init__(self, device_id: int) -> None:
        self.device_id = device_id
        self.lock = threading.Lock()
        self.device_failure = False
        self.accesses = 0
        #: Fault injection: register name -> exception code answered to any request that
        #: touches the register, until removed.
        self.register_exceptions: dict[str, int] = {}
        #: Fault injection: the station answers nothing (on TCP its gateway answers 0x0B).
        self.silent = False

    def values(self) -> dict[str, float]:  # pragma: no cover - overridden
        raise NotImplementedError

    def raw_values(self) -> dict[str, int]:
        """Raw integers to publish, for registers given as raw words (status, codes)."""
        return {}

    def on_write(self, words: dict[str, list[int]]) -> ExcCodes | None:
        return None

    def raise_exception(self, register: str, code: int) -> None:
        """Fault injection: answer exception ``code`` to requests touching ``register`` (a name
        of the register map) until :meth:`clear_exception`."""
        _check_exception(self, register, code)
        with self.lock:
            self.register_exceptions[register] = code

    def clear_exception(self, register: str | None = None) -> None:
        """End :meth:`raise_exception` for ``register`` (every register when None)."""
        with self.lock:
            if register is None:
                self.register_exceptions.clear()
            else:
                self.register_exceptions.pop(register, None)

    def device(self) -> SimDevice:
        holding, inputs = _layout(self.registers)
        coils, discrete = _bit_tables()
        return SimDevice(
            id=self.device_id, simdata=(coils, discrete, holding, inputs), action=self._action
        )

    async def _action(
        self,
        function_code: int,
        start_address: int,
        address: int,
        count: int,
        registers: list[int],
        set_values: list[int] | list[bool] | None,
    ) -> ExcCodes | None:
        table = "holding" if function_code in _HOLDING_CODES else "input"
        with self.lock:
            self.accesses += 1
            if self.device_failure:
                return ExcCodes.DEVICE_FAILURE
            for name, code in self.register_exceptions.items():
                spec = self.registers[name]
                if spec.table == table and spec.address < address + count and address < spec.address + spec.count:
                    return ExcCodes(code)
            if set_values is not None and table == "holding":
                words: dict[str, list[int]] = {}
                end = address + len(set_values)
                for name, spec in self.registers.items():
                    if spec.table == "holding" and address <= spec.address and spec.address + spec.count <= end:
                        offset = spec.address - address
                        words[name] = [int(v) for v in set_values[offset : offset + spec.count]]
                result = self.on_write(words)
                if result is not None:
                    return result
            values = self.values()
            raw = self.raw_values()
            for name, spec in self.registers.items():
                if spec.table != table or (name not in values and name not in raw):
                    continue
                if set_values is not None and spec.writable:
                    continue
                offset = spec.address - start_address
                if 0 <= offset and offset + spec.count <= len(registers):
                    encoded = spec.encode_raw(raw[name]) if name in raw else spec.encode(values[name])
                    registers[offset : offset + spec.count] = encoded
        return None


@dataclass
class DriveDynamics:
    """The simulated drive's physical limits."""

    acceleration_rpm_s: float = 3000.0
    quick_stop_rpm_s: float = 12000.0
    max_rpm: float = 6000.0
    watchdog_s: float = 1.0


class SimulatedDrive(_Peer):
    """A velocity drive's register behaviour (see the module docstring)."""

    def __init__(
        self,
        registers: DriveRegisterMap | None = None,
        dynamics: DriveDynamics | None = None,
        device_id: int = 1,
        clock=time.monotonic,
    ) -> None:
        super().__init__(device_id)
        self.register_map = registers or DriveRegisterMap()
        self.registers = self.register_map.named_registers()
        self.dynamics = dynamics or DriveDynamics()
        self._clock = clock
        self._last_step = clock()
        self._last_write = clock()
        self.control = 0
        self.setpoint_rpm = 0.0
        self.actual_rpm = 0.0
        self.fault_code = 0
        self.stall = False
        #: Fault injection: the Safe Torque Off input is open (its e-stop chain broken).
        self.sto_open = False
        self.writes = 0
        self.fault_resets = 0
        self.control_words: deque[int] = deque(maxlen=1024)
        self.setpoints: deque[float] = deque(maxlen=1024)  # each setpoint written (rpm), in order

    def _bit(self, word: int, bit: int) -> bool:
        return bool(word & (1 << bit))

    def inject_fault(self, code: int) -> None:
        """Put the drive in FAULT with ``code`` (it brakes to zero)."""
        with self.lock:
            self._step()
            self.fault_code = code

    @property
    def sto_fault_code(self) -> int:
        """The fault code this drive trips with on Safe Torque Off."""
        return self.register_map.sto_fault_code or STO_FAULT

    def open_sto(self) -> None:
        """Fault injection: the STO input opens: power stage off, tripped if it was on."""
        with self.lock:
            self._step()
            if self.enabled:
                self.fault_code = self.sto_fault_code
            self.sto_open = True

    def close_sto(self) -> None:
        """End :meth:`open_sto`: a fault reset takes again."""
        with self.lock:
            self._step()
            self.sto_open = False

    @property
    def enabled(self) -> bool:
        """Power stage on (enable bit set, no fault, STO closed)."""
        return (self._bit(self.control, self.register_map.control_enable_bit) and not self.fault_code
                and not self.sto_open)

    def _step(self) -> None:
        now = self._clock()
        elapsed = max(0.0, now - self._last_step)
        self._last_step = now
        dynamics = self.dynamics
        if self.enabled and now - self._last_write > dynamics.watchdog_s:
            logger.warning("sim drive: no write for %.2f s, communication fault", dynamics.watchdog_s)
            self.fault_code = COMM_TIMEOUT_FAULT
        quick_stop = self._bit(self.control, self.register_map.control_quick_stop_bit)
        if self.enabled and not quick_stop and not self.stall:
            target, rate = self.setpoint_rpm, dynamics.acceleration_rpm_s
        elif self.sto_open:
            target, rate = 0.0, dynamics.acceleration_rpm_s  # no torque: it runs down as disabled
        elif self.fault_code or quick_stop or self.stall:
            target, rate = 0.0, dynamics.quick_stop_rpm_s
        else:
            target, rate = 0.0, dynamics.acceleration_rpm_s
        change = max(-rate * elapsed, min(rate * elapsed, target - self.actual_rpm))
        self.actual_rpm += change

    def values(self) -> dict[str, float]:
        self._step()
        return {"actual": self.actual_rpm}

    def raw_values(self) -> dict[str, int]:
        register_map = self.register_map
        status = 0
        if self.fault_code:
            status |= 1 << register_map.status_fault_bit
        elif self.enabled:
            status |= 1 << register_map.status_enabled_bit
            if self._bit(self.control, register_map.control_quick_stop_bit):
                status |= 1 << register_map.status_quick_stop_bit
        return {"status": status, "fault_code": self.fault_code}

    def on_write(self, words: dict[str, list[int]]) -> ExcCodes | None:
        self._step()
        if "setpoint" in words:
            rpm = self.registers["setpoint"].decode(words["setpoint"])
            if abs(rpm) > self.dynamics.max_rpm:
                return ExcCodes.ILLEGAL_VALUE
            self.setpoint_rpm = rpm
            self.setpoints.append(rpm)
        if "control" in words:
            control = self.registers["control"].decode_raw(words["control"])
            reset_bit = self.register_map.control_fault_reset_bit
            if self._bit(control, reset_bit) and not self._bit(self.control, reset_bit):
                if not self.sto_open:  # with the STO input open the trip stays
                    self.fault_code = 0
                self.fault_resets += 1
            enable_bit = self.register_map.control_enable_bit
            if self.sto_open and self._bit(control, enable_bit) and not self.fault_code:
                self.fault_code = self.sto_fault_code  # a start with STO open trips
            self.control = control
            self.control_words.append(control)
        self._last_write = self._clock()
        self.writes += 1
        return None


class SimulatedBattery(_Peer):
    """A BMS: state of charge falls with the drawn current; voltage sags with SoC and load.

    ``load_a`` is the current the cart draws; the model integrates charge between accesses.
    """

    #: Open-circuit voltage per cell (V) against state of charge (%), linear between the points.
    OPEN_CIRCUIT_CURVE: tuple[tuple[float, float], ...] = (
        (0, 3.0), (10, 3.45), (20, 3.6), (50, 3.75), (80, 3.95), (100, 4.15),
    )

    def __init__(
        self,
        registers: BatteryRegisterMap | None = None,
        capacity_ah: float = 40.0,
        cells: int = 13,
        state_of_charge: float = 90.0,
        load_a: float = 8.0,
        device_id: int = 2,
        clock=time.monotonic,
        time_scale: float = 1.0,
    ) -> None:
        super().__init__(device_id)
        self.register_map = registers or BatteryRegisterMap()
        self.registers = self.register_map.named_registers()
        self.capacity_ah = capacity_ah
        self.cells = cells
        self.state_of_charge = state_of_charge
        self.load_a = load_a
        self.temperature_c = 25.0
        self.internal_resistance_ohm = 0.05
        self.voltage_sag_v = 0.0  # fault injection: volts the pack sags by
        self.time_scale = time_scale
        self._clock = clock
        self._last_step = clock()

    def _step(self) -> None:
        now = self._clock()
        hours = max(0.0, now - self._last_step) * self.time_scale / 3600.0
        self._last_step = now
        used_percent = self.load_a * hours / self.capacity_ah * 100.0
        self.state_of_charge = max(0.0, min(100.0, self.state_of_charge - used_percent))
        # Heats with I^2 R, cools toward 25 °C with a time constant of about 10 minutes.
        heat = self.load_a**2 * self.internal_resistance_ohm * hours * 3600 / 2000.0
        cooling = (self.temperature_c - 25.0) * min(1.0, hours * 6.0)
        self.temperature_c += heat - cooling

    def open_circuit_voltage(self) -> float:
        """Per-pack voltage of a Li-ion pack at the present SoC (a piecewise-linear curve)."""
        points = self.OPEN_CIRCUIT_CURVE
        soc = self.state_of_charge
        for (soc_low, volt_low), (soc_high, volt_high) in zip(points, points[1:]):
            if soc <= soc_high:
                per_cell = volt_low + (volt_high - volt_low) * (soc - soc_low) / (soc_high - soc_low)
                return per_cell * self.cells
        return points[-1][1] * self.cells

    def set_state_of_charge(self, percent: float) -> None:
        """Fault injection: the state of charge jumps to ``percent`` (a BMS re-estimating it)."""
        if not 0 <= percent <= 100:
            raise ValueError(f"state of charge must be 0..100 %, got {percent!r}")
        with self.lock:
            self._step()
            self.state_of_charge = float(percent)

    def values(self) -> dict[str, float]:
        self._step()
        return {
            "state_of_charge": self.state_of_charge,
            "voltage": self.open_circuit_voltage() - self.load_a * self.internal_resistance_ohm
            - self.voltage_sag_v,
            "current": self.load_a,
            "temperature": self.temperature_c,
        }


class _Refused(ExceptionResponse):
    """A request the station rules refuse, standing in for it on its way through pymodbus.

    Returned by :meth:`_StationRules.trace_pdu` in place of the received request; pymodbus then
    asks it for its answer (``datastore_update``, the hook every request has) and gets this
    exception response, or, for ``silent``, a response that :meth:`_StationRules.trace_packet`
    drops before it reaches the wire.
    """

    def __init__(self, request: ModbusPDU, refusal: int | str) -> None:
        self.silent = refusal == _SILENT
        super().__init__(
            request.function_code,
            0 if self.silent else int(refusal),
            device_id=request.dev_id,
            transaction=request.transaction_id,
        )

    async def datastore_update(self, context: Any, device_id: int) -> ModbusPDU:
        return self


class _StationRules:
    """The unit and function rules of a :class:`SimulatedModbusServer`, on pymodbus's tracers.

    pymodbus servers take two documented callbacks, ``trace_pdu`` (each request decoded, each
    response before it is framed; it returns the PDU to go on with) and ``trace_packet`` (the
    bytes received and the bytes to send; it returns the bytes to go on with). Both run on the
    server's event loop, and pymodbus frames and sends a response in one call, so a response
    marked silent by ``trace_pdu`` is the very next packet ``trace_packet`` sees.
    """

    def __init__(self, station: SimulatedModbusServer) -> None:
        self.station = station
        self._drop_next_packet = False

    def trace_pdu(self, sending: bool, pdu: ModbusPDU) -> ModbusPDU:
        station = self.station
        if not sending:
            refusal = station.refusal(pdu.dev_id, pdu.function_code)
            return pdu if refusal is None else _Refused(pdu, refusal)
        if isinstance(pdu, _Refused):
            self._drop_next_packet = pdu.silent
        elif isinstance(pdu, ExceptionResponse) and station.is_not_answering(pdu.dev_id):
            # pymodbus answers a frame it cannot decode (an unknown function code) itself, without
            # a decoded request for trace_pdu to see; the unit rules still come first.
            refusal = station.refusal(pdu.dev_id, pdu.function_code & 0x7F)
            if refusal is None or refusal == _SILENT:  # None: a broadcast, never answered
                self._drop_next_packet = True
            else:
                pdu.exception_code = int(refusal)
        return pdu

    def trace_packet(self, sending: bool, data: bytes) -> bytes:
        if not sending:
            return data
        drop, self._drop_next_packet = self._drop_next_packet, False
        if drop or self.station.silent:
            return b""
        return data


def _is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return host == "localhost"


class SimulatedModbusServer:
    """Serves one or more simulated peers over TCP (loopback) or RTU, on its own thread.

    ``silent`` drops every answer (requests are still applied); ``delay_s`` delays answers.

    Each peer is a station at its own unit id (1 to 247), answering the function codes in
    :data:`SUPPORTED_FUNCTIONS`; anything else is exception 0x01. For a unit it does not
    simulate the server does what the standard asks of what it stands for:

    - RTU: it is the stations on a serial line, so a request for another unit gets no reply at
      all (that station is not there), and a broadcast (unit 0) write is executed by every
      station with no reply (a broadcast read is not a valid request: no reply, nothing done);
    - TCP: it serves several units behind one endpoint, as a TCP gateway in front of a serial
      line does (the bench puts the VFD at unit 1 and the BMS at unit 2 behind one port; a real
      cart reaches its BMS through such a gateway), so it answers exception 0x0B (gateway target
      device failed to respond) at once, as a gateway does after its own timeout. Broadcast is a
      serial-line service, so unit 0 is one more unit it does not simulate.

    ``requests_for_other_units`` counts the requests so refused (broadcast writes are
    ``broadcasts``); ``answered`` is notified after each of them.
    """

    def __init__(
        self,
        peers: Sequence[_Peer],
        *,
        tcp: tuple[str, int] | None = None,
        rtu_port: str | None = None,
        baudrate: int = 115200,
    ) -> None:
        if (tcp is None) == (rtu_port is None):
            raise ValueError("give exactly one of tcp=(host, port) or rtu_port=PATH")
        if tcp is not None and not _is_loopback(tcp[0]):
            # Modbus has no credential: a simulated device is for this machine's own processes.
            raise ValueError(f"a simulated Modbus TCP server listens on a loopback address only, got {tcp[0]!r}")
        units = [peer.device_id for peer in peers]
        for unit in units:
            if not 1 <= unit <= 247:
                raise ValueError(f"unit id {unit}: a simulated station's unit id is 1..247")
            if units.count(unit) > 1:
                raise ValueError(f"unit id {unit}: two simulated peers share it")
        self.units = frozenset(units)
        self.requests_for_other_units = 0
        self.broadcasts = 0
        self.answered = threading.Condition()
        self.peers = list(peers)
        self.tcp = tcp
        self.rtu_port = rtu_port
        self.baudrate = baudrate
        self.silent = False
        self.delay_s = 0.0
        self.address = ""
        self.request_held = threading.Event()  # set while a request waits in hold()
        self._released: asyncio.Event | None = None
        self._ready = threading.Event()
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stopped: asyncio.Event | None = None
        self._error: BaseException | None = None

    def refusal(self, unit: int, function_code: int) -> int | str | None:
        """How a request is refused before it reaches a peer: an exception code, "silent", or None.

        See the class docstring; counts what it refuses for another unit.
        """
        if self.rtu_port is not None and unit == 0:
            refusal: int | str | None = None if function_code in _WRITE_FUNCTIONS else _SILENT
            with self.answered:
                self.broadcasts += refusal is None
                self.requests_for_other_units += refusal is not None
                self.answered.notify_all()
            return refusal
        if unit in self.silent_units():
            return _SILENT if self.rtu_port is not None else int(ExcCodes.GATEWAY_NO_RESPONSE)
        if unit not in self.units:
            with self.answered:
                self.requests_for_other_units += 1
                self.answered.notify_all()
            return _SILENT if self.rtu_port is not None else int(ExcCodes.GATEWAY_NO_RESPONSE)
        if function_code not in SUPPORTED_FUNCTIONS:
            return int(ExcCodes.ILLEGAL_FUNCTION)
        return None

    def is_not_answering(self, unit: int) -> bool:
        """Whether requests for ``unit`` are refused whatever they ask (not simulated, or silent)."""
        return unit not in self.units or unit in self.silent_units() or (unit == 0 and self.rtu_port is not None)

    def silent_units(self) -> set[int]:
        """Units whose peer is silent (fault injection: ``peer.silent``)."""
        return {peer.device_id for peer in self.peers if peer.silent}

    async def _serve(self) -> None:
        devices = [peer.device() for peer in self.peers]
        for peer, device in zip(self.peers, devices):
            device.action = self._delayed(peer)
        rules = _StationRules(self)
        tracers = {"trace_pdu": rules.trace_pdu, "trace_packet": rules.trace_packet}
        server: ModbusTcpServer | ModbusSerialServer
        if self.tcp is not None:
            server = ModbusTcpServer(devices, address=self.tcp, **tracers)
        else:
            server = ModbusSerialServer(
                devices, framer=FramerType.RTU, port=self.rtu_port, baudrate=self.baudrate,
                broadcast_enable=True, **tracers,
            )
        self._stopped = asyncio.Event()
        self._released = asyncio.Event()
        self._released.set()
        await server.serve_forever(background=True)
        if self.tcp is not None:
            host, port = self.tcp
            if port == 0:
                port = server.transport.sockets[0].getsockname()[1]
            self.address = f"tcp://{host}:{port}"
            self.tcp = (host, port)
        else:
            self.address = f"rtu:{self.rtu_port}"
        self._ready.set()
        try:
            await self._stopped.wait()
        finally:
            await server.shutdown()

    def _delayed(self, peer: _Peer):
        async def action(*arguments):
            released = self._released
            if released is not None and not released.is_set():
                self.request_held.set()
                await released.wait()
            if self.delay_s > 0:
                await asyncio.sleep(self.delay_s)
            return await peer._action(*arguments)

        return action

    def _call_in_loop(self, function, timeout_s: float = 5.0) -> None:
        loop = self._loop
        if loop is None or loop.is_closed():
            raise RuntimeError("simulated Modbus server is not running")
        done = threading.Event()

        def call() -> None:
            function()
            done.set()

        loop.call_soon_threadsafe(call)
        if not done.wait(timeout_s):
            raise TimeoutError(f"simulated Modbus server loop did not answer within {timeout_s} s")

    def hold(self) -> None:
        """Make every answer wait until :meth:`release`; ``request_held`` is set once one waits."""
        assert self._released is not None, "start() the server first"
        self.request_held.clear()
        self._call_in_loop(self._released.clear)

    def release(self) -> None:
        """Let held and later requests be answered again."""
        if self._released is not None:
            self._call_in_loop(self._released.set)
        self.request_held.clear()

    def _run(self) -> None:
        loop = asyncio.new_event_loop()
        self._loop = loop
        try:
            loop.run_until_complete(self._serve())
        except BaseException as error:  # reported to start()
            self._error = error
            self._ready.set()
        finally:
            # Requests still in flight when the server stopped: end them here, as asyncio.run()
            # would, instead of leaving "Task was destroyed but it is pending" at exit.
            pending = asyncio.all_tasks(loop)
            for task in pending:
                task.cancel()
            if pending:
                loop.run_until_complete(asyncio.gather(*pending, return_exceptions=True))
            loop.run_until_complete(loop.shutdown_asyncgens())
            loop.close()

    @property
    def port(self) -> int:
        """The TCP port served (after start())."""
        assert self.tcp is not None
        return self.tcp[1]

    def start(self, timeout_s: float = 5.0) -> SimulatedModbusServer:
        """Start serving; returns once the server accepts requests."""
        self._ready.clear()
        self._error = None
        self._thread = threading.Thread(target=self._run, name="modbus-sim", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout_s):
            raise TimeoutError(f"simulated Modbus server did not start within {timeout_s} s")
        if self._error is not None:
            raise RuntimeError(f"simulated Modbus server failed: {self._error}") from self._error
        return self

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop serving (connected clients are dropped); idempotent."""
        if self._thread is None:
            return
        loop, stopped = self._loop, self._stopped
        released = self._released
        if loop is not None and stopped is not None and not loop.is_closed():
            try:
                if released is not None:
                    loop.call_soon_threadsafe(released.set)
                loop.call_soon_threadsafe(stopped.set)
            except RuntimeError:
                pass
        self._thread.join(timeout_s)
        self._thread = None

    def __enter__(self) -> SimulatedModbusServer:
        return self.start()

    def __exit__(self, *exc_info: object) -> None:
        self.stop()


def _apply_command(line: str, server: SimulatedModbusServer) -> str:
    words = line.split()
    if not words:
        return ""
    drives = [peer for peer in server.peers if isinstance(peer, SimulatedDrive)]
    verb, arguments = words[0], words[1:]
    try:
        if verb == "fault" and drives:
            code = int(command_number(arguments[0], 1, 0xFFFF, "a fault code (reset clears one)", integer=True))
            for drive in drives:
                drive.inject_fault(code)
        elif verb == "reset" and drives:
            for drive in drives:
                drive.inject_fault(0)
        elif verb == "stall" and drives and arguments[0] in ("on", "off"):
            for drive in drives:
                drive.stall = arguments[0] == "on"
        elif verb == "silent" and arguments[0] in ("on", "off"):
            server.silent = arguments[0] == "on"
        elif verb == "delay":
            server.delay_s = command_number(arguments[0], 0, 60_000, "a delay in ms") / 1000.0
        else:
            return f"error unknown command {line!r}"
    except (IndexError, ValueError) as error:
        detail = f": {error}" if str(error) and not isinstance(error, IndexError) else ""
        return f"error bad arguments in {line!r}{detail}"
    return f"ok {line}"


COMMAND_LINE_DESCRIPTION = """\
Simulated Modbus peers, for a controller or driver to talk to: a velocity drive (VFD), a
battery management system (BMS), or both behind one server.

what to simulate:
  drive   a VFD in holding registers: control word (enable, quick stop, a rising edge of the
          fault-reset bit clears a fault), signed setpoint in rpm, actual speed (ramping at
          --acceleration), status word, fault code; no write for 1 s while enabled faults it
  bms     a BMS in input registers: state of charge, voltage, current, temperature; the pack
          discharges as time passes
  both    the drive at --drive-id and the BMS at --bms-id behind one server

where to serve (one of):
  --tcp HOST:PORT   Modbus TCP; port 0 takes any free port. Like a TCP gateway, it answers
                    exception 0x0B for a unit it does not simulate.
  --rtu PATH        Modbus RTU on a serial port or a pty (e.g. one end of a socat pty pair).
                    Like the stations on a serial line, it does not reply to a request for
                    another unit; a broadcast (unit 0) write is executed, with no reply.

register map: the register maps' defaults, or those of a cart config: --config FILE --table
NAME reads table [NAME]'s registers as the cart reads them (the unit id is then the table's
link.device_id unless --drive-id / --bms-id says otherwise).

Once serving it prints "ready ADDRESS" (e.g. "ready tcp://127.0.0.1:5020"), then reads
commands on standard input, one a line, and answers each with "ok ..." or "error ...":
  fault CODE      the drive faults with CODE (decimal, or hexadecimal with 0x)
  reset           the drive's fault is cleared
  stall on|off    the drive stops following its setpoint (as a blocked motor)
  silent on|off   every answer is dropped (requests still act on the peers)
  delay MS        every answer comes MS milliseconds late
It runs until SIGTERM or SIGINT (Ctrl-C)."""


def _read_config(path: str) -> dict:
    try:
        with open(path, "rb") as file:
            return tomllib.load(file)
    except OSError as error:
        raise ConfigError(f"config {path!r}", None, error.strerror or str(error)) from None
    except UnicodeDecodeError:
        raise ConfigError(f"config {path!r}", None, "not UTF-8 text (TOML files are UTF-8)") from None
    except tomllib.TOMLDecodeError as error:
        raise ConfigError(f"config {path!r}", None, f"not valid TOML: {error}") from None


def _unit_in_table(config: dict, table: str | None) -> int | None:
    """The ``link.device_id`` of cart table ``[table]``, when it gives one."""
    link = config.get(table, {}).get("link") if table else None
    device_id = link.get("device_id") if isinstance(link, dict) else None
    return device_id if isinstance(device_id, int) and not isinstance(device_id, bool) else None


def main(argv: Sequence[str] | None = None, prog: str | None = None) -> int:
    """Run a simulated drive and/or BMS until SIGTERM/SIGINT (``--help`` says how)."""
    parser = ArgumentParser(
        prog=prog or "python -m drivers.modbus.sim",
        description=COMMAND_LINE_DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("peer", choices=["drive", "bms", "both"], help="what to simulate: drive, bms, or both")
    where = parser.add_mutually_exclusive_group(required=True)
    where.add_argument("--tcp", metavar="HOST:PORT", help="serve Modbus TCP at HOST:PORT (port 0: any free port)")
    where.add_argument("--rtu", metavar="PATH", help="serve Modbus RTU on this serial port or pty")
    parser.add_argument("--baudrate", type=number_in(1, 10_000_000, integer=True, what="a baud rate"), default=115200,
                        help="RTU baud rate (default: %(default)s)")
    parser.add_argument("--config", metavar="FILE", help="a cart config (TOML) whose register map to serve")
    parser.add_argument(
        "--table", metavar="NAME",
        help="the cart table whose registers the peer uses (with 'both': the drive's), e.g. traction",
    )
    parser.add_argument("--bms-table", metavar="NAME", help="with 'both': the cart table of the BMS's registers, e.g. battery")
    parser.add_argument("--drive-id", type=int, metavar="UNIT", help="the drive's unit id (default: the table's, else 1)")
    parser.add_argument("--bms-id", type=int, metavar="UNIT", help="the BMS's unit id (default: the table's, else 2)")
    parser.add_argument(
        "--acceleration", type=number_in(0, 1e7, above_low=True, what="rpm per second"), default=3000.0,
        metavar="RPM_PER_S",
        help="the drive's ramp in rpm per second (default: %(default)s)",
    )
    parser.add_argument(
        "--state-of-charge", type=number_in(0, 100, what="a percentage"), default=90.0, metavar="PERCENT",
        help="the BMS's state of charge at start (default: %(default)s)",
    )
    arguments = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(name)s: %(message)s")

    drive_table = arguments.table if arguments.peer != "bms" else None
    bms_table = arguments.bms_table if arguments.peer == "both" else arguments.table if arguments.peer == "bms" else None
    if arguments.bms_table and arguments.peer != "both":
        parser.error("--bms-table: only with 'both' (for one peer, --table names its table)")
    if arguments.config is None and (arguments.table or arguments.bms_table):
        parser.error("--table / --bms-table name a table of a cart config: give --config FILE too")
    if arguments.config is not None and not (drive_table or bms_table):
        parser.error("--config: give --table NAME, the cart table whose registers to serve (e.g. traction)")
    drive_map: DriveRegisterMap | None = None
    bms_map: BatteryRegisterMap | None = None
    drive_id, bms_id = arguments.drive_id, arguments.bms_id
    if arguments.config is not None:
        try:
            config = _read_config(arguments.config)
            if drive_table:
                drive_map = register_map_from_config(config, drive_table, DriveRegisterMap, arguments.config)
            if bms_table:
                bms_map = register_map_from_config(config, bms_table, BatteryRegisterMap, arguments.config)
        except ConfigError as error:
            parser.error(str(error))
        drive_id = drive_id if drive_id is not None else _unit_in_table(config, drive_table)
        bms_id = bms_id if bms_id is not None else _unit_in_table(config, bms_table)

    peers: list[_Peer] = []
    if arguments.peer in ("drive", "both"):
        dynamics = DriveDynamics(acceleration_rpm_s=arguments.acceleration)
        peers.append(SimulatedDrive(drive_map, dynamics, device_id=1 if drive_id is None else drive_id))
    if arguments.peer in ("bms", "both"):
        peers.append(SimulatedBattery(
            bms_map, state_of_charge=arguments.state_of_charge, device_id=2 if bms_id is None else bms_id
        ))
    try:
        if arguments.tcp:
            host, _, port_text = arguments.tcp.rpartition(":")
            try:
                tcp = (host.strip("[]") or "127.0.0.1", int(port_text))
            except ValueError:
                parser.error(f"--tcp: expected HOST:PORT, got {arguments.tcp!r}")
            server = SimulatedModbusServer(peers, tcp=tcp)
        else:
            server = SimulatedModbusServer(peers, rtu_port=arguments.rtu, baudrate=arguments.baudrate)
    except ValueError as error:
        parser.error(str(error))
    done = threading.Event()
    for signal_number in (signal.SIGTERM, signal.SIGINT):
        signal.signal(signal_number, lambda *_: done.set())
    try:
        server.start()
    except (RuntimeError, TimeoutError) as error:
        print(f"error {error}", file=sys.stderr, flush=True)
        return 1
    print(f"ready {server.address}", flush=True)

    threading.Thread(target=serve_commands, args=(sys.stdin, lambda line: _apply_command(line, server), sys.stdout),
                     name="sim-commands", daemon=True).start()
    done.wait()
    server.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
