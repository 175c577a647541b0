"""The simulated drive against CiA 301 as written out here: NMT services per state, PDO rules.

The test speaks raw frames on a python-can ``virtual`` bus (no CANopen master in between), so
what is judged is what a real master would see on the wire. The simulator is the device under
test; the tables below are the oracle.
"""

from __future__ import annotations

import logging
import re
import statistics
import struct
import time
from pathlib import Path

import can
import pytest

from drivers.canopen.sim import SimulatedBms, SimulatedCia402Drive
from tests.support import time_factor

from .conftest import THIRD_PARTY_EDS
from .wire import Wire, from_node

NODE = 5
FACTOR = time_factor()
ANSWER_S = 1.0 * FACTOR  # a service that is served answers well within this (0.1 ms typical)
SILENCE_S = 0.3 * FACTOR  # a service that is not served stays silent at least this long
HEARTBEAT_MS = 50

# CiA 301 (NMT state machine, "NMT states and communication objects"): the services a node
# serves in each NMT state. "error control" is the heartbeat (or node guarding) producer.
NMT_SERVICES: dict[str, set[str]] = {
    "INITIALISING": {"boot-up"},
    "PRE-OPERATIONAL": {"SDO", "SYNC", "TIME", "EMCY", "NMT", "error control"},
    "OPERATIONAL": {"PDO", "SDO", "SYNC", "TIME", "EMCY", "NMT", "error control"},
    "STOPPED": {"NMT", "error control"},
}
# CiA 301 NMT command specifiers (byte 0 of COB-ID 0x000; byte 1 is the node id, 0 for all).
NMT_COMMAND = {"OPERATIONAL": 0x01, "STOPPED": 0x02, "PRE-OPERATIONAL": 0x80}
NMT_RESET_NODE = 0x81
NMT_RESET_COMMUNICATION = 0x82
# CiA 301 heartbeat state byte (COB-ID 0x700 + node id, DLC 1); 0x00 is the boot-up message.
HEARTBEAT_STATE = {"STOPPED": 0x04, "OPERATIONAL": 0x05, "PRE-OPERATIONAL": 0x7F}
BOOTUP = b"\x00"
# CiA 301 predefined connection set: function code bases (COB-ID = base + node id).
EMCY_BASE = 0x080
TPDO_BASES = (0x180, 0x280, 0x380, 0x480)
RPDO_BASES = (0x200, 0x300, 0x400, 0x500)
SDO_SERVER_BASE = 0x580  # node to client
HEARTBEAT_BASE = 0x700
STATES_AFTER_BOOT = ["PRE-OPERATIONAL", "OPERATIONAL", "STOPPED"]

# CiA 402 statusword (mask, value) of the states these tests reach (see test_canopen_cia402_standard).
SWITCH_ON_DISABLED = (0x004F, 0x0040)
READY_TO_SWITCH_ON = (0x006F, 0x0021)


@pytest.fixture
def wire(channel: str):
    wire = Wire(can.Bus(interface="virtual", channel=channel))
    yield wire
    wire.close()


def node_frames(wire: Wire, since: int, node_id: int = NODE) -> list[can.Message]:
    """Frames the node sent (any COB-ID whose node part is ``node_id``, except NMT and SYNC)."""
    return [m for m in wire.since(since) if m.arbitration_id & 0x7F == node_id and m.arbitration_id > 0x80]


def sdo_read(wire: Wire, index: int, subindex: int = 0, node_id: int = NODE, signed: bool = False) -> int:
    """An expedited SDO upload through raw frames; fails the test on silence or an abort."""
    mark = wire.mark()
    wire.sdo_upload_request(node_id, index, subindex)
    answer = wire.wait_for(
        lambda m: m.arbitration_id == SDO_SERVER_BASE + node_id and bytes(m.data[1:4]) == struct.pack("<HB", index, subindex),
        ANSWER_S, mark,
    )
    assert answer is not None, f"no SDO answer for 0x{index:04X}:{subindex:02X}"
    command = answer.data[0]
    assert command & 0xE0 == 0x40 and command & 0x02, f"not an expedited upload answer: {bytes(answer.data).hex()}"
    size = 4 - ((command >> 2) & 0x03) if command & 0x01 else 4
    return int.from_bytes(answer.data[4 : 4 + size], "little", signed=signed)


