"""The CiA 402 part 2 rules of each mode of operation, as written outside this project, against both sides.

The tables here are written out from CiA 402 part 2 (IEC 61800-7-201) and from drive manuals that
state its rules (cited at each table), not imported from ``drivers.canopen``: the simulated drive
(reached by real SDO and PDO frames from python canopen's master and a raw bus) and the driver's
own decoding are each checked against them. python canopen's ``canopen.profiles.p402``, an
independent implementation, is checked against the tables too where it has them.
"""

from __future__ import annotations

import random
import struct
import time
from collections.abc import Iterator

import can
import canopen
import pytest
from canopen.profiles.p402 import Homing, OperationMode

from drivers.base import DriveState
from drivers.canopen.cia402 import describe_mode, homing_status
from drivers.canopen.settings import DRIVE_EDS, MODE_OF_NUMBER, interpolation_time_period, packaged_eds
from drivers.canopen.sim import SimulatedCia402Drive
from tests.support import time_factor

from .conftest import SYNC_TIMEOUT_PERIODS, TickLoop, received_frames
from .wire import Wire

NODE = 6
ANSWER_S = 1.0 * time_factor()

# 0x6060 / 0x6061 "modes of operation": CiA 402 part 2, object 6060h (the values this project
# uses; 2 velocity and 7 interpolated position exist too and are not supported here).
MODES: dict[int, str] = {
    1: "profile position",
    3: "profile velocity",
    4: "profile torque",
    6: "homing",
    8: "cyclic synchronous position",
    9: "cyclic synchronous velocity",
    10: "cyclic synchronous torque",
}
# 0x6502 "supported drive modes": one bit per mode (CiA 402 part 2, object 6502h; the same bit
# table is printed in drive manuals, e.g. "Object 6502h: Supported drive modes (DS402)":
# pp 0, vl 1, pv 2, tq 3, hm 5, ip 6, csp 7, csv 8, cst 9).
SUPPORTED_MODE_BIT: dict[int, int] = {1: 0, 2: 1, 3: 2, 4: 3, 6: 5, 7: 6, 8: 7, 9: 8, 10: 9}

# Operation mode specific controlword bits (CiA 402 part 2, 6040h per mode; as tabulated in the
# Synapticon SOMANET documentation "Mode specific bits of the Controlword": profile position 4 new
# set-point, 5 change set immediately, 6 abs/rel, 8 halt; profile velocity and torque 8 halt;
# homing 4 homing operation start, 8 halt; cyclic synchronous modes: no mode specific bits).
# Bits 0-3 and 7 are the state machine's in every mode.
STATE_MACHINE_BITS = {0, 1, 2, 3, 7}
CONTROLWORD_MODE_BITS: dict[int, dict[int, str]] = {
    1: {4: "new set-point", 5: "change set immediately", 6: "abs / rel", 8: "halt"},
    3: {8: "halt"},
    4: {8: "halt"},
    6: {4: "homing operation start", 8: "halt"},
    8: {},
    9: {},
    10: {},
}

# Operation mode specific statusword bits of the cyclic synchronous modes (CiA 402 part 2; quoted
# in the Parker SLVDN manual 13.1.11.2 and the Nanotec N5 manual "Cyclic Synchronous Position":
# bit 10 reserved, bit 12 "target ignored" (0) / "target used as input to the control loop" (1),
# bit 13 "following error" in cyclic position; the Synapticon CSV / CST pages give bit 12 the
# same meaning for velocity and torque).
FOLLOWS_COMMAND = 1 << 12
FOLLOWING_ERROR = 1 << 13

# Homing mode: statusword bits 13 (homing error), 12 (homing attained), 10 (target reached)
# together (IEC 61800-7-201, homing mode statusword table; the KEB COMBIVERT F6 manual "Operating
# mode 6: Homing mode" names the three bits; 1 1 x is reserved).
HOMING_TABLE: dict[tuple[int, int, int], str] = {
    (0, 0, 0): "homing in progress",
    (0, 0, 1): "homing interrupted or not started",
    (0, 1, 0): "homing attained, target not reached",
    (0, 1, 1): "homing completed",
    (1, 0, 0): "homing error, velocity not zero",
    (1, 0, 1): "homing error, velocity zero",
}

