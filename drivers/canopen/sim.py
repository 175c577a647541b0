"""Simulated CANopen nodes: a CiA 402 velocity drive and a BMS, in-process or as a process.

The library's ``LocalNode`` answers SDO and keeps the object dictionary; everything a real node
does beyond that is done here: the CiA 301 services each NMT state serves (in STOPPED only NMT
and heartbeat), applying the PDO mappings a master writes (a PDO mapping nothing is disabled),
answering SYNC with TPDOs, taking RPDO data in, boot-up after an NMT reset (with the ~10 ms gap
before the first heartbeat), PDO COB-IDs an EDS wrote for another node id re-based on the node's
own, the CiA 402 state machine with the standard's statusword values, a first-order velocity
response with acceleration limits (integrated from elapsed time at every read, SYNC and 10 ms
tick, so values move with no SYNC on the bus), watching the controller's heartbeat (0x1016), and
faults a test can inject. An object a TPDO maps that the model does not compute goes out as its
EDS value or 0, said once at WARNING. The drive follows the mode the master writes to 0x6060:
profile velocity (3), profile position (1: the set-point handshake, a move limited by 0x6081 /
0x6083 / 0x6084, target reached), profile torque (4: torque actual follows the command, speed
follows the torque through a first-order load), homing (6: current position, limit and home
switch methods), and cyclic synchronous position, velocity and torque (8, 9, 10: a target per
SYNC, interpolated over 0x60C2; missing targets or SYNCs fault the drive with an EMCY, as real
drives do). Behaviours real drives differ in (a mode change refused while halted, 0x6061 showing -1
during a change, a fault reset taken on a level) can be asked for (see
:class:`SimulatedCia402Drive`).

``python -m drivers.canopen.sim --interface udp_multicast --channel 239.74.163.2 --drive 5``
(or ``ladder sim canopen ...``) runs nodes on any bus until SIGTERM/SIGINT, with fault injection
by commands on standard input; ``--help`` lists them. ``main(argv, prog)`` is the entry the CLI
verb calls. It prints one line ``ready <nodes>`` on stdout once the nodes are on the bus.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import signal
import struct
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import can
import canopen

from drivers.base import DriverError
from drivers.canbus import CanBusSettings, open_can_bus
from drivers.canopen.cia402 import (
    DRIVE_FOLLOWS_COMMAND_BIT,
    FOLLOWING_ERROR_BIT,
    HALT_BIT,
    HOMING_START_BIT,
    NEW_SETPOINT_BIT,
    REMOTE_BIT,
    SETPOINT_ACKNOWLEDGE_BIT,
    STATUSWORD_BITS_OF_HOMING,
    STATUSWORD_OF_STATE,
    TARGET_REACHED_BIT,
    VOLTAGE_ENABLED_BIT,
    AbortConnectionOption,
    Cia402State,
    HomingStatus,
    describe_mode,
    transition,
)
from drivers.canopen.network import (
    NMT_PRE_OPERATIONAL,
    NMT_RESET_COMMUNICATION,
    NMT_RESET_NODE,
    NMT_START,
    NMT_STOP,
)
from drivers.canopen.settings import BMS_EDS, DRIVE_EDS, packaged_eds
from drivers.sim_commands import ArgumentParser, command_number, number_in, serve_commands

logger = logging.getLogger("ladder.drivers.canopen.sim")

BOOTUP_TO_HEARTBEAT_S = 0.01
# EMCY error codes (CiA 301 / CiA 402 part 2, as CANopenNode's CO_402_ErrorCodes.h lists them).
HEARTBEAT_ERROR = 0x8130  # "life guard error or heartbeat error"
#: Maxon EPOS4's EMCY for Safe Torque Off (its firmware specification's "STO error"): the STO
#: input opened while the power stage was on, or an enable was asked with it open.
STO_ERROR = 0x8A88
_POWER_STAGE_ON = (Cia402State.SWITCHED_ON, Cia402State.OPERATION_ENABLED, Cia402State.QUICK_STOP_ACTIVE)
FOLLOWING_ERROR = 0x8611  # "following error"
SYNC_CONTROLLER_ERROR = 0x8700  # "sync controller"
# SDO abort codes (CiA 301).
VALUE_RANGE_ABORT = 0x06090030  # "invalid value for parameter"
DEVICE_STATE_ABORT = 0x08000022  # "data cannot be transferred or stored because of the present device state"
PROFILE_POSITION_MODE = 1
PROFILE_VELOCITY_MODE = 3
PROFILE_TORQUE_MODE = 4
HOMING_MODE = 6
CYCLIC_POSITION_MODE = 8
CYCLIC_VELOCITY_MODE = 9
CYCLIC_TORQUE_MODE = 10
CYCLIC_MODES = frozenset({CYCLIC_POSITION_MODE, CYCLIC_VELOCITY_MODE, CYCLIC_TORQUE_MODE})
SUPPORTED_MODES = frozenset({PROFILE_POSITION_MODE, PROFILE_VELOCITY_MODE, PROFILE_TORQUE_MODE, HOMING_MODE}) | CYCLIC_MODES
#: Homing methods with a switch: (the switch, the direction the home edge is approached in, the
#: switch's state just before the edge on that approach). 0 ("no homing") is accepted and fails.
HOMING_SWITCHES: dict[int, tuple[str, int, bool]] = {
    17: ("negative limit", +1, True),  # leave the negative limit switch moving positive
    18: ("positive limit", -1, True),
    19: ("positive home", -1, True),  # falling edge, approached moving negative
    20: ("positive home", +1, False),  # rising edge, approached moving positive
    21: ("negative home", +1, True),
    22: ("negative home", -1, False),
}
SUPPORTED_HOMING_METHODS = frozenset(HOMING_SWITCHES) | {0, 35, 37}
#: Objects whose value the drive's model changes with time: a read advances the model first.
_LIVE_DRIVE_OBJECTS = frozenset({0x6041, 0x606C, 0x6064, 0x6077, 0x6061})


# --- Where python canopen's LocalNode has no public hook -----------------------------------------
# LocalNode answers NMT and SDO itself, in every state, and keeps what was written in its
# ``data_store`` dict; it offers no way to be silent in STOPPED, to send boot-up on a reset, or to
# go back to its defaults. These few functions are the only places that reach past its documented
# API (add_node, subscribe, get_data, set_data, the nmt heartbeat calls); the CiA 301 tests of the
# simulated nodes (tests/canopen/test_canopen_sim_cia301.py) run against both ends of pyproject's
# canopen range in CI (tools/ranges), so a release that moves them is seen there first.


def _take_over_nmt_and_sdo(network: canopen.Network, node: canopen.LocalNode) -> None:
    """Unhook the NMT and SDO handlers ``network.add_node(node)`` subscribed for the node."""
    network.unsubscribe(0, node.nmt.on_command)
    network.unsubscribe(node.sdo.rx_cobid, node.sdo.on_request)


def _apply_nmt_command(node: canopen.LocalNode, can_id: int, data: bytes, timestamp: float) -> None:
    """The NMT state change LocalNode makes for ``data`` (it sends the boot-up on a reset)."""
    node.nmt.on_command(can_id, data, timestamp)


def _answer_sdo(node: canopen.LocalNode, can_id: int, data: bytes, timestamp: float) -> None:
    """LocalNode's own answer to an SDO request frame."""
    node.sdo.on_request(can_id, data, timestamp)


def _written_values(node: canopen.LocalNode) -> dict[int, dict[int, bytes]]:
    """The raw values written to the node, by index and subindex (its defaults are not there)."""
    return node.data_store


@dataclass
class _HomingLeg:
    """Where a switch homing method stands: seeking the switch (fast) or approaching its edge."""

    switch: str
    approach: int  # +1 / -1: the direction of the final approach
    state_before_edge: bool
    searching: bool


def _mapping_entries(node: canopen.LocalNode, mapping_index: int) -> list[tuple[int, int, int]]:
    count = node.get_data(mapping_index, 0)[0]
    entries = []
    for subindex in range(1, count + 1):
        (entry,) = struct.unpack("<I", node.get_data(mapping_index, subindex))
        entries.append((entry >> 16, (entry >> 8) & 0xFF, entry & 0xFF))
    return entries


class _Pdo:
    """One PDO as its communication and mapping objects currently say."""

    def __init__(self, node: canopen.LocalNode, communication_index: int, mapping_index: int) -> None:
        self.mapping_index = mapping_index
        (cob_id,) = struct.unpack("<I", node.get_data(communication_index, 1))
        self.cob_id = cob_id & 0x7FF
        self.transmission_type = node.get_data(communication_index, 2)[0]
        try:
            (self.event_timer_ms,) = struct.unpack("<H", node.get_data(communication_index, 5))
        except canopen.SdoAbortedError:
            self.event_timer_ms = 0
        self.entries = _mapping_entries(node, mapping_index)
        length_bits = sum(bits for _, _, bits in self.entries)
        # CiA 301: a PDO whose mapping count is 0 is disabled, like one whose COB-ID has bit 31 set.
        self.valid = not cob_id & 0x8000_0000 and bool(self.entries) and length_bits <= 64
        self.sync_count = 0
        self.next_event = 0.0


