"""Diagnostics decoded for people, judged by the standards' own tables written out here.

CiA 402 part 2: the statusword's state table (bits 0-3, 5, 6), its flags, the operation mode
specific bits 10 / 12 / 13 per mode; the controlword's command table (bits 0-3, 7) and its mode
specific bits 4 / 5 / 6 / 9. CiA 301: the heartbeat's NMT states, the error register's bits
(0x1001), the EMCY error code table. Then a drive and a BMS against the simulated peers: what
their ``diagnostics()`` show, and how the dashboard receives it.
"""

from __future__ import annotations

import itertools
import time

import pytest

from drivers.base import DriveState
from drivers.canopen.battery import CanOpenBattery
from drivers.canopen.cia402 import controlword_command, describe_controlword, describe_statusword
from drivers.canopen.network import (
    EmergencyMessage,
    describe_error_register,
    described_nmt_state,
    emergency_code_meaning,
)
from drivers.canopen.settings import CanOpenBatterySettings
from drivers.canopen.sim import SimulatedBms, SimulatedCia402Drive
from ladder.dashboard.snapshot import describe_device, flatten, reading_text

from .conftest import TickLoop

NODE = 6

# CiA 402 part 2, statusword: the state from bits 6 (switch on disabled), 5 (quick stop),
# 3 (fault), 2 (operation enabled), 1 (switched on), 0 (ready to switch on); "x" is either.
STATE_TABLE = (
    ("0x0000", "not ready to switch on"),
    ("1x0000", "switch on disabled"),
    ("010001", "ready to switch on"),
    ("010011", "switched on"),
    ("010111", "operation enabled"),
    ("000111", "quick stop active"),
    ("0x1111", "fault reaction active"),
    ("0x1000", "fault"),
)
STATE_BITS = (6, 5, 3, 2, 1, 0)
# The statusword's bits named in every mode.
STATUSWORD_FLAGS = {4: "voltage enabled", 7: "warning", 9: "remote", 11: "internal limit active"}
# The operation mode specific bits 10, 12, 13 per mode of operation (0x6061), "reserved" where
# the mode defines none.
STATUSWORD_MODE_BITS = {
    1: {10: "target reached", 12: "set-point acknowledge", 13: "following error"},  # pp
    3: {10: "target reached", 12: "speed zero", 13: "max slippage error"},  # pv
    4: {10: "target reached", 12: "reserved", 13: "reserved"},  # tq
    8: {10: "reserved", 12: "drive follows the command value", 13: "following error"},  # csp
    9: {10: "reserved", 12: "drive follows the command value", 13: "reserved"},  # csv
    10: {10: "reserved", 12: "drive follows the command value", 13: "reserved"},  # cst
}
# Homing mode: bits 13 (homing error), 12 (homing attained), 10 (target reached) read together.
HOMING_TABLE = {
    (0, 0, 0): "homing in progress",
    (0, 0, 1): "homing interrupted or not started",
    (0, 1, 0): "homing attained, target not reached",
    (0, 1, 1): "homing completed",
    (1, 0, 0): "homing error, velocity not zero",
    (1, 0, 1): "homing error, velocity zero",
}
# CiA 402 part 2, controlword: the command from bits 7 (fault reset), 3 (enable operation),
# 2 (quick stop), 1 (enable voltage), 0 (switch on). "Disable operation" is 0 0 1 1 1 as
# "switch on" (it is the same command from OPERATION ENABLED); fault reset is bit 7's rising edge.
COMMAND_TABLE = (
    ("0x110", "shutdown"),
    ("00111", "switch on"),
    ("01111", "enable operation"),
    ("0xx0x", "disable voltage"),
    ("0x01x", "quick stop"),
)
COMMAND_BITS = (7, 3, 2, 1, 0)
# The controlword's operation mode specific bits 4, 5, 6, 9 per mode of operation (0x6060).
CONTROLWORD_MODE_BITS = {
    1: {4: "new set-point", 5: "change set immediately", 6: "relative", 9: "change on set-point"},  # pp
    6: {4: "homing operation start", 5: "reserved", 6: "reserved", 9: "reserved"},  # hm
    **{mode: dict.fromkeys((4, 5, 6, 9), "reserved") for mode in (3, 4, 8, 9, 10)},  # pv tq csp csv cst
}
CONTROLWORD_FLAGS = {8: "halt", 10: "reserved", 11: "manufacturer specific", 15: "manufacturer specific"}
# CiA 301: the NMT state byte of a heartbeat.
NMT_STATES = {0x00: "BOOT-UP", 0x04: "STOPPED", 0x05: "OPERATIONAL", 0x7F: "PRE-OPERATIONAL"}
# CiA 301, the error register 0x1001 (also byte 2 of every EMCY), bit by bit.
ERROR_REGISTER = {
    0: "generic error", 1: "current", 2: "voltage", 3: "temperature", 4: "communication error",
    5: "device profile specific", 6: "reserved", 7: "manufacturer specific",
}
# CiA 301's table of EMCY error codes, a code of each row.
EMERGENCY_CODES = {
    0x0000: "error reset or no error", 0x1000: "generic error", 0x2000: "current",
    0x2110: "current, device input side", 0x2250: "current inside the device",
    0x2310: "current, device output side", 0x3000: "voltage", 0x3110: "mains voltage",
    0x3210: "voltage inside the device", 0x3310: "output voltage", 0x4000: "temperature",
    0x4110: "ambient temperature", 0x4210: "device temperature", 0x5000: "device hardware",
    0x6000: "device software", 0x6100: "internal software", 0x6200: "user software",
    0x6300: "data set", 0x7000: "additional modules", 0x8000: "monitoring", 0x8100: "communication",
    0x8110: "CAN overrun (objects lost)", 0x8120: "CAN in error passive mode",
    0x8130: "life guard error or heartbeat error", 0x8140: "recovered from bus off",
    0x8150: "CAN-ID collision", 0x8200: "protocol error",
    0x8210: "PDO not processed due to length error", 0x8220: "PDO length exceeded",
    0x8230: "DAM MPDO not processed, destination object not available",
    0x8240: "unexpected SYNC data length", 0x8250: "RPDO timeout", 0x9000: "external error",
    0xF000: "additional functions", 0xFF00: "device specific",
}