def sdo_write(wire: Wire, index: int, subindex: int, data: bytes, node_id: int = NODE) -> None:
    mark = wire.mark()
    wire.sdo_download(node_id, index, subindex, data)
    answer = wire.wait_for(from_node(SDO_SERVER_BASE + node_id), ANSWER_S, mark)
    assert answer is not None and answer.data[0] == 0x60, f"SDO download 0x{index:04X} refused: {answer}"


def enter(wire: Wire, state: str, node_id: int = NODE) -> None:
    """Send the NMT command for ``state`` and wait for a heartbeat that shows it."""
    mark = wire.mark()
    wire.nmt(NMT_COMMAND[state], node_id)
    seen = wire.wait_for(
        lambda m: m.arbitration_id == HEARTBEAT_BASE + node_id and bytes(m.data) == bytes([HEARTBEAT_STATE[state]]),
        ANSWER_S, mark,
    )
    assert seen is not None, f"no heartbeat showing {state} after NMT 0x{NMT_COMMAND[state]:02X}"


@pytest.fixture
def drive(simulation, wire) -> SimulatedCia402Drive:
    """The simulated drive, booted, in PRE-OPERATIONAL, producing heartbeats every 50 ms."""
    drive = simulation.add(SimulatedCia402Drive(NODE))
    assert wire.wait_for(from_node(HEARTBEAT_BASE + NODE), ANSWER_S, 0) is not None, "no boot-up"
    sdo_write(wire, 0x1017, 0, struct.pack("<H", HEARTBEAT_MS))
    return drive


# -- NMT services per state ---------------------------------------------------------------------


@pytest.mark.parametrize("state", STATES_AFTER_BOOT)
def test_sdo_is_answered_only_in_the_states_that_serve_it(drive, wire, state):
    enter(wire, state)
    mark = wire.mark()
    wire.sdo_upload_request(NODE, 0x6041)
    served = "SDO" in NMT_SERVICES[state]
    answer = wire.wait_for(from_node(SDO_SERVER_BASE + NODE), ANSWER_S if served else SILENCE_S, mark)
    print(f"SDO upload in {state}: {'answered' if answer else 'silence'} "
          f"(CiA 301: {'an answer' if served else 'silence'})")
    if served:
        assert answer is not None and answer.data[0] == 0x4B and bytes(answer.data[1:4]) == b"\x41\x60\x00"
    else:
        assert answer is None, f"the node answered an SDO in {state}: {answer}"


@pytest.mark.parametrize("state", STATES_AFTER_BOOT)
def test_sync_brings_the_tpdo_only_where_pdos_are_served(drive, wire, state):
    enter(wire, state)
    mark = wire.mark()
    wire.sync()
    served = "PDO" in NMT_SERVICES[state]
    tpdo_ids = {base + NODE for base in TPDO_BASES}
    tpdo = wire.wait_for(lambda m: m.arbitration_id in tpdo_ids, ANSWER_S if served else SILENCE_S, mark)
    print(f"SYNC in {state}: {'a TPDO' if tpdo else 'no TPDO'} (CiA 301: {'a TPDO' if served else 'none'})")
    if served:
        assert tpdo is not None and tpdo.arbitration_id == TPDO_BASES[0] + NODE
        statusword = struct.unpack_from("<H", tpdo.data)[0]
        assert statusword & SWITCH_ON_DISABLED[0] == SWITCH_ON_DISABLED[1]
    else:
        assert tpdo is None, f"the node sent a TPDO in {state}: {tpdo}"