#: The CiA 301 predefined connection set: (index, subindex) of a COB-ID object and its function
#: code base (COB-ID = base + node id). TPDO1-4, RPDO1-4, EMCY and the default SDO server.
PREDEFINED_COB_IDS: dict[tuple[int, int], int] = {
    **{(0x1800 + number, 1): 0x180 + 0x100 * number for number in range(4)},
    **{(0x1400 + number, 1): 0x200 + 0x100 * number for number in range(4)},
    (0x1014, 0): 0x080,
    (0x1200, 1): 0x600,
    (0x1200, 2): 0x580,
}
_COB_ID_FLAGS = 0xE000_0000  # bit 31 invalid, 30 no RTR, 29 extended frame
_SPEAKING_STATES = ("PRE-OPERATIONAL", "OPERATIONAL")  # CiA 301: where SDO, SYNC and EMCY are served


class SimulatedNode:
    """A ``LocalNode`` with NMT, heartbeat, PDO handling and silence injection done properly.

    What it serves in each NMT state is CiA 301's table: PRE-OPERATIONAL serves SDO, SYNC, EMCY,
    NMT and heartbeat; OPERATIONAL also PDOs; STOPPED only NMT and heartbeat (an EMCY raised
    there is kept and sent on leaving STOPPED, as CANopenNode does); INITIALISING only sends the
    boot-up.
    """

    kind = "node"

    def __init__(self, node_id: int, eds_path: str) -> None:
        self.node_id = node_id
        self.node = canopen.LocalNode(node_id, eds_path)
        self.eds_path = eds_path
        self.network: canopen.Network | None = None
        self.silent = False
        #: Fault injection: powered, but nothing reaches the node and nothing it sends leaves it.
        self.cable_cut = False
        self.heartbeat_suppressed = False
        self._lock = threading.RLock()
        self._tpdos: list[_Pdo] = []
        self._rpdos: dict[int, _Pdo] = {}
        self._pdo_dirty = True
        self._pending_rpdo: list[tuple[_Pdo, bytes]] = []
        self._rpdo_since_sync = False  # an RPDO came since the last SYNC (synchronous or not)
        self._held_emergencies: list[bytes] = []
        self._unmodelled_said: set[tuple[int, int]] = set()
        self._subscribed: list[tuple[int, Any]] = []
        rebased = self._rebase_cob_ids()
        if rebased:
            logger.info("simulated %s %d: COB-IDs %s of %s were written for another node id; re-based on %d",
                        self.kind, node_id, ", ".join(f"0x{i:04X}:{s:02X}" for i, s in rebased), eds_path, node_id)
        self.node.add_read_callback(self._on_read)
        self.node.add_write_callback(self._on_write)
        self._preop_timer: threading.Timer | None = None
        #: A master wrote 0x1017 since the last reset: the library's NMT started (or stopped) the
        #: heartbeat at that write, so the post-boot-up timer must not start a second stream.
        self._heartbeat_period_written = False

    # -- bus ---------------------------------------------------------------------------------

    def attach(self, network: canopen.Network) -> None:
        """Put the node on ``network`` (not yet booted: call :meth:`power_on`)."""
        self.network = network
        network.add_node(self.node)
        # Take NMT and SDO over so that a silent node really is silent and resets send boot-up.
        _take_over_nmt_and_sdo(network, self.node)
        self._subscribe(0, self._on_nmt)
        self._subscribe(self.node.sdo.rx_cobid, self._on_sdo)
        self._subscribe(0x80, self._on_sync)

    def _subscribe(self, can_id: int, callback: Any) -> None:
        def guarded(can_id: int, data: bytes, timestamp: float) -> None:
            try:
                callback(can_id, data, timestamp)
            except Exception:  # noqa: BLE001 - an exception here would stop the notifier
                logger.exception("simulated node %d: error on frame 0x%03X", self.node_id, can_id)

        self.network.subscribe(can_id, guarded)
        self._subscribed.append((can_id, guarded))

    def detach(self) -> None:
        """Stop producing and leave the network."""
        self.node.nmt.stop_heartbeat()
        if self._preop_timer is not None:
            self._preop_timer.cancel()
        subscriptions = self._subscribed + [(cob_id, self._on_rpdo) for cob_id in self._rpdos]
        for can_id, callback in subscriptions:
            try:
                self.network.unsubscribe(can_id, callback)
            except (KeyError, ValueError):
                pass
        self._subscribed.clear()
        self._rpdos.clear()

    @property
    def off_the_bus(self) -> bool:
        """Nothing passes between the node and the bus: no power, or a cut cable."""
        return self.silent or self.cable_cut

    def send(self, can_id: int, data: bytes) -> None:
        if self.off_the_bus or self.network is None:
            return
        try:
            self.network.send_message(can_id, data)
        except (can.CanError, OSError) as error:
            logger.warning("simulated node %d: send failed: %s", self.node_id, error)

    def send_emergency(self, code: int, register: int, data: bytes = b"") -> None:
        """An EMCY frame where CiA 301 allows one; in STOPPED it waits until the node may speak."""
        frame = struct.pack("<HB5s", code, register, data[:5])
        with self._lock:
            if self.nmt_state == "STOPPED":
                self._held_emergencies.append(frame)
                return
            if self.nmt_state not in _SPEAKING_STATES:
                return
        self.send(0x80 + self.node_id, frame)

    # -- NMT and heartbeat ---------------------------------------------------------------------

    def power_on(self) -> None:
        """Boot as after power-up: defaults everywhere, boot-up message, PRE-OPERATIONAL."""
        self._reset(application=True)

    def _rebase_cob_ids(self) -> list[tuple[int, int]]:
        """Put COB-IDs an EDS wrote for another node id on this node's own (CiA 301 predefined set).

        An EDS or DCF exported for node N carries literal COB-IDs such as 0x180 + N, which
        ``LocalNode`` keeps at any node id (it prefers ParameterValue, and a literal DefaultValue
        has no $NODEID to replace). They are stored as this node's values, as at a reset.
        """
        od = self.node.object_dictionary
        rebased = []
        for (index, subindex), base in PREDEFINED_COB_IDS.items():
            if index not in od:
                continue
            try:
                variable = od[index] if isinstance(od[index], canopen.objectdictionary.ODVariable) else od[index][subindex]
            except KeyError:
                continue
            value = variable.value if variable.value is not None else variable.default
            if not isinstance(value, int) or value & ~_COB_ID_FLAGS & ~0x7FF:
                continue  # absent, or a 29-bit identifier: not from the predefined set
            other_node = (value & 0x7FF) - base
            if 1 <= other_node <= 127 and other_node != self.node_id:
                own = (value & _COB_ID_FLAGS) | (base + self.node_id)
                _written_values(self.node).setdefault(index, {})[subindex] = variable.encode_raw(own)
                rebased.append((index, subindex))
        return rebased

    def _reset(self, application: bool) -> None:
        with self._lock:
            self.node.nmt.stop_heartbeat()
            written = _written_values(self.node)
            for index in list(written):
                if 0x1000 <= index < 0x2000 or application:
                    del written[index]
            self._rebase_cob_ids()
            self._pdo_dirty = True
            self._pending_rpdo.clear()
            self._held_emergencies.clear()
            self._heartbeat_period_written = False
            if application:
                self.reset_application()
            if self.off_the_bus:
                return
            self.node.nmt.send_command(NMT_RESET_NODE)  # state INITIALISING, sends the boot-up
            # Straight on to PRE-OPERATIONAL; the first heartbeat follows a little later, as a
            # heartbeat right behind the boot-up makes masters miss the boot-up.
            _apply_nmt_command(self.node, 0, bytes([NMT_PRE_OPERATIONAL, self.node_id]), 0.0)
            self._refresh_pdos()
        if self._preop_timer is not None:
            self._preop_timer.cancel()
        self._preop_timer = threading.Timer(BOOTUP_TO_HEARTBEAT_S, self._start_heartbeat_after_bootup)
        self._preop_timer.daemon = True
        self._preop_timer.start()

    def _start_heartbeat_after_bootup(self) -> None:
        with self._lock:
            if self.off_the_bus or self.heartbeat_suppressed or self._heartbeat_period_written:
                return
            (period,) = struct.unpack("<H", self.node.get_data(0x1017, 0))
            self.node.nmt.start_heartbeat(period)

    def _on_nmt(self, can_id: int, data: bytes, timestamp: float) -> None:
        if self.off_the_bus or len(data) < 2 or data[1] not in (0, self.node_id):
            return
        command = data[0]
        if command in (NMT_RESET_NODE, NMT_RESET_COMMUNICATION):
            self._reset(application=command == NMT_RESET_NODE)
        elif command in (NMT_START, NMT_STOP, NMT_PRE_OPERATIONAL):
            held: list[bytes] = []
            with self._lock:
                _apply_nmt_command(self.node, can_id, data, timestamp)
                if self.nmt_state != "OPERATIONAL":
                    self._pending_rpdo.clear()
                if self.nmt_state in _SPEAKING_STATES:
                    held, self._held_emergencies = self._held_emergencies, []
            for frame in held:
                self.send(0x80 + self.node_id, frame)

    @property
    def nmt_state(self) -> str:
        return self.node.nmt.state

    def _on_sdo(self, can_id: int, data: bytes, timestamp: float) -> None:
        # Under the lock: a reset on another thread passes through INITIALISING (no SDO there).
        with self._lock:
            if self.off_the_bus or self.nmt_state not in _SPEAKING_STATES:
                return  # CiA 301: no SDO in STOPPED (LocalNode alone would answer there too)
            _answer_sdo(self.node, can_id, data, timestamp)
            self._refresh_pdos()  # a PDO parameter written just now is in force at once

    def stop_heartbeat(self) -> None:
        """Fault injection: stop producing heartbeats (all else keeps working)."""
        with self._lock:  # the post-boot timer checks the flag and starts beating under the lock
            self.heartbeat_suppressed = True
            self.node.nmt.stop_heartbeat()

    def resume_heartbeat(self) -> None:
        """Undo :meth:`stop_heartbeat`."""
        with self._lock:
            self.heartbeat_suppressed = False
            if self.off_the_bus:
                return  # it starts when the node is back on the bus
            (period,) = struct.unpack("<H", self.node.get_data(0x1017, 0))
            self.node.nmt.start_heartbeat(period)

    def leave_operational(self, state: str = "PRE-OPERATIONAL") -> None:
        """Fault injection: the node changes its own NMT state to ``state`` ("PRE-OPERATIONAL"
        or "STOPPED"), as CANopenNode drops itself to PRE-OPERATIONAL when its error register is
        set; its heartbeat says so from then on, and it serves what that state serves."""
        commands = {"PRE-OPERATIONAL": NMT_PRE_OPERATIONAL, "STOPPED": NMT_STOP}
        if state not in commands:
            raise ValueError(f"state must be one of {', '.join(commands)}, got {state!r}")
        self._on_nmt(0, bytes([commands[state], self.node_id]), time.monotonic())

    def go_silent(self) -> None:
        """Fault injection: answer nothing and send nothing (a node whose power went)."""
        with self._lock:
            self.silent = True
            self.node.nmt.stop_heartbeat()

    def cut_cable(self) -> None:
        """Fault injection: the node keeps its power and runs on, but hears and says nothing."""
        with self._lock:
            self.cable_cut = True
            self.node.nmt.stop_heartbeat()

    def restore_cable(self) -> None:
        """End :meth:`cut_cable`: frames pass again and the heartbeat goes on where it was."""
        with self._lock:
            self.cable_cut = False
            if not self.heartbeat_suppressed:
                self.resume_heartbeat()

    def resume(self, reboot: bool = True) -> None:
        """End :meth:`go_silent`; ``reboot`` boots afresh as a node whose power came back."""
        self.silent = False
        if reboot:
            self.power_on()
        elif not self.heartbeat_suppressed:
            self.resume_heartbeat()

    # -- object dictionary -----------------------------------------------------------------------

    def _on_read(self, index: int, subindex: int, od: Any) -> Any:
        return self.read_object(index, subindex)

    def _on_write(self, index: int, subindex: int, od: Any, data: bytes) -> None:
        if 0x1400 <= index <= 0x1BFF:
            self._pdo_dirty = True
        if index == 0x1017:
            self._heartbeat_period_written = True
            if self.heartbeat_suppressed:
                self.node.nmt.stop_heartbeat()  # nmt.on_write, called before us, restarted it
        self.write_object(index, subindex, od.decode_raw(data))

    def read_object(self, index: int, subindex: int) -> Any:
        """A live value for ``index``, or None to use the stored one (subclasses override)."""
        return None

    def write_object(self, index: int, subindex: int, value: Any) -> None:
        """React to a write of ``index`` (subclasses override)."""

    def reset_application(self) -> None:
        """Back to power-on values (subclasses override)."""

    def advance(self, now: float) -> None:
        """Advance the model to ``now`` (subclasses override; called on every access and tick)."""

    def synchronised(self, now: float, received: bool) -> None:
        """A SYNC in OPERATIONAL, after the synchronous RPDOs were applied (``received``: an
        RPDO came since the last SYNC) and before the TPDOs go out (subclasses override)."""

    # -- PDO -------------------------------------------------------------------------------------

    def _refresh_pdos(self) -> None:
        if not self._pdo_dirty or self.network is None:
            return
        self._pdo_dirty = False
        od = self.node.object_dictionary
        tpdos = []
        rpdos = {}
        for number in range(512):
            for communication, mapping, kind in ((0x1800, 0x1A00, "TPDO"), (0x1400, 0x1600, "RPDO")):
                if communication + number not in od or mapping + number not in od:
                    continue
                try:
                    pdo = _Pdo(self.node, communication + number, mapping + number)
                except (canopen.SdoAbortedError, struct.error) as error:
                    logger.warning("simulated %s %d: %s%d is unusable (%s); it stays disabled",
                                   self.kind, self.node_id, kind, number + 1, error)
                    continue
                if kind == "TPDO":
                    tpdos.append(pdo)
                elif pdo.valid:
                    rpdos[pdo.cob_id] = pdo
        for cob_id in set(self._rpdos) - set(rpdos):
            self.network.unsubscribe(cob_id, self._on_rpdo)
        for cob_id in set(rpdos) - set(self._rpdos):
            self.network.subscribe(cob_id, self._on_rpdo)
        self._tpdos = tpdos
        self._rpdos = rpdos

    def _on_rpdo(self, can_id: int, data: bytes, timestamp: float) -> None:
        try:
            if self.off_the_bus or self.node.nmt.state != "OPERATIONAL":
                return
            with self._lock:
                pdo = self._rpdos.get(can_id)
                if pdo is None:
                    return
                self._rpdo_since_sync = True
                if pdo.transmission_type <= 240:
                    self._pending_rpdo.append((pdo, bytes(data)))
                else:
                    self._apply_rpdo(pdo, bytes(data))
        except Exception:  # noqa: BLE001 - an exception here would stop the notifier
            logger.exception("simulated node %d: RPDO 0x%03X", self.node_id, can_id)

    def _apply_rpdo(self, pdo: _Pdo, data: bytes) -> None:
        offset = 0
        for index, subindex, bits in pdo.entries:
            length = bits // 8
            try:
                self.node.set_data(index, subindex, data[offset : offset + length])
            except canopen.SdoAbortedError:
                pass  # refused as an SDO write of it would be (e.g. by the device's state): ignored
            offset += length

    def _is_modelled(self, index: int, subindex: int) -> bool:
        """Whether the node computes ``index`` or holds a value written to it."""
        return self.read_object(index, subindex) is not None or subindex in _written_values(self.node).get(index, {})

    def _mapped_bytes(self, pdo: _Pdo, index: int, subindex: int, bits: int) -> bytes:
        """One mapped object's bytes; what the node does not compute is its EDS value or 0."""
        length = bits // 8
        try:
            data = self.node.get_data(index, subindex)
            problem = None if self._is_modelled(index, subindex) else "which this simulator does not compute"
        except canopen.SdoAbortedError:
            data, problem = b"", "which this simulator does not compute"
        except (struct.error, OverflowError) as error:  # a value its EDS data type cannot hold
            data, problem = b"", f"whose value does not fit its EDS data type ({error})"
        if problem and (index, subindex) not in self._unmodelled_said:
            self._unmodelled_said.add((index, subindex))
            sent = f"its EDS value {int.from_bytes(data[:length], 'little')}" if data else "0 (no value in the EDS)"
            logger.warning("simulated %s %d: TPDO mapping 0x%04X has 0x%04X:%02X, %s; it sends %s there",
                           self.kind, self.node_id, pdo.mapping_index, index, subindex, problem, sent)
        return data[:length].ljust(length, b"\x00")

    def _tpdo_data(self, pdo: _Pdo) -> bytes:
        return b"".join(self._mapped_bytes(pdo, index, subindex, bits) for index, subindex, bits in pdo.entries)

    def _on_sync(self, can_id: int, data: bytes, timestamp: float) -> None:
        if self.off_the_bus or self.nmt_state not in _SPEAKING_STATES:
            return  # CiA 301: SYNC is not consumed in STOPPED
        with self._lock:
            self._refresh_pdos()
            pending, self._pending_rpdo = self._pending_rpdo, []
            for pdo, rpdo_data in pending:
                self._apply_rpdo(pdo, rpdo_data)
            now = time.monotonic()
            self.advance(now)
            if self.node.nmt.state != "OPERATIONAL":
                return
            received, self._rpdo_since_sync = self._rpdo_since_sync, False
            self.synchronised(now, received)
            for pdo in self._tpdos:
                if not pdo.valid or not 1 <= pdo.transmission_type <= 240:
                    continue
                pdo.sync_count += 1
                if pdo.sync_count >= pdo.transmission_type:
                    pdo.sync_count = 0
                    self.send(pdo.cob_id, self._tpdo_data(pdo))

    def housekeeping(self, now: float) -> None:
        """Timed work (the model, event-driven TPDOs); called about every 10 ms by the simulation."""
        with self._lock:
            self.advance(now)
            if self.off_the_bus or self.node.nmt.state != "OPERATIONAL":
                return
            self._refresh_pdos()
            for pdo in self._tpdos:
                if pdo.valid and pdo.transmission_type >= 254 and pdo.event_timer_ms:
                    if now >= pdo.next_event:
                        pdo.next_event = max(pdo.next_event + pdo.event_timer_ms / 1000, now)
                        self.send(pdo.cob_id, self._tpdo_data(pdo))