# EMCY error codes (CiA 301 and CiA 402 part 2, as CANopenNode lists them in 301/CO_Emergency.h
# and 402/CO_402_ErrorCodes.h).
EMCY_CODES = {
    0x8130: "life guard error or heartbeat error",
    0x8611: "following error",
    0x8700: "sync controller",
}


def bit(word: int, number: int) -> int:
    return (word >> number) & 1


# -- the tables against python canopen's p402 ----------------------------------------------------


def test_python_canopens_p402_has_the_same_mode_numbers_and_supported_bits():
    names = {number: name.lower() for number, name in OperationMode.CODE2NAME.items()}
    for number, name in MODES.items():
        # p402 says "profiled" where the standard says "profile".
        assert names[number].replace("profiled", "profile") == name
    for number, bit_number in SUPPORTED_MODE_BIT.items():
        assert OperationMode.SUPPORTED[OperationMode.CODE2NAME[number]] == 1 << bit_number


def test_python_canopens_p402_homing_states_are_the_table():
    for name, (mask, value) in Homing.STATES.items():
        assert mask == 0x3400  # bits 13, 12, 10
        key = (bit(value, 13), bit(value, 12), bit(value, 10))
        assert key in HOMING_TABLE, (name, hex(value))
    assert len(Homing.STATES) == len(HOMING_TABLE)


# -- the driver's decoding ------------------------------------------------------------------------


def test_the_driver_decodes_homing_status_by_the_table_whatever_the_other_bits():
    generator = random.Random(402)
    for (error, attained, reached), meaning in HOMING_TABLE.items():
        for _ in range(100):
            statusword = generator.getrandbits(16) & ~0x3400 | error << 13 | attained << 12 | reached << 10
            status = homing_status(statusword)
            assert status is not None and status.value == meaning, hex(statusword)
    for reached in (0, 1):
        assert homing_status(1 << 13 | 1 << 12 | reached << 10) is None  # reserved


def test_the_driver_knows_the_modes_by_their_numbers():
    for number, mode in MODE_OF_NUMBER.items():
        assert MODES[number] in describe_mode(number)
        assert mode.cyclic == (MODES[number].startswith("cyclic"))
    assert set(MODE_OF_NUMBER) == set(MODES) - {6}  # homing is entered by start_homing()


def test_interpolation_time_period_is_value_times_ten_to_the_index():
    # 0x60C2: sub 1 "interpolation time period value" UNSIGNED8, sub 2 "interpolation time index"
    # INTEGER8, cycle time = value x 10^index s (Nanotec PD4-E manual, object 60C2h; it also says
    # that drive takes only index -3, milliseconds, so a whole number of ms must come out as -3).
    od = canopen.import_od(packaged_eds(DRIVE_EDS), NODE)
    assert od[0x60C2][1].data_type == canopen.objectdictionary.UNSIGNED8
    assert od[0x60C2][2].data_type == canopen.objectdictionary.INTEGER8
    for period_ms in (1, 2, 4, 10, 16, 20, 25, 50, 100, 250, 0.5, 0.25, 2.5, 1000, 2000, 33.3, 360):
        value, index = interpolation_time_period(period_ms / 1000.0)
        assert 1 <= value <= 255 and -128 <= index <= 127
        assert value * 10.0**index == pytest.approx(period_ms / 1000.0, rel=0.01), period_ms
        if float(period_ms).is_integer() and period_ms <= 255:
            assert index == -3, (period_ms, value, index)
    for impossible_ms in (300_000, 0.0001):
        with pytest.raises(ValueError, match="cannot be written to 0x60C2"):
            interpolation_time_period(impossible_ms / 1000.0)


# -- the simulated drive, reached by python canopen's master and raw frames -------------------------


