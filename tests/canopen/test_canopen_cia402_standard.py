"""The CiA 402 power drive state machine as the standard's tables write it, against both sides.

The tables here are written out from CiA 402 part 2 (IEC 61800-7-201), not imported from
``drivers.canopen.cia402``: the simulated drive (through real SDO writes and real RPDOs) and the
driver's own decoding (``decode_statusword``, ``next_controlword``) are each checked against them.
"""

from __future__ import annotations

import random
import struct
from collections.abc import Iterator

import can
import canopen
import pytest

from drivers.base import WantedState
from drivers.canopen.cia402 import Cia402State, decode_statusword, next_controlword
from drivers.canopen.settings import DRIVE_EDS, packaged_eds
from drivers.canopen.sim import SimulatedCia402Drive
from tests.support import time_factor

from .wire import Wire

NODE = 6
ANSWER_S = 1.0 * time_factor()

NOT_READY = "NOT READY TO SWITCH ON"
SWITCH_ON_DISABLED = "SWITCH ON DISABLED"
READY = "READY TO SWITCH ON"
SWITCHED_ON = "SWITCHED ON"
OPERATION_ENABLED = "OPERATION ENABLED"
QUICK_STOP_ACTIVE = "QUICK STOP ACTIVE"
FAULT_REACTION_ACTIVE = "FAULT REACTION ACTIVE"
FAULT = "FAULT"

# Statusword (0x6041) per state: bit 0 ready to switch on, 1 switched on, 2 operation enabled,
# 3 fault, 4 voltage enabled, 5 quick stop, 6 switch on disabled; the other bits are free.
STATUSWORD: dict[str, tuple[int, int]] = {  # state: (mask, value), "xxxx xxxx x0xx 0000" etc.
    NOT_READY:             (0b0100_1111, 0b0000_0000),
    SWITCH_ON_DISABLED:    (0b0100_1111, 0b0100_0000),
    READY:                 (0b0110_1111, 0b0010_0001),
    SWITCHED_ON:           (0b0110_1111, 0b0010_0011),
    OPERATION_ENABLED:     (0b0110_1111, 0b0010_0111),
    QUICK_STOP_ACTIVE:     (0b0110_1111, 0b0000_0111),
    FAULT_REACTION_ACTIVE: (0b0100_1111, 0b0000_1111),
    FAULT:                 (0b0100_1111, 0b0000_1000),
}

# Controlword (0x6040) command coding over bits 7 (fault reset), 3 (enable operation), 2 (quick
# stop), 1 (enable voltage), 0 (switch on); "x" is "irrelevant". Fault reset is a 0 -> 1 edge of
# bit 7 with the other bits irrelevant.
COMMANDS: dict[str, str] = {
    "shutdown":                     "0x110",
    "switch on":                    "00111",
    "switch on + enable operation": "01111",
    "disable voltage":              "0xx0x",
    "quick stop":                   "0x01x",
    "disable operation":            "00111",
    "enable operation":             "01111",
}
COMMAND_BITS = (7, 3, 2, 1, 0)