@pytest.mark.parametrize("state", STATES_AFTER_BOOT)
def test_an_rpdo_is_taken_only_where_pdos_are_served(drive, wire, state):
    enter(wire, state)
    # RPDO1 of the packaged EDS: controlword 0x6040 (u16), target velocity 0x60FF (i32), event
    # driven (type 255), so a node that takes it acts on it at once.
    wire.send(RPDO_BASES[0] + NODE, struct.pack("<Hi", 0x0006, 321))  # "shutdown", 321
    if state != "PRE-OPERATIONAL":
        enter(wire, "PRE-OPERATIONAL")  # to look with SDO (frames are handled in order)
    statusword = sdo_read(wire, 0x6041)
    target = sdo_read(wire, 0x60FF, signed=True)
    taken = "PDO" in NMT_SERVICES[state]
    print(f"RPDO in {state}: target {target}, statusword 0x{statusword:04X} "
          f"(CiA 301: {'taken' if taken else 'ignored'})")
    if taken:
        assert target == 321 and statusword & READY_TO_SWITCH_ON[0] == READY_TO_SWITCH_ON[1]
    else:
        assert target == 0 and statusword & SWITCH_ON_DISABLED[0] == SWITCH_ON_DISABLED[1]


@pytest.mark.parametrize("state", STATES_AFTER_BOOT)
def test_emcy_goes_out_only_in_the_states_that_serve_it(drive, wire, state):
    enter(wire, state)
    mark = wire.mark()
    drive.inject_fault(0x2310)
    served = "EMCY" in NMT_SERVICES[state]
    emcy = wire.wait_for(from_node(EMCY_BASE + NODE), ANSWER_S if served else SILENCE_S, mark)
    print(f"EMCY on a fault in {state}: {'sent' if emcy else 'none'} (CiA 301: {'sent' if served else 'none'})")
    if served:
        assert emcy is not None and len(emcy.data) == 8
        assert struct.unpack_from("<H", emcy.data)[0] == 0x2310
    else:
        assert emcy is None, f"the node sent an EMCY in {state}: {emcy}"
        # As CANopenNode does: the error is kept and signalled once the node may speak again.
        mark = wire.mark()
        enter(wire, "PRE-OPERATIONAL")
        emcy = wire.wait_for(from_node(EMCY_BASE + NODE), ANSWER_S, mark)
        assert emcy is not None and struct.unpack_from("<H", emcy.data)[0] == 0x2310


def test_heartbeat_and_nmt_are_served_in_every_state(drive, wire):
    assert all({"NMT", "error control"} <= NMT_SERVICES[state] for state in STATES_AFTER_BOOT)
    for start in STATES_AFTER_BOOT:
        for goal in STATES_AFTER_BOOT:
            if goal != start:
                enter(wire, start)
                enter(wire, goal)  # the command was obeyed in `start`; the heartbeat shows `goal`
        # and the heartbeat goes on in `start`, at its period, with nothing else from the node
        enter(wire, start)
        mark = wire.mark()
        time.sleep(5 * HEARTBEAT_MS / 1000)  # a window to count heartbeats in, not synchronisation
        frames = node_frames(wire, mark)
        assert frames and all(m.arbitration_id == HEARTBEAT_BASE + NODE for m in frames), frames
        assert all(bytes(m.data) == bytes([HEARTBEAT_STATE[start]]) for m in frames), frames


@pytest.mark.parametrize("reset", [NMT_RESET_NODE, NMT_RESET_COMMUNICATION], ids=["reset-node", "reset-communication"])
def test_after_a_reset_the_first_frame_is_the_bootup_and_the_node_is_pre_operational(drive, wire, reset):
    """INITIALISING sends only the boot-up, then the node is PRE-OPERATIONAL (SDO served)."""
    enter(wire, "OPERATIONAL")
    mark = wire.mark()
    wire.nmt(reset, NODE)
    bootup = wire.wait_for(lambda m: m.arbitration_id == HEARTBEAT_BASE + NODE and bytes(m.data) == BOOTUP,
                           ANSWER_S, mark)
    assert bootup is not None, "no boot-up after the reset"
    before = node_frames(wire, mark)
    assert before[0] is bootup, f"frames before the boot-up: {before[: before.index(bootup)]}"
    assert sdo_read(wire, 0x1017) == 0  # communication parameters are back at their defaults
    sdo_write(wire, 0x1017, 0, struct.pack("<H", HEARTBEAT_MS))
    assert wire.wait_for(
        lambda m: m.arbitration_id == HEARTBEAT_BASE + NODE and bytes(m.data) == bytes([HEARTBEAT_STATE["PRE-OPERATIONAL"]]),
        ANSWER_S, mark,
    ) is not None