class RawMaster:
    """The simulated drive reached by python canopen's SDO client and raw RPDO1 / SYNC frames."""

    def __init__(self, simulation, channel: str, other_master: canopen.Network, **sim_options) -> None:
        sim_options.setdefault("missed_targets_limit", 10_000)  # this master steps irregularly
        sim_options.setdefault("sync_timeout_periods", 10_000)
        self.sim: SimulatedCia402Drive = simulation.add(SimulatedCia402Drive(NODE, **sim_options))
        self.node = other_master.add_node(NODE, packaged_eds(DRIVE_EDS))
        self.node.sdo.RESPONSE_TIMEOUT = ANSWER_S
        self.wire = Wire(can.Bus(interface="virtual", channel=channel))
        self.wire.nmt(0x01, NODE)  # OPERATIONAL: RPDO1 (controlword, 0x60FF) is taken at once

    def close(self) -> None:
        self.wire.close()

    def write(self, index: int, subindex: int, fmt: str, value: int) -> None:
        self.node.sdo.download(index, subindex, struct.pack(fmt, value))

    def read(self, index: int, subindex: int, fmt: str) -> int:
        return struct.unpack(fmt, self.node.sdo.upload(index, subindex))[0]

    def rpdo(self, controlword: int, target_velocity: int = 0) -> None:
        self.wire.send(0x200 + NODE, struct.pack("<Hi", controlword, target_velocity))

    def sync(self) -> tuple[int, int]:
        """A SYNC; the statusword and velocity actual of the TPDO1 that answers it."""
        mark = self.wire.mark()
        self.wire.sync()
        tpdo = self.wire.wait_for(lambda m: m.arbitration_id == 0x180 + NODE, ANSWER_S, mark)
        assert tpdo is not None, "no TPDO1 after SYNC"
        return struct.unpack_from("<Hi", tpdo.data)

    def enable(self, controlword: int = 0x0F, target_velocity: int = 0) -> int:
        for step in (0x06, 0x07, controlword):
            self.rpdo(step, target_velocity)
            statusword, _ = self.sync()
        assert statusword & 0x6F == 0x27, f"not OPERATION ENABLED: 0x{statusword:04X}"
        return statusword


@pytest.fixture
def raw_master(simulation, channel, other_master) -> Iterator[RawMaster]:
    master = RawMaster(simulation, channel, other_master)
    yield master
    master.close()


def test_the_simulated_drive_supports_exactly_the_modes_its_0x6502_claims(raw_master):
    supported = raw_master.read(0x6502, 0, "<I")
    taken = []
    for number in range(-1, 12):
        claimed = number in SUPPORTED_MODE_BIT and bool(supported >> SUPPORTED_MODE_BIT[number] & 1)
        try:
            raw_master.write(0x6060, 0, "<b", number)
        except canopen.SdoAbortedError as error:
            assert not claimed, f"mode {number} is claimed in 0x6502 but refused ({error})"
            assert error.code == 0x06090030  # CiA 301: invalid value for parameter
            continue
        assert claimed, f"mode {number} is taken but not claimed in 0x6502 (0x{supported:08X})"
        assert raw_master.read(0x6061, 0, "<b") == number
        taken.append(number)
    print(f"0x6502 = 0x{supported:04X}; modes taken: {taken}")
    assert sorted(taken) == sorted(MODES)