class SimulatedCia402Drive(SimulatedNode):
    """A CiA 402 drive: state machine, first-order velocity with acceleration limits, the modes.

    Positions are in counts: ``counts_per_revolution`` per motor turn, with velocity in drive
    units (``velocity_units_per_rpm`` per rpm); the defaults (1 and 1) make a count a revolution.
    In torque modes the speed settles at ``torque * rpm_per_per_mille`` with
    ``load_time_constant_s``.

    Modes (0x6060, shown in 0x6061): profile position (1), profile velocity (3), profile torque
    (4), homing (6), cyclic synchronous position (8), velocity (9), torque (10); others are
    refused (SDO abort; ignored in an RPDO). Cyclic modes take a new target with each SYNC: in
    position mode the demand moves linearly to it over the interpolation time period 0x60C2 (the
    SYNC interval when 0x60C2 is 0) and waits there for the next one;
    the position follows within max motor speed 0x6080, and a lag beyond following error window
    0x6065 for longer than 0x6066 ms sets statusword bit 13 and faults with EMCY 0x8611. A cyclic
    mode that gets ``missed_targets_limit`` SYNCs in a row without an RPDO, or no SYNC for
    ``sync_timeout_periods`` interpolation periods, faults with EMCY ``sync_error_code`` (0x8700
    "sync controller" by default), as real drives do when the master stops.

    Homing (0x6098): 35 and 37 take the current position as home; 17 / 18 home on the negative /
    positive limit switch (``negative_limit_position`` / ``positive_limit_position``, active beyond
    them); 19 / 20 on a positive home switch (active above ``home_switch_position``), at its falling
    / rising edge; 21 / 22 on a negative one (active below it). The switch is sought at 0x6099:01 and
    the edge approached at 0x6099:02, with acceleration 0x609A; a limit switch met on the way is a
    homing error. After homing the position reads home offset 0x607C. Switch positions are in the
    counts of power-on (homing moves the origin, not the switches).

    Behaviours of real drives a test can ask for: ``refuses_mode_change_while_halted`` (a new
    0x6060 is refused while controlword bit 8 is set), ``mode_display_delay_s`` (0x6061 shows -1 for
    that long after a change, and the drive holds meanwhile), ``fault_reset_needs_edge`` (False:
    bit 7 held high resets a fault too).

    Power loss (:meth:`go_silent`): the drive answers nothing, its power stage is off and its state
    machine gone (:attr:`powered` is False, the target and controlword lost); its motor coasts down
    as with the power stage off, or, with ``power_loss_stop = "brake"``, its holding brake stops it
    at once. When the power comes back it boots afresh.
    """

    kind = "drive"
    POWER_LOSS_STOPS = ("coast", "brake")

    def __init__(
        self,
        node_id: int,
        eds_path: str | None = None,
        time_constant_s: float = 0.05,
        target_window: int = 20,
        position_window: int = 1,
        rpm_per_per_mille: float = 2.0,
        load_time_constant_s: float = 0.2,
        counts_per_revolution: float = 1.0,
        velocity_units_per_rpm: float = 1.0,
        initial_position: float = 0.0,
        missed_targets_limit: int = 3,
        sync_timeout_periods: float = 3.0,
        sync_error_code: int = SYNC_CONTROLLER_ERROR,
        home_switch_position: float | None = None,
        negative_limit_position: float | None = None,
        positive_limit_position: float | None = None,
        refuses_mode_change_while_halted: bool = False,
        mode_display_delay_s: float = 0.0,
        fault_reset_needs_edge: bool = True,
        power_loss_stop: str = "coast",
    ) -> None:
        if power_loss_stop not in self.POWER_LOSS_STOPS:
            raise ValueError(f"power_loss_stop must be one of {', '.join(self.POWER_LOSS_STOPS)}, got {power_loss_stop!r}")
        self.power_loss_stop = power_loss_stop
        self.time_constant_s = time_constant_s
        self.target_window = target_window
        self.position_window = position_window
        self.rpm_per_per_mille = rpm_per_per_mille
        self.load_time_constant_s = load_time_constant_s
        # Counts per second at a velocity of one drive unit.
        self._counts_per_unit_second = counts_per_revolution / velocity_units_per_rpm / 60.0
        self.initial_position = float(initial_position)
        self.missed_targets_limit = missed_targets_limit
        self.sync_timeout_periods = sync_timeout_periods
        self.sync_error_code = sync_error_code
        self.home_switch_position = home_switch_position
        self.negative_limit_position = negative_limit_position
        self.positive_limit_position = positive_limit_position
        self.refuses_mode_change_while_halted = refuses_mode_change_while_halted
        self.mode_display_delay_s = mode_display_delay_s
        self.fault_reset_needs_edge = fault_reset_needs_edge
        self.mode_changes_refused = 0
        #: Fault injection: while True a fault reset leaves the drive in FAULT (its cause, an
        #: overtemperature say, is still there).
        self.fault_cause_present = False
        #: Fault injection: the STO input is open (its e-stop chain broken): no torque, no enable.
        self.sto_open = False
        self.follow_offset = 0.0
        self.following = True
        self.fault_code: int | None = None
        self._controller_node_id: int | None = None
        self._controller_timeout_s = 0.0
        self._controller_last_heartbeat: float | None = None
        #: Set once a heartbeat of the consumed controller (0x1016) arrived. CiA 301 (and
        #: CANopenNode) start heartbeat-consumer monitoring only from the first heartbeat
        #: received, so before this is set a silent controller faults nothing.
        self.controller_heartbeat_received = threading.Event()
        self.reset_application()
        super().__init__(node_id, eds_path or packaged_eds(DRIVE_EDS))

    def reset_application(self) -> None:
        self.cia402_state = Cia402State.SWITCH_ON_DISABLED
        self.controlword = 0
        self.target_velocity = 0
        self.velocity = 0.0
        self.position = self.initial_position
        self._position_shift = 0.0  # what homing added: the power-on position is position - shift
        self.mode = 3  # the mode in force (0x6061 unless a change is under way)
        self.requested_mode = 3  # 0x6060
        self._mode_change_due: float | None = None  # 0x6061 shows -1 until then
        self.target_position_input = 0  # 0x607A as last written
        self.position_target: int | None = None  # the set-point taken on the last handshake
        self.setpoint_acknowledged = False
        self._setpoint_edge = False
        self.target_torque = 0
        self.torque = 0
        self.fault_code = None
        self.error_register = 0  # 0x1001
        self._quick_stop_then_disabled = False  # 0x6007 = 3: SWITCH ON DISABLED once stopped
        self._last_update: float | None = None
        # Cyclic synchronous modes.
        self.missed_targets = 0  # SYNCs in a row without a new target
        self._last_sync: float | None = None
        self._sync_interval: float | None = None
        self._cyclic_since = 0.0  # when the drive last became OPERATION ENABLED in a cyclic mode
        self._demand_from = self._demand_to = self.position
        self._demand_start = 0.0
        self._demand_period = 0.02
        self._lagging_since: float | None = None
        self.following_error = False
        # Homing.
        self.homing = HomingStatus.INTERRUPTED  # "not started"
        self.homed = False
        self._homing_leg: _HomingLeg | None = None

    # -- fault injection -------------------------------------------------------------------------

    @property
    def powered(self) -> bool:
        """Whether the drive has power (False from :meth:`go_silent` to :meth:`resume`)."""
        return not self.silent

    def go_silent(self) -> None:
        """Fault injection: the drive's power goes (see the class docstring)."""
        with self._lock:
            self.advance(time.monotonic())
            super().go_silent()
            self.cia402_state = Cia402State.NOT_READY_TO_SWITCH_ON  # nothing drives the motor
            self._left_operation_enabled()
            self.controlword = 0
            self.target_velocity = 0
            self.target_torque = 0
            self.torque = 0
            self.position_target = None
            if self.power_loss_stop == "brake":
                self.velocity = 0.0

    def resume(self, reboot: bool = True) -> None:
        with self._lock:
            if not reboot and self.silent:
                self.cia402_state = Cia402State.SWITCH_ON_DISABLED  # its own initialisation done
            super().resume(reboot)

    def open_sto(self) -> None:
        """Fault injection: the Safe Torque Off input opens, as Maxon EPOS4 drives report it: the
        power stage goes off at once (the motor coasts); FAULT with EMCY 0x8A88 if it was on,
        and again on any enable while the input is open; a fault reset does not take until then."""
        with self._lock:
            self.sto_open = True
            power_stage_on = self.cia402_state in _POWER_STAGE_ON
        if power_stage_on:
            self.inject_fault(STO_ERROR, register=0x01)

    def close_sto(self) -> None:
        """End :meth:`open_sto`: a fault reset takes again, and the drive may be enabled."""
        with self._lock:
            self.sto_open = False

    def inject_fault(self, code: int = 0x2310, register: int = 0x03, data: bytes = b"") -> None:
        """Go to FAULT (via FAULT REACTION) and send an EMCY with ``code`` (default overcurrent)."""
        with self._lock:
            self.advance(time.monotonic())
            self.fault_code = code
            self.cia402_state = Cia402State.FAULT
            self.error_register = register
            self._left_operation_enabled()
        self.send_emergency(code, register, data)

    def follow_with_offset(self, offset: float) -> None:
        """Fault injection: settle at target + ``offset`` (native units)."""
        self.following = True
        self.follow_offset = offset

    def stop_following(self) -> None:
        """Fault injection: keep the present velocity whatever the target (a stuck axle)."""
        self.following = False

    def follow(self) -> None:
        """Back to following the target exactly."""
        self.following = True
        self.follow_offset = 0.0

    # -- objects ---------------------------------------------------------------------------------

    @property
    def mechanical_position(self) -> float:
        """Where the axle is, in the counts of power-on (homing moves the reported origin only)."""
        return self.position - self._position_shift

    @property
    def mode_changing(self) -> bool:
        """A mode change is under way (0x6061 shows -1)."""
        return self._mode_change_due is not None

    @property
    def mode_display(self) -> int:
        """0x6061: the mode in force, or -1 while a change is under way."""
        return -1 if self._mode_change_due is not None else self.mode

    @property
    def statusword(self) -> int:
        state = self.cia402_state
        word = STATUSWORD_OF_STATE[state] | REMOTE_BIT
        if state not in (Cia402State.SWITCH_ON_DISABLED, Cia402State.NOT_READY_TO_SWITCH_ON, Cia402State.FAULT):
            word |= VOLTAGE_ENABLED_BIT
        if self._mode_change_due is not None:
            return word  # no mode in force: no mode specific bits
        mode = self.mode
        enabled = state is Cia402State.OPERATION_ENABLED
        if mode == PROFILE_POSITION_MODE:
            if self.setpoint_acknowledged:
                word |= SETPOINT_ACKNOWLEDGE_BIT
            halted = enabled and self.controlword & HALT_BIT
            if (self.velocity == 0.0) if halted else abs(self.position - self._position_goal()) <= self.position_window:
                word |= TARGET_REACHED_BIT
        elif mode == PROFILE_TORQUE_MODE:
            if self.torque == self._effective_torque():
                word |= TARGET_REACHED_BIT
        elif mode == PROFILE_VELOCITY_MODE:
            if abs(self.velocity - self._effective_target()) <= self.target_window:
                word |= TARGET_REACHED_BIT
        elif mode == HOMING_MODE:
            word |= STATUSWORD_BITS_OF_HOMING[self.homing]
        elif mode in CYCLIC_MODES:
            if enabled and not self.following_error:
                word |= DRIVE_FOLLOWS_COMMAND_BIT
            if mode == CYCLIC_POSITION_MODE and self.following_error:
                word |= FOLLOWING_ERROR_BIT
        return word

    def read_object(self, index: int, subindex: int) -> Any:
        if index in _LIVE_DRIVE_OBJECTS:
            self.advance(time.monotonic())  # what is read is where the drive is now, SYNC or not
        if index == 0x6041:
            return self.statusword
        if index == 0x606C:
            return int(round(self.velocity))
        if index == 0x6061:
            return self.mode_display
        if index == 0x6060:
            return self.requested_mode
        if index == 0x6064:
            # An encoder's count (float noise of the model aside), wrapped to 32 bits as drives count.
            return (math.floor(self.position + 1e-6) + 2**31) % 2**32 - 2**31
        if index == 0x6077:
            return self.torque
        if index == 0x6071:
            return self.target_torque
        if index == 0x607A:
            return self.target_position_input
        if index == 0x603F:
            return self.fault_code or 0
        if index == 0x6040:
            return self.controlword
        if index == 0x60FF:
            return self.target_velocity
        if index == 0x1001:
            return self.error_register
        return None

    def write_object(self, index: int, subindex: int, value: Any) -> None:
        if index == 0x6040:
            with self._lock:
                now = time.monotonic()
                self.advance(now)
                previous = self.controlword
                self.controlword = value
                if value & NEW_SETPOINT_BIT and not previous & NEW_SETPOINT_BIT:
                    self._setpoint_edge = True  # taken at the next advance, once 0x607A of this RPDO is in
                elif not value & NEW_SETPOINT_BIT:
                    self.setpoint_acknowledged = False
                old_state = self.cia402_state
                new_state = transition(old_state, value, previous, reset_on_level=not self.fault_reset_needs_edge)
                if old_state is Cia402State.FAULT and (self.fault_cause_present or self.sto_open):
                    new_state = old_state  # the cause is still there: a reset does not take
                if self.sto_open and new_state in _POWER_STAGE_ON and old_state not in _POWER_STAGE_ON:
                    sto_refused = True  # switching on with STO open: EPOS4's STO error
                    new_state = old_state
                else:
                    sto_refused = False
                if old_state is Cia402State.FAULT and new_state is not Cia402State.FAULT:
                    self.fault_code = None
                    self.error_register = 0
                    self.following_error = False
                    self.send_emergency(0, 0)  # "error reset or no error"
                self.cia402_state = new_state
                if new_state is Cia402State.OPERATION_ENABLED and old_state is not new_state:
                    self._entered_operation_enabled(now)
                elif old_state is Cia402State.OPERATION_ENABLED and new_state is not old_state:
                    self._left_operation_enabled()
                if self.mode == HOMING_MODE and not self.mode_changing:
                    self._homing_controlword(now, value, previous)
            if sto_refused:
                self.inject_fault(STO_ERROR, register=0x01)
        elif index == 0x60FF:
            self.target_velocity = value
        elif index == 0x607A:
            self.target_position_input = value
        elif index == 0x6071:
            self.target_torque = value
        elif index == 0x6060:
            self._request_mode(value)
        elif index == 0x6098 and value not in SUPPORTED_HOMING_METHODS:
            raise canopen.SdoAbortedError(VALUE_RANGE_ABORT)
        elif index == 0x1016 and subindex == 1:
            node = (value >> 16) & 0x7F
            if self._controller_node_id is not None and self.network is not None:
                try:
                    self.network.unsubscribe(0x700 + self._controller_node_id, self._on_controller_heartbeat)
                except (KeyError, ValueError):
                    pass
            self._controller_timeout_s = (value & 0xFFFF) / 1000.0
            self._controller_node_id = node if self._controller_timeout_s else None
            self._controller_last_heartbeat = None
            self.controller_heartbeat_received.clear()
            if self._controller_node_id is not None:
                self.network.subscribe(0x700 + node, self._on_controller_heartbeat)

    def _on_controller_heartbeat(self, can_id: int, data: bytes, timestamp: float) -> None:
        if self.off_the_bus:
            return
        self._controller_last_heartbeat = time.monotonic()
        self.controller_heartbeat_received.set()

    # -- modes -----------------------------------------------------------------------------------

    def _request_mode(self, number: int) -> None:
        """A write of 0x6060 (SDO or RPDO; the RPDO repeats the same value every SYNC)."""
        with self._lock:
            if number == self.requested_mode:
                return
            if number not in SUPPORTED_MODES:
                raise canopen.SdoAbortedError(VALUE_RANGE_ABORT)
            if self.refuses_mode_change_while_halted and self.controlword & HALT_BIT:
                self.mode_changes_refused += 1
                raise canopen.SdoAbortedError(DEVICE_STATE_ABORT)
            now = time.monotonic()
            self.advance(now)
            self.requested_mode = number
            if self.mode_display_delay_s > 0:
                self._mode_change_due = now + self.mode_display_delay_s
            else:
                self._enter_mode(number, now)

    def _enter_mode(self, number: int, now: float) -> None:
        self._mode_change_due = None
        self.mode = number
        self._homing_leg = None
        self.position_target = None
        self.homing = HomingStatus.COMPLETED if self.homed else HomingStatus.INTERRUPTED
        if self.cia402_state is Cia402State.OPERATION_ENABLED:
            self._entered_operation_enabled(now)

    def _entered_operation_enabled(self, now: float) -> None:
        """The drive became OPERATION ENABLED, or a mode came into force while it was."""
        self._cyclic_since = now
        self.missed_targets = 0
        self._lagging_since = None
        self._demand_from = self._demand_to = self.position  # cyclic position starts where it is
        self._demand_start = now

    def _left_operation_enabled(self) -> None:
        if self.homing is HomingStatus.IN_PROGRESS:
            self.homing = HomingStatus.INTERRUPTED
        self._homing_leg = None

    def _interpolation_period(self) -> float:
        """0x60C2 in seconds; the SYNC interval seen (or 20 ms) while 0x60C2 is 0."""
        value = self._object_value(0x60C2, 0, subindex=1)
        if value:
            return value * 10.0 ** self._object_value(0x60C2, -3, subindex=2)
        return self._sync_interval or 0.02

    def synchronised(self, now: float, received: bool) -> None:
        last, self._last_sync = self._last_sync, now
        if last is not None:
            self._sync_interval = now - last
        if (
            self._mode_change_due is not None
            or self.mode not in CYCLIC_MODES
            or self.cia402_state is not Cia402State.OPERATION_ENABLED
        ):
            return
        if not received:
            self.missed_targets += 1
            if self.missed_targets >= self.missed_targets_limit:
                logger.warning("simulated drive %d: %d SYNCs without a target in %s; faulting",
                               self.node_id, self.missed_targets, describe_mode(self.mode))
                self.inject_fault(self.sync_error_code, register=0x11)
            return
        self.missed_targets = 0
        if self.mode == CYCLIC_POSITION_MODE:
            raw = self.target_position_input
            previous = self._demand_to
            step = (raw - round(previous) + 2**31) % 2**32 - 2**31  # targets wrap as 0x6064 does
            self._demand_to = previous + step
            demand = self._cyclic_demand_at(now, previous)
            # Within half a count of the target it is there (no creeping on a held target).
            self._demand_from = self._demand_to if abs(self._demand_to - demand) < 0.5 else demand
            self._demand_start = now
            self._demand_period = self._interpolation_period()
            # Velocity actual as the drive's filter would show it: the slope it is following.
            self.velocity = (self._demand_to - self._demand_from) / self._demand_period / self._counts_per_unit_second

    def _cyclic_demand(self, now: float) -> float:
        """Cyclic position demand: linear to the target over an interpolation period, then held."""
        return self._cyclic_demand_at(now, self._demand_to)

    def _cyclic_demand_at(self, now: float, target: float) -> float:
        progress = min(max(now - self._demand_start, 0.0) / self._demand_period, 1.0)
        return self._demand_from + (target - self._demand_from) * progress

    # -- homing ----------------------------------------------------------------------------------

    def _homing_controlword(self, now: float, controlword: int, previous: int) -> None:
        enabled = self.cia402_state is Cia402State.OPERATION_ENABLED
        rising = controlword & HOMING_START_BIT and not previous & HOMING_START_BIT
        if rising and enabled and not controlword & HALT_BIT:
            self._start_homing()
        elif self.homing is HomingStatus.IN_PROGRESS and (
            not controlword & HOMING_START_BIT or controlword & HALT_BIT
        ):
            self.homing = HomingStatus.INTERRUPTED  # bit 4 fell or halt: stop on the homing ramp
            self._homing_leg = None

    def _start_homing(self) -> None:
        method = self._object_value(0x6098, 0)
        self.homed = False
        if method in (35, 37):
            self._set_home()
            return
        plan = HOMING_SWITCHES.get(method)
        if plan is None:
            self.homing = HomingStatus.ERROR_STOPPED if self.velocity == 0 else HomingStatus.ERROR_MOVING
            return
        switch, approach, state_before_edge = plan
        self._homing_leg = _HomingLeg(switch, approach, state_before_edge,
                                      searching=self._switch_active(switch) != state_before_edge)
        self.homing = HomingStatus.IN_PROGRESS

    def _set_home(self) -> None:
        offset = self._object_value(0x607C, 0)
        self._position_shift += offset - self.position
        self.position = float(offset)
        self._demand_from = self._demand_to = self.position
        self.velocity = 0.0
        self._homing_leg = None
        self.homed = True
        self.homing = HomingStatus.COMPLETED

    def _switch_active(self, switch: str) -> bool:
        """Whether a switch is active where the drive is (switches sit at power-on positions)."""
        at = self.mechanical_position
        if switch == "negative limit":
            edge = self.negative_limit_position
            return edge is not None and at <= edge
        if switch == "positive limit":
            edge = self.positive_limit_position
            return edge is not None and at >= edge
        edge = self.home_switch_position
        if edge is None:
            return False
        return at >= edge if switch == "positive home" else at <= edge

    def _advance_homing(self, elapsed: float) -> None:
        leg = self._homing_leg
        acceleration = self._object_value(0x609A, 6000)
        if leg is None:
            wanted = 0.0
        else:
            speed = self._object_value(0x6099, 600, subindex=1) if leg.searching else self._object_value(0x6099, 60, subindex=2)
            wanted = (-leg.approach if leg.searching else leg.approach) * speed
        change = max(-acceleration * elapsed, min(acceleration * elapsed, wanted - self.velocity))
        self.velocity += change
        self.position += self.velocity * self._counts_per_unit_second * elapsed
        if leg is None:
            if self.homing is HomingStatus.ERROR_MOVING and self.velocity == 0.0:
                self.homing = HomingStatus.ERROR_STOPPED
            return
        for limit in ("negative limit", "positive limit"):
            if limit != leg.switch and self._switch_active(limit):
                logger.info("simulated drive %d: homing met the %s switch; homing error", self.node_id, limit)
                self._homing_leg = None
                self.homing = HomingStatus.ERROR_MOVING
                return
        active = self._switch_active(leg.switch)
        if leg.searching and active == leg.state_before_edge:
            leg.searching = False  # past the edge: turn and approach it slowly
        elif not leg.searching and active != leg.state_before_edge:
            self._set_home()  # the edge, approached from the side the method says

    # -- model -----------------------------------------------------------------------------------

    def _object_value(self, index: int, fallback: int, subindex: int = 0) -> int:
        try:
            raw = _written_values(self.node)[index][subindex]
        except KeyError:
            raw = None
        try:
            variable = self.node.object_dictionary[index]
            if not isinstance(variable, canopen.objectdictionary.ODVariable):
                variable = variable[subindex]
        except KeyError:
            return fallback
        if raw is not None:
            return variable.decode_raw(raw)
        return fallback if variable.default is None else variable.default

    def _effective_target(self) -> float:
        """The velocity the velocity modes head for (0 unless enabled; halt stops profile velocity)."""
        if self.cia402_state is not Cia402State.OPERATION_ENABLED or self._mode_change_due is not None:
            return 0.0
        if self.mode == PROFILE_VELOCITY_MODE and not self.controlword & HALT_BIT:
            return self.target_velocity + self.follow_offset
        if self.mode == CYCLIC_VELOCITY_MODE:
            return self.target_velocity + self.follow_offset
        return 0.0

    def _effective_torque(self) -> int:
        if (
            self.cia402_state is Cia402State.OPERATION_ENABLED
            and self._mode_change_due is None
            and self.mode in (PROFILE_TORQUE_MODE, CYCLIC_TORQUE_MODE)
            and not (self.mode == PROFILE_TORQUE_MODE and self.controlword & HALT_BIT)
        ):
            return self.target_torque
        return 0

    def _position_goal(self) -> float:
        """Where the position mode is heading: the set-point taken, else where the drive is."""
        return self.position if self.position_target is None else float(self.position_target)

    def _take_setpoint(self) -> None:
        edge, self._setpoint_edge = self._setpoint_edge, False
        if (
            edge
            and self.mode == PROFILE_POSITION_MODE
            and self._mode_change_due is None
            and self.cia402_state is Cia402State.OPERATION_ENABLED
        ):
            self.position_target = self.target_position_input
            self.setpoint_acknowledged = True

    def _advance_position(self, elapsed: float) -> None:
        """A move to the set-point limited by profile velocity, acceleration and deceleration."""
        error = self._position_goal() - self.position
        profile_velocity = self._object_value(0x6081, 3000)
        deceleration = self._object_value(0x6084, 6000)
        per_unit = self._counts_per_unit_second
        if self.controlword & HALT_BIT:
            wanted = 0.0  # halt: stop on the profile deceleration, keep the set-point
        else:
            # From speed v the drive stops in v² / (2 a) velocity-unit seconds of travel.
            stopping_velocity = math.sqrt(2.0 * deceleration * abs(error) / per_unit)
            wanted = math.copysign(min(profile_velocity, stopping_velocity), error)
        speeding_up = abs(wanted) > abs(self.velocity) and wanted * self.velocity >= 0
        limit = self._object_value(0x6083, 6000) if speeding_up else deceleration
        change = max(-limit * elapsed, min(limit * elapsed, wanted - self.velocity))
        self.velocity += change
        self.position += self.velocity * per_unit * elapsed
        if self.controlword & HALT_BIT:
            return
        remaining = self._position_goal() - self.position
        if error == 0 or remaining == 0 or (remaining > 0) != (error > 0):
            self.position = self._position_goal()  # arrived (a 20 ms step would overshoot)
            self.velocity = 0.0

    def _advance_cyclic_position(self, now: float, elapsed: float) -> None:
        """Follow the demand within max motor speed; a lasting lag is a following error."""
        demand = self._cyclic_demand(now)
        per_unit = self._counts_per_unit_second
        largest = self._object_value(0x6080, 6000) * per_unit * elapsed
        step = max(-largest, min(largest, demand - self.position))
        self.position += step
        if abs(step) >= largest * 0.999:  # at max motor speed, behind the demand
            self.velocity = step / per_unit / elapsed
        elif now - self._demand_start >= self._demand_period:
            self.velocity = 0.0  # at the target, waiting for the next one
        else:
            self.velocity = (self._demand_to - self._demand_from) / self._demand_period / per_unit
        if abs(demand - self.position) <= self._object_value(0x6065, 2000):
            self._lagging_since = None
            return
        if self._lagging_since is None:
            self._lagging_since = now
        elif now - self._lagging_since >= self._object_value(0x6066, 10) / 1000.0 and not self.following_error:
            self.following_error = True
            logger.warning("simulated drive %d: following error (demand %.0f, position %.0f); faulting",
                           self.node_id, demand, self.position)
            self.inject_fault(FOLLOWING_ERROR, register=0x21)

    def _advance_velocity(self, elapsed: float, profile: bool) -> None:
        """First-order velocity toward the target; ``profile``: within the profile ramps."""
        enabled = self.cia402_state is Cia402State.OPERATION_ENABLED
        target = self._effective_target()
        quick_stop = self.cia402_state is Cia402State.QUICK_STOP_ACTIVE
        if quick_stop:
            limit = self._object_value(0x6085, 20000)
        elif not profile:
            limit = math.inf  # the host's set-points are the profile
        elif abs(target) > abs(self.velocity) and target * self.velocity >= 0:
            limit = self._object_value(0x6083, 6000)
        else:
            limit = self._object_value(0x6084, 6000)
        if quick_stop:
            rate = -math.copysign(limit, self.velocity)  # a linear ramp, as drives brake
        elif enabled:
            rate = (target - self.velocity) / self.time_constant_s
        else:
            rate = -self.velocity / self.time_constant_s  # power stage off: coasts down
        rate = max(-limit, min(limit, rate))
        step = rate * elapsed
        if abs(step) >= abs(target - self.velocity):
            self.velocity = target
        else:
            self.velocity += step
        self.position += self.velocity * self._counts_per_unit_second * elapsed

    def _advance(self, now: float) -> None:
        last, self._last_update = self._last_update, now
        if last is None:
            return
        if self._mode_change_due is not None and now >= self._mode_change_due:
            self._enter_mode(self.requested_mode, self._mode_change_due)
        elapsed = min(now - last, 0.5)
        if elapsed <= 0 or not self.following:
            return
        if self.silent and self.power_loss_stop == "brake":
            self.velocity = 0.0  # the holding brake holds
            return
        self.torque = self._effective_torque()
        enabled = self.cia402_state is Cia402State.OPERATION_ENABLED
        mode = None if self._mode_change_due is not None else self.mode
        if self.position_target is not None and not enabled:
            self.position_target = None  # out of OPERATION ENABLED the set-point is dropped
        if enabled and mode == PROFILE_POSITION_MODE:
            self._advance_position(elapsed)
        elif enabled and mode in (PROFILE_TORQUE_MODE, CYCLIC_TORQUE_MODE):
            speed = self.torque * self.rpm_per_per_mille
            self.velocity += (speed - self.velocity) * min(1.0, elapsed / self.load_time_constant_s)
            self.position += self.velocity * self._counts_per_unit_second * elapsed
        elif enabled and mode == HOMING_MODE:
            self._advance_homing(elapsed)
        elif enabled and mode == CYCLIC_POSITION_MODE:
            self._advance_cyclic_position(now, elapsed)
        else:  # profile / cyclic velocity, no mode during a change, or the power stage off
            self._advance_velocity(elapsed, profile=mode != CYCLIC_VELOCITY_MODE)
        if self._quick_stop_then_disabled and (
            self.cia402_state is not Cia402State.QUICK_STOP_ACTIVE or self.velocity == 0
        ):
            self._quick_stop_then_disabled = False
            if self.cia402_state is Cia402State.QUICK_STOP_ACTIVE:
                self.cia402_state = Cia402State.SWITCH_ON_DISABLED

    def advance(self, now: float) -> None:
        with self._lock:
            self._take_setpoint()
            self._advance(now)

    def housekeeping(self, now: float) -> None:
        super().housekeeping(now)
        if self.silent:
            return
        with self._lock:
            if (
                self.mode in CYCLIC_MODES
                and self._mode_change_due is None
                and self.cia402_state is Cia402State.OPERATION_ENABLED
            ):
                since = max(self._last_sync or 0.0, self._cyclic_since)
                period = self._interpolation_period()
                if now - since > self.sync_timeout_periods * period:
                    logger.warning("simulated drive %d: no SYNC for %.0f ms in %s; faulting",
                                   self.node_id, (now - since) * 1000, describe_mode(self.mode))
                    self.inject_fault(self.sync_error_code, register=0x11)
        last = self._controller_last_heartbeat
        if (
            last is not None
            and self._controller_timeout_s
            and now - last > self._controller_timeout_s
            and self.cia402_state in (Cia402State.OPERATION_ENABLED, Cia402State.QUICK_STOP_ACTIVE)
        ):
            self._controller_last_heartbeat = None
            self._abort_connection()

    def _abort_connection(self) -> None:
        """The controller's heartbeat (0x1016) timed out: CiA 301's EMCY 0x8130, and what
        0x6007 (abort connection option code) says; negative (manufacturer) values fault."""
        option = self._object_value(0x6007, int(AbortConnectionOption.FAULT))
        logger.warning("simulated drive %d: controller heartbeat lost; 0x6007 = %d", self.node_id, option)
        if option == AbortConnectionOption.FAULT or option < 0:
            self.inject_fault(HEARTBEAT_ERROR, register=0x11)
            return
        self.send_emergency(HEARTBEAT_ERROR, 0x11)
        with self._lock:
            self.advance(time.monotonic())
            if option == AbortConnectionOption.DISABLE_VOLTAGE:
                self.cia402_state = Cia402State.SWITCH_ON_DISABLED
                self._left_operation_enabled()
            elif option == AbortConnectionOption.QUICK_STOP:
                self.cia402_state = Cia402State.QUICK_STOP_ACTIVE
                self._left_operation_enabled()
                self._quick_stop_then_disabled = True