def test_power_on_sends_the_bootup_before_any_heartbeat(simulation, wire):
    simulation.add(SimulatedCia402Drive(NODE))
    bootup = wire.wait_for(from_node(HEARTBEAT_BASE + NODE), ANSWER_S, 0)
    assert bootup is not None and bytes(bootup.data) == BOOTUP
    assert node_frames(wire, 0)[0] is bootup


def _heartbeat_gaps(wire: Wire, since: int) -> list[float]:
    """The time between each two heartbeats (boot-up excluded) the node sent after ``since``."""
    stamps = [m.timestamp for m in wire.since(since)
              if m.arbitration_id == HEARTBEAT_BASE + NODE and bytes(m.data) != BOOTUP]
    return [later - earlier for earlier, later in zip(stamps, stamps[1:])]


def _assert_one_stream(gaps: list[float], period_s: float) -> None:
    """Heartbeats of one stream: a second start of the stream (an immediate beat beside the
    running ones) is refused; a beat that left late is not, as python-can's periodic sender
    sends each beat at its due time or, when late, at once: a late beat is followed by the next
    one on time (the two gaps add up to two periods) or, when it was a whole period late, at once
    (a gap under 1 ms after a gap over 1.5 periods)."""
    for index, gap in enumerate(gaps):
        if gap >= 0.35 * period_s:
            continue
        before = gaps[index - 1] if index else None
        caught_up = before is not None and (
            abs(before + gap - 2 * period_s) < 0.005 or (gap < 0.001 and before > 1.5 * period_s))
        assert caught_up, f"two heartbeats {gap * 1000:.1f} ms apart, not a late beat: {gaps}"


@pytest.mark.parametrize("reset", [None, NMT_RESET_COMMUNICATION, NMT_RESET_NODE],
                         ids=["power-on", "reset-communication", "reset-node"])
def test_one_heartbeat_stream_when_0x1017_is_written_right_after_the_bootup(simulation, wire, monkeypatch, reset):
    """CiA 301: a producer sends one heartbeat each 0x1017 period. A master that writes 0x1017 as
    soon as it hears the boot-up (as the driver does) must start one stream, not a second one
    beside the node's own start after its boot-up (seen on vcan0: two heartbeats 14-42 ms apart)."""
    monkeypatch.setattr("drivers.canopen.sim.BOOTUP_TO_HEARTBEAT_S", 0.115)  # a little after the stream's second beat
    period_ms = 100
    simulation.add(SimulatedCia402Drive(NODE))
    mark = 0
    if reset is not None:
        assert wire.wait_for(from_node(HEARTBEAT_BASE + NODE), ANSWER_S, 0) is not None, "no boot-up"
        mark = wire.mark()
        wire.nmt(reset, NODE)
    assert wire.wait_for(lambda m: m.arbitration_id == HEARTBEAT_BASE + NODE and bytes(m.data) == BOOTUP,
                         ANSWER_S, mark) is not None, "no boot-up"
    sdo_write(wire, 0x1017, 0, struct.pack("<H", period_ms))
    beats = wire.mark()
    time.sleep(1.0)  # a window to count heartbeats in, not synchronisation
    gaps = _heartbeat_gaps(wire, beats)
    assert len(gaps) >= 4, gaps
    _assert_one_stream(gaps, period_ms / 1000)
    # and later writes of 0x1017 restart the one stream at the new period
    sdo_write(wire, 0x1017, 0, struct.pack("<H", 2 * period_ms))
    beats = wire.mark()
    time.sleep(1.0)
    gaps = _heartbeat_gaps(wire, beats)
    assert gaps and statistics.median(gaps) > 1.5 * period_ms / 1000, gaps
    _assert_one_stream(gaps, 2 * period_ms / 1000)


# -- PDO rules ----------------------------------------------------------------------------------