def words_of(pattern: str, bits: tuple[int, ...]) -> list[int]:
    """Every word a row of a table allows (its "x" bits either way), other bits clear."""
    free = [bit for bit, mark in zip(bits, pattern) if mark == "x"]
    fixed = sum(1 << bit for bit, mark in zip(bits, pattern) if mark == "1")
    return [fixed | sum(1 << bit for bit, on in zip(free, ons) if on)
            for ons in itertools.product((0, 1), repeat=len(free))]


def flags_of(text: str) -> list[str]:
    """The flags a description lists in its parentheses."""
    return text[text.index("(") + 1:-1].split(", ") if "(" in text else []


@pytest.mark.parametrize(("pattern", "state"), STATE_TABLE)
def test_the_statusword_names_the_state_of_the_standards_table(pattern, state):
    for word in words_of(pattern, STATE_BITS):
        for mode in (None, 1, 3):
            text = describe_statusword(word, mode)
            assert text.split(" (")[0] == state, (hex(word), text)
            assert flags_of(text) == [], (hex(word), text)  # bits 5 and 6 belong to the state


def test_a_statusword_outside_the_table_says_so():
    text = describe_statusword(0x0001, 1)  # ready to switch on without quick stop: no state
    assert text.startswith("no CiA 402 state"), text


@pytest.mark.parametrize("bit", sorted(STATUSWORD_FLAGS))
def test_the_statusword_flags_are_named_in_every_mode(bit):
    for mode in (None, 1, 3, 4, 6, 8, 9, 10):
        text = describe_statusword(0x0027 | 1 << bit, mode)
        assert text.startswith("operation enabled") and STATUSWORD_FLAGS[bit] in flags_of(text), (mode, text)


@pytest.mark.parametrize("mode", sorted(STATUSWORD_MODE_BITS))
def test_the_statusword_mode_bits_are_named_per_mode(mode):
    for bit, name in STATUSWORD_MODE_BITS[mode].items():
        [flag] = flags_of(describe_statusword(0x0027 | 1 << bit, mode))
        assert (flag == f"reserved bit {bit}") if name == "reserved" else (flag == name), (mode, bit, flag)