class SimulatedBms(SimulatedNode):
    """A battery pack's BMS: state of charge, voltage, current, temperature on an event TPDO.

    Discharge model: coulomb counting from the load current, open-circuit voltage linear in the
    state of charge between ``empty_cell_v`` and ``full_cell_v`` minus the drop over the internal
    resistance, and a first-order temperature rise from I²R heating.
    """

    kind = "bms"

    def __init__(
        self,
        node_id: int,
        eds_path: str | None = None,
        cells: int = 14,
        capacity_ah: float = 20.0,
        state_of_charge: float = 90.0,
        load_current_a: float = 5.0,
        internal_resistance_ohm: float = 0.05,
        ambient_c: float = 25.0,
        time_scale: float = 1.0,
    ) -> None:
        self.cells = cells
        self.capacity_ah = capacity_ah
        self.initial_state_of_charge = state_of_charge
        self.load_current_a = load_current_a
        self.internal_resistance_ohm = internal_resistance_ohm
        self.ambient_c = ambient_c
        self.time_scale = time_scale  # >1 makes the pack discharge faster than real time
        self.empty_cell_v = 3.0
        self.full_cell_v = 4.15
        #: Fault injection: volts the pack's voltage sags by (a weak cell, a heavy load); it
        #: outlives a reboot of the BMS, as the pack's trouble would.
        self.voltage_sag_v = 0.0
        self.reset_application()
        super().__init__(node_id, eds_path or packaged_eds(BMS_EDS))

    def reset_application(self) -> None:
        self.state_of_charge = self.initial_state_of_charge
        self.temperature_c = self.ambient_c
        self._last_update: float | None = None

    @property
    def voltage(self) -> float:
        fraction = self.state_of_charge / 100.0
        open_circuit = self.cells * (self.empty_cell_v + (self.full_cell_v - self.empty_cell_v) * fraction)
        return open_circuit - self.load_current_a * self.internal_resistance_ohm - self.voltage_sag_v

    def set_state_of_charge(self, percent: float) -> None:
        """Fault injection: the state of charge jumps to ``percent`` (a BMS re-estimating it)."""
        if not 0 <= percent <= 100:
            raise ValueError(f"state of charge must be 0..100 %, got {percent!r}")
        with self._lock:
            self.advance(time.monotonic())
            self.state_of_charge = float(percent)

    def advance(self, now: float) -> None:
        with self._lock:
            last, self._last_update = self._last_update, now
            if last is not None and now > last:
                self._discharge((now - last) * self.time_scale)

    def _discharge(self, elapsed: float) -> None:
        used_ah = self.load_current_a * elapsed / 3600.0
        self.state_of_charge = max(0.0, min(100.0, self.state_of_charge - 100.0 * used_ah / self.capacity_ah))
        heating_c = self.load_current_a**2 * self.internal_resistance_ohm * 0.5  # steady rise
        self.temperature_c += (self.ambient_c + heating_c - self.temperature_c) * min(1.0, elapsed / 600.0)

    def read_object(self, index: int, subindex: int) -> Any:
        if 0x2000 <= index <= 0x2003:
            self.advance(time.monotonic())
        if index == 0x2000:
            return int(round(self.state_of_charge * 10))
        if index == 0x2001:
            return int(round(self.voltage * 100))
        if index == 0x2002:
            return max(-32768, min(32767, int(round(self.load_current_a * 100))))
        if index == 0x2003:
            return int(round(self.temperature_c * 10))
        return None