def test_a_pdo_that_maps_nothing_is_never_sent(drive, wire):
    """CiA 301: a PDO whose mapping count (0x1A0n:00) is 0 is disabled (the packaged EDS has three)."""
    enter(wire, "OPERATIONAL")
    mark = wire.mark()
    syncs = 10
    for _ in range(syncs):
        wire.sync()
        time.sleep(0.01)  # a SYNC period, not synchronisation
    time.sleep(SILENCE_S)  # let the last answers arrive
    tpdos = [m for m in node_frames(wire, mark) if m.arbitration_id in {base + NODE for base in TPDO_BASES}]
    empty = [m for m in tpdos if len(m.data) == 0]
    print(f"{len(tpdos)} TPDOs for {syncs} SYNCs, {len(empty) / syncs:g} of DLC 0 per SYNC")
    assert empty == []
    assert [m.arbitration_id for m in tpdos] == [TPDO_BASES[0] + NODE] * syncs


# -- the model runs in time, not only at SYNC ---------------------------------------------------


def test_velocity_actual_follows_a_new_target_with_no_sync_on_the_bus(drive, wire):
    for controlword in (0x06, 0x07, 0x0F):  # shutdown, switch on, enable operation: by SDO
        sdo_write(wire, 0x6040, 0, struct.pack("<H", controlword))
    sdo_write(wire, 0x60FF, 0, struct.pack("<i", 600))
    started = time.monotonic()
    readings = []
    while time.monotonic() - started < 1.5 * FACTOR:
        readings.append((time.monotonic() - started, sdo_read(wire, 0x606C, signed=True)))
        if abs(readings[-1][1] - 600) <= 5:
            break
        time.sleep(0.02)  # polling period, not synchronisation
    print(f"0x606C by SDO with no SYNC: {readings[0][1]} at {readings[0][0]:.2f} s, "
          f"{readings[-1][1]} at {readings[-1][0]:.2f} s")
    assert abs(readings[-1][1] - 600) <= 5
    position = sdo_read(wire, 0x6064, signed=True)
    assert position > 0  # position integrates the same way


# -- EDS files written by others ----------------------------------------------------------------


def _with_unmodelled_tpdo(tmp_path: Path) -> Path:
    """The third-party EDS with a vendor object that has no default, mapped in TPDO1 before the
    drive's own objects (TPDO2: statusword and velocity actual)."""
    text = Path(THIRD_PARTY_EDS).read_text()
    text = text.replace("[ManufacturerObjects]\nSupportedObjects=2\n1=0x2000\n2=0x2100\n",
                        "[ManufacturerObjects]\nSupportedObjects=3\n1=0x2000\n2=0x2100\n3=0x2002\n")
    text += ("\n[2002]\nParameterName=ACME winding temperature\nObjectType=0x7\nDataType=0x0003\n"
             "AccessType=ro\nPDOMapping=1\n")

    def set_default(section: str, value: str, source: str) -> str:
        return re.sub(rf"(\[{section}\][^\[]*?DefaultValue=)[^\n]*", rf"\g<1>{value}", source, count=1)

    for section, value in (("1A00sub0", "2"), ("1A00sub1", "0x20020010"), ("1A00sub2", "0x20000010"),
                           ("1A01sub0", "2"), ("1A01sub1", "0x60410010"), ("1A01sub2", "0x606C0020")):
        text = set_default(section, value, text)
    path = tmp_path / "acme_vd200_temperature.eds"
    path.write_text(text)
    return path