# The transitions a controlword command makes: (number, from, command, to). 0, 1, 13 and 14 are
# automatic (power-up, and a fault). 16 is optional in the standard (quick stop option codes
# 5..8); the simulated drive claims it.
TRANSITIONS: list[tuple[str, str, str, str]] = [
    ("2", SWITCH_ON_DISABLED, "shutdown", READY),
    ("3", READY, "switch on", SWITCHED_ON),
    ("3+4", READY, "switch on + enable operation", OPERATION_ENABLED),
    ("4", SWITCHED_ON, "enable operation", OPERATION_ENABLED),
    ("5", OPERATION_ENABLED, "disable operation", SWITCHED_ON),
    ("6", SWITCHED_ON, "shutdown", READY),
    ("7", READY, "disable voltage", SWITCH_ON_DISABLED),
    ("7", READY, "quick stop", SWITCH_ON_DISABLED),
    ("8", OPERATION_ENABLED, "shutdown", READY),
    ("9", OPERATION_ENABLED, "disable voltage", SWITCH_ON_DISABLED),
    ("10", SWITCHED_ON, "disable voltage", SWITCH_ON_DISABLED),
    ("10", SWITCHED_ON, "quick stop", SWITCH_ON_DISABLED),
    ("11", OPERATION_ENABLED, "quick stop", QUICK_STOP_ACTIVE),
    ("12", QUICK_STOP_ACTIVE, "disable voltage", SWITCH_ON_DISABLED),
    ("15", FAULT, "fault reset", SWITCH_ON_DISABLED),
    ("16", QUICK_STOP_ACTIVE, "enable operation", OPERATION_ENABLED),
]
# How a test brings a drive from SWITCH ON DISABLED to each state, with plain commands.
PATH_FROM_SWITCH_ON_DISABLED: dict[str, list[int]] = {
    SWITCH_ON_DISABLED: [],
    READY: [0x06],
    SWITCHED_ON: [0x06, 0x07],
    OPERATION_ENABLED: [0x06, 0x07, 0x0F],
    QUICK_STOP_ACTIVE: [0x06, 0x07, 0x0F, 0x02],
}
CONTROLLABLE_STATES = [SWITCH_ON_DISABLED, READY, SWITCHED_ON, OPERATION_ENABLED, QUICK_STOP_ACTIVE, FAULT]
CIA402_STATE = {
    NOT_READY: Cia402State.NOT_READY_TO_SWITCH_ON,
    SWITCH_ON_DISABLED: Cia402State.SWITCH_ON_DISABLED,
    READY: Cia402State.READY_TO_SWITCH_ON,
    SWITCHED_ON: Cia402State.SWITCHED_ON,
    OPERATION_ENABLED: Cia402State.OPERATION_ENABLED,
    QUICK_STOP_ACTIVE: Cia402State.QUICK_STOP_ACTIVE,
    FAULT_REACTION_ACTIVE: Cia402State.FAULT_REACTION_ACTIVE,
    FAULT: Cia402State.FAULT,
}
NAME_OF_STATE = {state: name for name, state in CIA402_STATE.items()}


def command_matches(controlword: int, pattern: str) -> bool:
    return all(
        symbol == "x" or (controlword >> bit) & 1 == int(symbol)
        for bit, symbol in zip(COMMAND_BITS, pattern)
    )


def standard_next(state: str, controlword: int, previous: int) -> tuple[str, str | None]:
    """Where the standard's tables take ``state`` on ``controlword``: (state, transition number)."""
    if controlword & 0x80 and not previous & 0x80:
        commands = ["fault reset"]
    else:
        commands = [name for name, pattern in COMMANDS.items() if command_matches(controlword, pattern)]
    for number, source, command, target in TRANSITIONS:
        if source == state and command in commands:
            return target, number
    return state, None


def state_of(statusword: int) -> str:
    """The state the standard's statusword table gives (exactly one must match)."""
    matching = [name for name, (mask, value) in STATUSWORD.items() if statusword & mask == value]
    assert len(matching) == 1, f"statusword 0x{statusword:04X} matches {matching}"
    return matching[0]


# Every controlword whose bit 7 is low, over the bits commands look at (the fault reset edge is
# its own case), and the states from which each is applied.
LOW_CONTROLWORDS = list(range(16))
CASES = [
    (state, controlword)
    for state in CONTROLLABLE_STATES
    for controlword in LOW_CONTROLWORDS + ([0x80, 0x86, 0x8F] if state == FAULT else [])
]


def case_id(case: tuple[str, int]) -> str:
    return f"{case[0].lower().replace(' ', '_')}-0x{case[1]:02X}"


# -- the tables themselves: they do not contradict each other -----------------------------------