class Simulation:
    """Simulated nodes on one bus, with the housekeeping thread that times them."""

    def __init__(self, bus: can.BusABC | None = None, **bus_arguments: Any) -> None:
        """Give an open ``bus`` or the arguments of ``can.Bus`` (interface=..., channel=...)."""
        self.network = canopen.Network(bus)
        self._bus_arguments = bus_arguments
        self.nodes: list[SimulatedNode] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> Simulation:
        """Connect and start housekeeping (nodes added later are powered on when added)."""
        self.network.connect(**self._bus_arguments)
        self._thread = threading.Thread(target=self._run, name="canopen-sim", daemon=True)
        self._thread.start()
        return self

    def add(self, node: SimulatedNode, power_on: bool = True) -> SimulatedNode:
        """Put ``node`` on the bus; ``power_on=False`` leaves it unbooted (never answers)."""
        node.attach(self.network)
        self.nodes.append(node)
        if power_on:
            node.power_on()
        else:
            node.go_silent()
        return node

    def _run(self) -> None:
        while not self._stop.wait(0.01):
            now = time.monotonic()
            for node in list(self.nodes):
                try:
                    node.housekeeping(now)
                except Exception:  # noqa: BLE001 - keep the other nodes running
                    logger.exception("simulated node %d housekeeping", node.node_id)

    def stop(self) -> None:
        """Stop every node and release the bus; idempotent."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(1.0)
            self._thread = None
        for node in self.nodes:
            node.detach()
        self.nodes.clear()
        if self.network.bus is not None:
            self.network.disconnect()

    def __enter__(self) -> Simulation:
        return self.start()

    def __exit__(self, *exc_info: object) -> None:
        self.stop()


def _node_id(text: str) -> int:
    try:
        value = int(text, 0)
    except ValueError:
        raise argparse.ArgumentTypeError(f"node id must be a number 1..127, got {text!r}") from None
    if not 1 <= value <= 127:
        raise argparse.ArgumentTypeError(f"node id must be 1..127, got {value}")
    return value


DEFAULT_PROG = "python -m drivers.canopen.sim"
COMMANDS_HELP = """\
fault injection: while it runs, one command a line on standard input (answered "ok ..." or
"error ..." on standard output):
  fault NODE [CODE]       the drive goes to FAULT and sends EMCY CODE (default 0x2310, overcurrent)
  heartbeat NODE off|on   stop or resume the node's heartbeat (all else keeps working)
  silent NODE on|off      the node's power goes (answers nothing) or comes back (boots afresh)
  emcy NODE CODE [REG]    the node sends an EMCY (CODE, error register REG, default 0x01) and
                          goes on as it was (a warning)
  nmt NODE preop|stopped  the node leaves OPERATIONAL on its own (as CANopenNode does when its
                          error register is set)
  stuck NODE              the drive keeps its present speed whatever the target (a stuck axle)
  offset NODE VALUE       the drive settles at target + VALUE (in its velocity units)
  follow NODE             the drive follows its target exactly again