@pytest.mark.parametrize("mode", [3, 9])
def test_halt_stops_profile_velocity_but_cyclic_velocity_has_no_mode_specific_controlword_bits(raw_master, mode):
    raw_master.write(0x6060, 0, "<b", mode)
    target = 600
    raw_master.enable(0x0F, target)
    deadline = time.monotonic() + 5 * ANSWER_S
    while abs(raw_master.sync()[1] - target) > 5:
        raw_master.rpdo(0x0F, target)
        assert time.monotonic() < deadline, "never reached the target velocity"
    # Halt and bits 4, 5, 6 set together with enable operation.
    extra = 1 << 8 | 1 << 6 | 1 << 5 | 1 << 4
    velocities = []
    for _ in range(40):
        raw_master.rpdo(0x0F | extra, target)
        statusword, velocity = raw_master.sync()
        velocities.append(velocity)
        time.sleep(0.01)  # the drive's model moves with time; this paces the samples
    assert statusword & 0x6F == 0x27  # still OPERATION ENABLED: the state machine bits decide
    if CONTROLWORD_MODE_BITS[mode]:  # profile velocity: halt brakes to zero on its ramp
        assert velocities[-1] == 0, velocities
        assert bit(statusword, 10) == 1  # target reached, with halt: the velocity is zero
    else:  # cyclic synchronous velocity: the bits mean nothing, the target is followed
        assert all(abs(v - target) <= 5 for v in velocities), velocities
        assert statusword & FOLLOWS_COMMAND


@pytest.mark.parametrize("mode", [8, 9, 10])
def test_cyclic_modes_show_bit_12_while_they_follow_and_not_otherwise(raw_master, mode):
    raw_master.write(0x6060, 0, "<b", mode)
    raw_master.rpdo(0x06)
    statusword, _ = raw_master.sync()
    assert not statusword & FOLLOWS_COMMAND, f"0x{statusword:04X} outside OPERATION ENABLED"
    statusword = raw_master.enable()
    assert statusword & FOLLOWS_COMMAND, f"0x{statusword:04X}"
    assert not statusword & (1 << 10)  # reserved in the cyclic modes
    if mode == 8:
        assert not statusword & FOLLOWING_ERROR


def test_a_cyclic_position_target_out_of_reach_is_a_following_error_with_emcy_0x8611(simulation, channel, other_master):
    master = RawMaster(simulation, channel, other_master)
    try:
        master.write(0x1600, 0, "<B", 0)  # RPDO1: controlword and target position, as a CSP master maps it
        master.write(0x1600, 2, "<I", 0x607A0020)
        master.write(0x1600, 0, "<B", 2)
        master.write(0x6065, 0, "<I", 50)  # following error window: 50 counts
        master.write(0x6066, 0, "<H", 20)  # for 20 ms
        master.write(0x6060, 0, "<b", 8)
        master.enable()
        mark = master.wire.mark()
        # 0x6080 (max motor speed, 6000 rpm = 100 counts/s here) cannot follow a jump of 10000.
        states = []
        deadline = time.monotonic() + 5 * ANSWER_S
        while True:
            master.rpdo(0x0F, 10_000)
            statusword, _ = master.sync()
            states.append(statusword)
            if statusword & 0x4F == 0x08:
                break
            assert time.monotonic() < deadline, [hex(s) for s in states]
            time.sleep(0.01)
        emcy = master.wire.wait_for(lambda m: m.arbitration_id == 0x80 + NODE, ANSWER_S, mark)
        assert emcy is not None and struct.unpack_from("<H", emcy.data)[0] == 0x8611, emcy
        assert states[-1] & FOLLOWING_ERROR, f"0x{states[-1]:04X}: FAULT without bit 13"
        print(f"following error: EMCY {bytes(emcy.data).hex()} ({EMCY_CODES[0x8611]}), "
              f"statuswords {' '.join(f'{s:04X}' for s in states[-3:])}")
    finally:
        master.close()