def test_the_statusword_mode_bits_with_no_mode_known_are_not_guessed():
    for mode in (None, -1):
        for bit in (10, 12, 13):
            assert flags_of(describe_statusword(0x0027 | 1 << bit, mode)) == [f"operation mode specific bit {bit}"]


@pytest.mark.parametrize(("bits", "status"), HOMING_TABLE.items())
def test_homing_modes_three_bits_are_read_as_the_standards_homing_table(bits, status):
    error, attained, reached = bits
    word = 0x0027 | error << 13 | attained << 12 | reached << 10
    assert describe_statusword(word, 6) == f"operation enabled ({status})"
    assert "reserved" in describe_statusword(0x0027 | 0x3000, 6)  # 1 1 x is reserved


@pytest.mark.parametrize(("pattern", "command"), COMMAND_TABLE)
def test_the_controlword_gives_the_command_of_the_standards_table(pattern, command):
    for word in words_of(pattern, COMMAND_BITS):
        assert controlword_command(word) == command, hex(word)
        assert describe_controlword(word, 3) == command, hex(word)


def test_bit_7_is_a_fault_reset_whatever_the_other_command_bits_say():
    for low in range(16):
        assert controlword_command(0x0080 | low) == "fault reset", hex(low)
        assert describe_controlword(0x0080 | low, 1) == "fault reset"


@pytest.mark.parametrize("mode", sorted(CONTROLWORD_MODE_BITS))
def test_the_controlword_mode_bits_are_named_per_mode(mode):
    for bit, name in CONTROLWORD_MODE_BITS[mode].items():
        text = describe_controlword(0x000F | 1 << bit, mode)
        assert text.startswith("enable operation (")
        [flag] = flags_of(text)
        assert (flag == f"reserved bit {bit}") if name == "reserved" else (flag == name), (mode, bit, flag)
    for bit, name in CONTROLWORD_FLAGS.items():
        [flag] = flags_of(describe_controlword(0x000F | 1 << bit, mode))
        assert flag == (name if name == "halt" else f"{name} bit {bit}")


def test_a_profile_position_set_point_reads_as_the_standard_names_it():
    text = describe_controlword(0x000F | 0x0010 | 0x0020, 1)
    assert text == "enable operation (new set-point, change set immediately)"


@pytest.mark.parametrize(("state", "name"), NMT_STATES.items())
def test_the_heartbeat_state_is_named_as_cia_301_names_it(state, name):
    assert described_nmt_state(state) == {"value": state, "text": name}


def test_an_nmt_state_unheard_or_unknown_says_so():
    assert described_nmt_state(None)["value"] is None and "no heartbeat" in described_nmt_state(None)["text"]
    assert "0x33" in described_nmt_state(0x33)["text"]


@pytest.mark.parametrize("bit", sorted(ERROR_REGISTER))
def test_each_error_register_bit_is_named_as_cia_301_names_it(bit):
    text = describe_error_register(1 << bit)
    assert text.split(" bit ")[0] == ERROR_REGISTER[bit], text


def test_an_error_register_lists_every_bit_set_and_clear_is_no_error():
    assert describe_error_register(0x00) == "no error"
    assert describe_error_register(0x0B) == "generic error, current, temperature"


@pytest.mark.parametrize(("code", "meaning"), EMERGENCY_CODES.items())
def test_each_emcy_code_is_named_as_cia_301s_table_names_it(code, meaning):
    assert emergency_code_meaning(code) == meaning
    described = EmergencyMessage(code, 0x03, bytes(5), 0.0).described()
    assert described == {
        "value": code, "text": f"0x{code:04X} {meaning} (error register 0x03: generic error, current)",
    }


def enabled_drive(simulation, network, open_drive, **settings):
    sim = simulation.add(SimulatedCia402Drive(NODE))
    drive = open_drive(node_id=NODE, name="wheel", **settings)
    loop = TickLoop(network, [drive])
    drive.enable()
    loop.run_until(lambda: drive.state is DriveState.ENABLED, 25)
    return sim, drive, loop