buses: any python-can interface, e.g.
  --interface socketcan --channel vcan0                   (the default: a vcan or a CAN adapter)
  --interface udp_multicast --channel 239.74.163.2 --bus-option port=43113
  --interface virtual --channel NAME                      (only within one process: for tests)

The drives are CiA 402 (profile velocity, position, torque, homing, cyclic synchronous position,
velocity, torque; the state machine, EMCY, a first-order speed response); the BMS sends state of charge, voltage, current and temperature on an event TPDO.
Each node boots with a boot-up message into PRE-OPERATIONAL; its heartbeat starts when a master
writes 0x1017. --eds gives the drives a third-party EDS (PDO COB-IDs written for another node id
are re-based on each drive's own). It prints "ready drive:N ... bms:N" once the nodes are on the
bus and runs until SIGTERM or SIGINT.
"""


def build_parser(prog: str | None = None) -> argparse.ArgumentParser:
    """The simulator's command line; ``prog`` is the name it is called by."""
    parser = ArgumentParser(
        prog=prog or DEFAULT_PROG,
        description="Simulated CANopen nodes on a CAN bus: CiA 402 drives and battery BMSs, with\n"
                    "fault injection, for a controller to drive as it would drive real ones.",
        epilog=COMMANDS_HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    bus = parser.add_argument_group("bus")
    defaults = CanBusSettings()
    bus.add_argument("--interface", default=defaults.interface,
                     help=f"python-can interface (default: {defaults.interface})")
    bus.add_argument("--channel", default=defaults.channel, help=f"python-can channel (default: {defaults.channel})")
    bus.add_argument("--bitrate", type=number_in(1, 10_000_000, integer=True, what="a bit rate"), default=None,
                     help="bit rate in bit/s, where the interface takes one")
    bus.add_argument("--bus-option", action="append", default=[], metavar="KEY=VALUE",
                     help="a further keyword argument of the interface, e.g. port=43113 (repeatable)")
    nodes = parser.add_argument_group("nodes")
    nodes.add_argument("--drive", type=_node_id, action="append", default=[], metavar="NODE_ID",
                       help="a simulated CiA 402 drive at this node id (repeatable)")
    nodes.add_argument("--eds", default=None, metavar="PATH",
                       help="EDS file of the drives (default: the packaged CiA 402 velocity drive)")
    nodes.add_argument("--bms", type=_node_id, action="append", default=[], metavar="NODE_ID",
                       help="a simulated BMS at this node id (repeatable)")
    nodes.add_argument("--bms-state-of-charge", type=number_in(0, 100, what="a percentage"), default=90.0,
                       metavar="PERCENT",
                       help="the BMS's state of charge at power-on (default: 90)")
    nodes.add_argument("--bms-time-scale", type=number_in(0, 1e6, above_low=True, what="a factor"), default=1.0,
                       metavar="FACTOR",
                       help="how much faster than real time the pack discharges (default: 1)")
    parser.add_argument("--log-level", default="WARNING", choices=["DEBUG", "INFO", "WARNING", "ERROR"],
                        type=str.upper, help="what the simulator logs to standard error (default: WARNING)")
    return parser


def apply_command(line: str, simulation: Simulation) -> str:
    """Carry out one fault-injection command (see ``--help``); the answer line to print."""
    words = line.split()
    if not words:
        return ""
    verb, arguments = words[0], words[1:]
    nodes = {node.node_id: node for node in simulation.nodes}
    try:
        node = nodes.get(_node_id(arguments[0]))
        if node is None:
            return f"error no simulated node {arguments[0]} (nodes: {', '.join(map(str, sorted(nodes)))})"
        drive = node if isinstance(node, SimulatedCia402Drive) else None
        if verb == "heartbeat" and arguments[1] in ("on", "off"):
            node.stop_heartbeat() if arguments[1] == "off" else node.resume_heartbeat()
        elif verb == "silent" and arguments[1] in ("on", "off"):
            node.go_silent() if arguments[1] == "on" else node.resume(reboot=True)
        elif verb == "emcy":
            node.send_emergency(int(command_number(arguments[1], 0, 0xFFFF, "an EMCY code", integer=True)),
                                int(command_number(arguments[2], 0, 0xFF, "an error register", integer=True))
                                if len(arguments) > 2 else 0x01)
        elif verb == "nmt" and arguments[1] in ("preop", "stopped"):
            node.leave_operational("PRE-OPERATIONAL" if arguments[1] == "preop" else "STOPPED")
        elif verb in ("fault", "stuck", "offset", "follow") and drive is None:
            return f"error node {node.node_id} is a {node.kind}, not a drive: {line!r}"
        elif verb == "fault":
            drive.inject_fault(int(command_number(arguments[1], 1, 0xFFFF, "an EMCY code", integer=True))
                               if len(arguments) > 1 else 0x2310)
        elif verb == "stuck":
            drive.stop_following()
        elif verb == "offset":
            drive.follow_with_offset(command_number(arguments[1], -1e7, 1e7, "an offset"))
        elif verb == "follow":
            drive.follow()
        else:
            return f"error unknown command {line!r} (see --help)"
    except (IndexError, ValueError, argparse.ArgumentTypeError) as error:
        detail = f": {error}" if str(error) and not isinstance(error, IndexError) else ""
        return f"error bad arguments in {line.strip()!r}{detail} (see --help)"
    return f"ok {line.strip()}"


def main(argv: Sequence[str] | None = None, prog: str | None = None) -> int:
    """Run simulated nodes on a bus until SIGTERM / SIGINT; prints ``ready ...`` when up.

    ``prog`` is the name the user called it by (``ladder sim canopen`` from the CLI).
    """
    parser = build_parser(prog)
    arguments = parser.parse_args(argv)
    if not arguments.drive and not arguments.bms:
        parser.error("give at least one --drive or --bms")
    duplicates = sorted({n for n in arguments.drive + arguments.bms if (arguments.drive + arguments.bms).count(n) > 1})
    if duplicates:
        parser.error(f"node id {duplicates[0]} is given twice")
    if arguments.eds is not None:
        if not os.path.isfile(arguments.eds):
            parser.error(f"--eds {arguments.eds}: no such file")
        try:
            canopen.import_od(arguments.eds)
        except Exception as error:  # noqa: BLE001 - whatever the EDS parser makes of a wrong file
            parser.error(f"--eds {arguments.eds}: not an EDS file the simulator can read: "
                         f"{type(error).__name__}: {str(error)[:200]}")
    logging.basicConfig(level=arguments.log_level, format="%(asctime)s %(name)s %(message)s")
    stop = threading.Event()
    for signal_number in (signal.SIGTERM, signal.SIGINT):
        signal.signal(signal_number, lambda *_: stop.set())
    options: dict[str, Any] = {}
    for option in arguments.bus_option:
        key, separator, value = option.partition("=")
        if not separator:
            parser.error(f"--bus-option {option!r}: expected KEY=VALUE")
        options[key] = int(value) if value.isdigit() else value
    settings = CanBusSettings(interface=arguments.interface, channel=arguments.channel,
                              bitrate=arguments.bitrate, options=options)
    try:
        simulation = Simulation(open_can_bus(settings)).start()
    except DriverError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    try:
        for node_id in arguments.drive:
            simulation.add(SimulatedCia402Drive(node_id, arguments.eds))
        for node_id in arguments.bms:
            simulation.add(SimulatedBms(node_id, state_of_charge=arguments.bms_state_of_charge,
                                        time_scale=arguments.bms_time_scale))
        names = " ".join([f"drive:{n}" for n in arguments.drive] + [f"bms:{n}" for n in arguments.bms])
        print(f"ready {names}", flush=True)

        threading.Thread(target=serve_commands, args=(sys.stdin, lambda line: apply_command(line, simulation),
                                                      sys.stdout), name="canopen-sim-commands", daemon=True).start()
        stop.wait()
    finally:
        simulation.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