def test_a_tpdo_mapping_objects_the_simulator_does_not_compute_still_goes_out(simulation, wire, tmp_path, caplog):
    caplog.set_level(logging.WARNING, logger="ladder.drivers.canopen.sim")
    simulation.add(SimulatedCia402Drive(NODE, str(_with_unmodelled_tpdo(tmp_path))))
    assert wire.wait_for(from_node(HEARTBEAT_BASE + NODE), ANSWER_S, 0) is not None
    sdo_write(wire, 0x1017, 0, struct.pack("<H", HEARTBEAT_MS))
    enter(wire, "OPERATIONAL")
    mark = wire.mark()
    for _ in range(5):
        wire.sync()
        time.sleep(0.01)  # a SYNC period, not synchronisation
    second = wire.wait_for(lambda m: m.arbitration_id == TPDO_BASES[1] + NODE, ANSWER_S, mark)
    time.sleep(SILENCE_S)
    sent = node_frames(wire, mark)
    first = [m for m in sent if m.arbitration_id == TPDO_BASES[0] + NODE]
    errors = [r for r in caplog.records if r.levelno >= logging.ERROR]
    print(f"TPDO1 sent {len(first)}x, TPDO2 {'sent' if second else 'never sent'}, "
          f"{len(errors)} error records for 5 SYNCs")
    assert errors == []
    assert len(first) == 5 and all(bytes(m.data) == struct.pack("<hH", 0, 1500) for m in first)
    assert second is not None and len(second.data) == 6
    assert struct.unpack_from("<H", second.data)[0] & SWITCH_ON_DISABLED[0] == SWITCH_ON_DISABLED[1]
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    for index in ("0x2002", "0x2000"):
        said = [text for text in warnings if index in text]
        assert len(said) == 1, (index, warnings)  # once, not once per SYNC
    assert not any("0x6041" in text or "0x606C" in text for text in warnings), warnings


def _written_for_node(tmp_path: Path, eds_node: int, style: str) -> Path:
    """The third-party EDS as a tool exports it for node ``eds_node``: literal PDO COB-IDs."""
    text = Path(THIRD_PARTY_EDS).read_text()
    for base in (0x180, 0x200, 0x280, 0x300):
        literal = f"0x{base + eds_node:X}"
        if style == "ParameterValue":  # a DCF: the default kept, the commissioned value beside it
            text = text.replace(f"DefaultValue=$NODEID+0x{base:X}\n",
                                f"DefaultValue=$NODEID+0x{base:X}\nParameterValue={literal}\n")
        else:
            text = text.replace(f"DefaultValue=$NODEID+0x{base:X}\n", f"DefaultValue={literal}\n")
    assert "$NODEID" not in text or style == "ParameterValue"
    path = tmp_path / f"acme_vd200_node{eds_node}_{style}.eds"
    path.write_text(text)
    return path


@pytest.mark.parametrize("style", ["ParameterValue", "DefaultValue"])
def test_pdo_cob_ids_written_for_another_node_are_rebased_on_the_simulated_node(simulation, wire, tmp_path, style):
    eds_node = 0x20
    simulation.add(SimulatedCia402Drive(NODE, str(_written_for_node(tmp_path, eds_node, style))))
    assert wire.wait_for(from_node(HEARTBEAT_BASE + NODE), ANSWER_S, 0) is not None
    read = {f"0x{index:04X}": sdo_read(wire, index, 1) & 0x7FF for index in (0x1400, 0x1401, 0x1800, 0x1801)}
    print(f"COB-IDs of an EDS written for node {eds_node} ({style}) at node {NODE}: "
          + ", ".join(f"{k} 0x{v:03X}" for k, v in read.items()))
    assert read == {"0x1400": 0x200 + NODE, "0x1401": 0x300 + NODE, "0x1800": 0x180 + NODE, "0x1801": 0x280 + NODE}
    sdo_write(wire, 0x1017, 0, struct.pack("<H", HEARTBEAT_MS))
    enter(wire, "OPERATIONAL")
    wire.send(RPDO_BASES[0] + NODE, struct.pack("<Hi", 0x0006, 0))  # shutdown, on the node's own RPDO1
    mark = wire.mark()
    wire.sync()
    tpdo = wire.wait_for(lambda m: m.arbitration_id in (0x180 + NODE, 0x180 + eds_node), ANSWER_S, mark)
    assert tpdo is not None and tpdo.arbitration_id == 0x180 + NODE
    assert struct.unpack_from("<H", tpdo.data)[0] & READY_TO_SWITCH_ON[0] == READY_TO_SWITCH_ON[1]
    assert not [m for m in wire.since(0) if m.arbitration_id & 0x7F == eds_node]


# -- the BMS follows the same table ---------------------------------------------------------------