def test_a_running_drives_diagnostics_are_described_and_the_dashboard_shows_them(simulation, network, open_drive):
    sim, drive, loop = enabled_drive(simulation, network, open_drive, heartbeat_period_ms=50,
                                     heartbeat_timeout_ms=1000)
    loop.run_until(lambda: drive.diagnostics()["nmt_state"]["value"] == 0x05, 50)
    values = drive.diagnostics()
    assert values["state"] == "enabled"
    statusword = values["statusword"]
    assert statusword["value"] == sim.statusword
    assert statusword["text"].startswith("operation enabled (") and "remote" in flags_of(statusword["text"])
    assert values["controlword"] == {"value": 0x000F, "text": "enable operation"}
    assert values["nmt_state"] == {"value": 0x05, "text": "OPERATIONAL"}
    assert values["mode"] == values["mode_requested"] == {"value": 3, "text": "profile velocity"}
    assert values["mode_display"] == {"value": 3, "text": "profile velocity"}
    # Running: nothing says why it is not, so the summary names no reason.
    assert values["summary"] == ["state", "cia402_state", "statusword", "nmt_state", "mode"]
    shown = describe_device(flatten(values))
    assert shown["summary"] == values["summary"]
    assert shown["statusword"] == statusword and reading_text(shown["nmt_state"]) == "OPERATIONAL"


def test_a_faulted_drive_shows_the_emcy_with_its_meaning_first(simulation, network, open_drive):
    sim, drive, loop = enabled_drive(simulation, network, open_drive)
    sim.inject_fault(0x2310, register=0x03)
    loop.run_until(lambda: drive.state is DriveState.FAULT and drive.diagnostics()["last_emcy"], 25)
    values = drive.diagnostics()
    emcy_text = "0x2310 current, device output side (error register 0x03: generic error, current)"
    assert values["last_emcy"] == {"value": 0x2310, "text": emcy_text}
    assert values["recent_emcy"] == [emcy_text]
    assert values["fault"]["value"] == 0x2310 and "current, device output side" in values["fault"]["text"]
    assert values["statusword"]["text"].startswith("fault")
    assert values["summary"][:2] == ["state", "fault"] and "last_emcy" in values["summary"]
    drive.reset_fault()
    sent = []
    loop.run_until(lambda: drive.state is DriveState.ENABLED, 25,
                   decide=lambda: sent.append(drive.diagnostics()["controlword"]))
    assert {"value": 0x0080, "text": "fault reset"} in sent, sent
    assert "fault" not in drive.diagnostics()["summary"]


def test_a_bms_diagnostics_are_described(simulation, network):
    simulation.add(SimulatedBms(9))
    battery = CanOpenBattery(network, CanOpenBatterySettings(node_id=9, name="pack", period_ms=100,
                                                             heartbeat_period_ms=50, heartbeat_timeout_ms=1000))
    battery.open()
    try:
        deadline = time.monotonic() + 5.0
        while battery.diagnostics()["nmt_state"]["value"] != 0x05 and time.monotonic() < deadline:
            time.sleep(0.05)  # the battery loop's own period
            battery.read()
        values = battery.diagnostics()
        assert values["nmt_state"] == {"value": 0x05, "text": "OPERATIONAL"}
        assert values["state"] == "online" and values["last_emcy"] is None
        assert values["summary"] == ["state", "state_of_charge", "voltage", "current", "temperature", "nmt_state"]
    finally:
        battery.close()


def test_a_bms_without_heartbeat_says_its_nmt_state_is_not_watched(simulation, network):
    simulation.add(SimulatedBms(9))
    battery = CanOpenBattery(network, CanOpenBatterySettings(node_id=9, period_ms=100))
    battery.open()
    try:
        battery.read()
        # Its boot-up was heard when it was set up; nothing since says how it stands (it was
        # started and sends its TPDOs: "BOOT-UP" alone would mislead a person).
        assert battery.diagnostics()["nmt_state"] == {
            "value": 0x00, "text": "not watched: this BMS sends no heartbeat (last heard: BOOT-UP)",
        }
    finally:
        battery.close()