def test_the_written_tables_are_consistent():
    for state, (mask, value) in STATUSWORD.items():
        assert value & ~mask == 0
        assert state_of(value) == state
    for number, source, command, target in TRANSITIONS:
        assert source in STATUSWORD and target in STATUSWORD and (command in COMMANDS or command == "fault reset")
    # From each state, a low controlword leads to one place at most.
    for state in CONTROLLABLE_STATES:
        for controlword in LOW_CONTROLWORDS:
            targets = {t for _, s, c, t in TRANSITIONS if s == state and c in COMMANDS and command_matches(controlword, COMMANDS[c])}
            assert len(targets) <= 1, (state, controlword, targets)


# -- the simulated drive --------------------------------------------------------------------------


class DriveUnderTest:
    """The simulated drive reached over the bus: commands by SDO download or by RPDO1."""

    def __init__(self, simulation, channel: str, path: str) -> None:
        self.sim: SimulatedCia402Drive = simulation.add(SimulatedCia402Drive(NODE))
        self.path = path
        self.network = canopen.Network()
        self.network.connect(interface="virtual", channel=channel)
        self.master = self.network.add_node(NODE, packaged_eds(DRIVE_EDS))
        self.master.sdo.RESPONSE_TIMEOUT = ANSWER_S
        self.wire = Wire(can.Bus(interface="virtual", channel=channel))
        self.previous = 0
        if path == "rpdo":
            self.network.nmt.send_command(0x01)  # all nodes OPERATIONAL: RPDO1 is taken at once

    def close(self) -> None:
        self.wire.close()
        self.network.disconnect()

    def command(self, controlword: int) -> None:
        if self.path == "sdo":
            self.master.sdo.download(0x6040, 0, struct.pack("<H", controlword))
        else:
            self.wire.send(0x200 + NODE, struct.pack("<Hi", controlword, 0))
        self.previous = controlword

    def statusword(self) -> int:
        if self.path == "sdo":
            return struct.unpack("<H", self.master.sdo.upload(0x6041, 0))[0]
        mark = self.wire.mark()
        self.wire.sync()  # TPDO1 (statusword, velocity actual) answers the SYNC
        tpdo = self.wire.wait_for(lambda m: m.arbitration_id == 0x180 + NODE, ANSWER_S, mark)
        assert tpdo is not None, "no TPDO1 after SYNC"
        return struct.unpack_from("<H", tpdo.data)[0]

    def state(self) -> str:
        return state_of(self.statusword())

    def bring_to(self, state: str) -> None:
        """From wherever the drive is to ``state``, by the table's own commands."""
        if self.state() == FAULT:
            self.command(0x00)
            self.command(0x80)  # fault reset edge (15)
        self.command(0x00)  # disable voltage: SWITCH ON DISABLED from any other state (7, 9, 10, 12)
        if state == FAULT:
            assert self.state() == SWITCH_ON_DISABLED  # a round trip: the commands above are in
            self.sim.inject_fault(0x2310)  # transitions 13 and 14
        else:
            for controlword in PATH_FROM_SWITCH_ON_DISABLED[state]:
                self.command(controlword)
        assert self.state() == state, f"could not bring the drive to {state}"


@pytest.fixture(params=["sdo", "rpdo"])
def drive_under_test(request, simulation, channel) -> Iterator[DriveUnderTest]:
    drive = DriveUnderTest(simulation, channel, request.param)
    yield drive
    drive.close()


def test_power_on_passes_0_and_1_to_switch_on_disabled_and_a_fault_passes_13_and_14(drive_under_test):
    drive = drive_under_test
    assert drive.state() == SWITCH_ON_DISABLED  # 0 (start) and 1 are automatic
    drive.bring_to(OPERATION_ENABLED)
    drive.sim.inject_fault(0x4310)
    assert drive.state() == FAULT  # 13 then 14 (fault reaction) are automatic