def test_the_simulated_drive_goes_through_the_homing_table_under_a_plain_master(simulation, channel, other_master):
    master = RawMaster(simulation, channel, other_master, home_switch_position=40.0)
    try:
        master.write(0x6098, 0, "<b", 19)  # positive home switch, falling edge
        master.write(0x6099, 1, "<I", 1200)  # 20 counts/s searching
        master.write(0x6099, 2, "<I", 300)  # 5 counts/s approaching
        master.write(0x6060, 0, "<b", 6)
        statusword = master.enable()
        seen = [(bit(statusword, 13), bit(statusword, 12), bit(statusword, 10))]
        master.rpdo(0x1F)  # homing operation start: a rising edge of bit 4
        deadline = time.monotonic() + 20 * ANSWER_S
        while seen[-1] != (0, 1, 1):
            statusword, _ = master.sync()
            key = (bit(statusword, 13), bit(statusword, 12), bit(statusword, 10))
            if key != seen[-1]:
                seen.append(key)
            assert key in HOMING_TABLE, f"reserved homing bits in 0x{statusword:04X}"
            assert time.monotonic() < deadline, seen
            time.sleep(0.02)
        print("homing statuses: " + " -> ".join(HOMING_TABLE[key] for key in seen))
        assert seen == [(0, 0, 1), (0, 0, 0), (0, 1, 1)]  # not started, in progress, completed
        master.rpdo(0x0F)  # bit 4 falls after completion: homing stays completed
        statusword, _ = master.sync()
        assert (bit(statusword, 13), bit(statusword, 12), bit(statusword, 10)) == (0, 1, 1)
    finally:
        master.close()


def test_homing_interrupted_by_halt_is_interrupted_in_the_table(simulation, channel, other_master):
    master = RawMaster(simulation, channel, other_master)  # no switch: it would seek for ever
    try:
        master.write(0x6098, 0, "<b", 20)
        master.write(0x6060, 0, "<b", 6)
        master.enable()
        master.rpdo(0x1F)
        statusword, _ = master.sync()
        assert (bit(statusword, 13), bit(statusword, 12), bit(statusword, 10)) == (0, 0, 0)
        master.rpdo(0x11F)  # halt
        statusword, _ = master.sync()
        assert HOMING_TABLE[(bit(statusword, 13), bit(statusword, 12), bit(statusword, 10))] == \
            "homing interrupted or not started"
    finally:
        master.close()


# -- the driver's controlwords, recorded on the wire -----------------------------------------------


def test_the_drivers_controlwords_use_only_each_modes_own_bits(simulation, network, open_drive, raw_bus):
    """Through enable, commands, halt, a mode switch and homing: every RPDO's controlword has the
    state machine bits and the mode specific bits of the mode its own 0x6060 names, no others."""
    sim = simulation.add(SimulatedCia402Drive(NODE, sync_timeout_periods=SYNC_TIMEOUT_PERIODS))
    drive = open_drive(node_id=NODE, mode_of_operation="cyclic_velocity", cycle_period_ms=20, homing_method=37)
    loop = TickLoop(network, [drive])
    received_frames(raw_bus)
    drive.enable()
    loop.run_until(lambda: drive.state is DriveState.ENABLED, 25)
    for tick in range(10):
        drive.set_velocity(30.0 * tick)
        loop.tick()
    drive.start_homing()
    loop.run_until(lambda: not drive.homing_in_progress, 100)
    assert drive.homing_attained, drive.last_error
    loop.run_until(lambda: not drive.mode_switching, 50)
    drive.set_mode("velocity")
    loop.run_until(lambda: not drive.mode_switching and drive.mode_display == 3, 50)
    drive.set_halt(True)
    for _ in range(10):
        loop.tick()
    drive.set_halt(False)
    loop.tick()
    frames = [f for f in received_frames(raw_bus) if f.arbitration_id == 0x200 + NODE]
    seen: dict[int, set[int]] = {}
    for frame in frames:
        controlword, _, mode = struct.unpack("<Hib", bytes(frame.data))
        used = {number for number in range(16) if controlword >> number & 1}
        allowed = STATE_MACHINE_BITS | set(CONTROLWORD_MODE_BITS[mode])
        assert used <= allowed, f"0x{controlword:04X} in mode {mode} ({MODES[mode]}): bits {sorted(used - allowed)}"
        seen.setdefault(mode, set()).update(used - STATE_MACHINE_BITS)
    print("mode specific controlword bits the driver used: "
          + ", ".join(f"{MODES[mode]}: {sorted(bits)}" for mode, bits in sorted(seen.items())))
    assert seen.keys() == {9, 6, 3}
    assert seen[6] == {4}  # homing operation start
    assert seen[3] == {8}  # halt
    assert seen[9] == set()
    assert sim.mode == 3