def test_the_bms_sends_its_event_tpdo_only_in_operational_and_its_charge_runs_in_time(simulation, wire):
    bms_node = 10
    simulation.add(SimulatedBms(bms_node, time_scale=3600.0))  # an hour of discharge per second
    assert wire.wait_for(from_node(HEARTBEAT_BASE + bms_node), ANSWER_S, 0) is not None
    sdo_write(wire, 0x1017, 0, struct.pack("<H", HEARTBEAT_MS), node_id=bms_node)
    sdo_write(wire, 0x1800, 5, struct.pack("<H", 20), node_id=bms_node)  # event timer 20 ms
    charge = [sdo_read(wire, 0x2000, node_id=bms_node)]
    time.sleep(0.2)  # time for the model to run (no SYNC, no TPDO), not synchronisation
    charge.append(sdo_read(wire, 0x2000, node_id=bms_node))
    print(f"BMS state of charge by SDO 0.2 s apart, no SYNC: {charge[0] / 10} % then {charge[1] / 10} %")
    assert charge[1] < charge[0]
    tpdo = TPDO_BASES[0] + bms_node
    for state in ("OPERATIONAL", "STOPPED", "PRE-OPERATIONAL"):
        enter(wire, state, node_id=bms_node)
        mark = wire.mark()
        served = "PDO" in NMT_SERVICES[state]
        sent = wire.wait_for(from_node(tpdo), ANSWER_S if served else SILENCE_S, mark)
        if served:
            assert sent is not None and len(sent.data) == 8, sent
        else:
            assert sent is None, f"the BMS sent its TPDO in {state}: {sent}"
        mark = wire.mark()
        wire.sdo_upload_request(bms_node, 0x2000)
        answer = wire.wait_for(from_node(SDO_SERVER_BASE + bms_node), ANSWER_S if state != "STOPPED" else SILENCE_S, mark)
        assert (answer is not None) == ("SDO" in NMT_SERVICES[state]), (state, answer)


# -- heartbeat consumer (0x1016) ----------------------------------------------------------------

OPERATION_ENABLED = (0x006F, 0x0027)
FAULT = (0x004F, 0x0008)
HEARTBEAT_ERROR = 0x8130  # CiA 301 EMCY code "life guard error or heartbeat error"


def test_heartbeat_consumer_watches_from_the_first_heartbeat_received(drive, wire):
    """CiA 301 (heartbeat consumer): monitoring of a producer starts when its first heartbeat is
    received; from then on a heartbeat missing for the consumer time is a heartbeat event (here
    the drive faults with EMCY 0x8130). A producer never heard is not watched at all."""
    controller, consumer_ms = 0x70, 150
    sdo_write(wire, 0x1016, 1, struct.pack("<I", controller << 16 | consumer_ms))
    for controlword in (0x06, 0x07, 0x0F):
        sdo_write(wire, 0x6040, 0, struct.pack("<H", controlword))
    statusword = sdo_read(wire, 0x6041)
    assert statusword & OPERATION_ENABLED[0] == OPERATION_ENABLED[1], hex(statusword)

    mark = wire.mark()
    # Three consumer times with the producer never heard: no heartbeat event.
    never_heard = wire.wait_for(from_node(EMCY_BASE + NODE), 3 * consumer_ms / 1000, mark)
    assert never_heard is None, f"faulted on a producer never heard: {never_heard}"
    statusword = sdo_read(wire, 0x6041)
    assert statusword & OPERATION_ENABLED[0] == OPERATION_ENABLED[1], hex(statusword)

    mark = wire.mark()
    wire.send(HEARTBEAT_BASE + controller, bytes([HEARTBEAT_STATE["OPERATIONAL"]]))  # heard once
    emcy = wire.wait_for(from_node(EMCY_BASE + NODE), consumer_ms / 1000 + ANSWER_S, mark)
    assert emcy is not None, "no heartbeat event after the producer, once heard, went silent"
    assert struct.unpack_from("<H", emcy.data)[0] == HEARTBEAT_ERROR
    assert sdo_read(wire, 0x6041) & FAULT[0] == FAULT[1]