def test_the_simulated_drive_makes_every_transition_of_the_table_and_no_other(drive_under_test):
    drive = drive_under_test
    wrong = []
    made: set[str] = set()
    for state, controlword in CASES:
        drive.bring_to(state)
        previous = 0x00 if controlword & 0x80 else drive.previous
        if controlword & 0x80:
            drive.command(0x00)  # bit 7 low first, so the command is an edge
        expected, number = standard_next(state, controlword, previous)
        drive.command(controlword)
        shown = drive.state()
        if shown != expected:
            wrong.append(f"{state} + 0x{controlword:02X}: shows {shown}, the table says {expected}"
                         + (f" (transition {number})" if number else " (no transition)"))
        elif number:
            made.add(number)
    print(f"{drive.path}: {len(CASES)} cases, transitions made: {sorted(made, key=lambda n: int(n.split('+')[0]))}; "
          f"{len(wrong)} wrong" + "".join(f"\n  {line}" for line in wrong))
    assert wrong == []
    assert made == {number for number, *_ in TRANSITIONS}


# -- the driver's decoding ------------------------------------------------------------------------


def test_decode_statusword_agrees_with_the_table_whatever_the_free_bits():
    generator = random.Random(402)
    for state, (mask, value) in STATUSWORD.items():
        for _ in range(200):
            statusword = (generator.getrandbits(16) & ~mask) | value
            assert decode_statusword(statusword) is CIA402_STATE[state], f"0x{statusword:04X}"
    for statusword in range(0x80):  # the state bits only: undefined patterns decode to None
        matching = [name for name, (mask, value) in STATUSWORD.items() if statusword & mask == value]
        decoded = decode_statusword(statusword)
        assert (NAME_OF_STATE[decoded] if decoded else None) == (matching[0] if matching else None), hex(statusword)


def _follow(state: str, wanted: WantedState, reset_fault: bool, steps: int = 6) -> list[tuple[str, int, str | None]]:
    """The path ``next_controlword`` takes from ``state``, each step judged by the table."""
    path = []
    previous = 0
    for _ in range(steps):
        controlword = next_controlword(CIA402_STATE[state], wanted, reset_fault, previous)
        state, number = standard_next(state, controlword, previous)
        path.append((state, controlword, number))
        previous = controlword
    return path


GOALS: dict[WantedState, tuple[set[str], set[str]]] = {
    # wanted: (where the path must end, states it must never pass through)
    WantedState.ENABLED: ({OPERATION_ENABLED}, set()),
    WantedState.DISABLED: ({READY, SWITCH_ON_DISABLED}, {OPERATION_ENABLED}),
    WantedState.QUICK_STOP: ({QUICK_STOP_ACTIVE, SWITCH_ON_DISABLED}, {OPERATION_ENABLED}),
}


@pytest.mark.parametrize("wanted", list(GOALS), ids=lambda w: w.name)
@pytest.mark.parametrize("start", CONTROLLABLE_STATES)
def test_next_controlword_moves_by_the_tables_transitions_to_what_is_wanted(start, wanted):
    ends, never = GOALS[wanted]
    path = _follow(start, wanted, reset_fault=True)
    shown = " -> ".join(f"0x{cw:02X}:{number or '-'}:{state}" for state, cw, number in path)
    assert path[-1][0] in ends, f"from {start}: {shown}"
    assert path[-1][0] == path[-2][0], f"from {start} it does not settle: {shown}"
    assert not never & {state for state, _, _ in path}, f"from {start}: {shown}"
    if start == FAULT and wanted is not WantedState.ENABLED:
        assert path[0][2] == "15"  # a reset asked for is an edge the table accepts


def test_without_a_reset_asked_for_a_fault_stays_a_fault():
    path = _follow(FAULT, WantedState.ENABLED, reset_fault=False)
    assert {state for state, _, _ in path} == {FAULT}
    assert all(not controlword & 0x80 for _, controlword, _ in path)


def test_enable_reaches_operation_enabled_in_three_transitions_from_switch_on_disabled():
    path = _follow(SWITCH_ON_DISABLED, WantedState.ENABLED, reset_fault=False, steps=3)
    assert [number for _, _, number in path] in (["2", "3", "4"], ["2", "3+4", None])
    assert path[-1][0] == OPERATION_ENABLED
