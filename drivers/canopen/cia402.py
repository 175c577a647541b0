"""The CiA 402 drive state machine: statusword decoding and the controlword that moves one step.

Pure functions, no bus: the master driver (:mod:`drivers.canopen.drive`) and the simulated drive
(:mod:`drivers.canopen.sim`) share these definitions, so both read the standard the same way.
"""

from __future__ import annotations

import enum

from drivers.base import DriveState, WantedState


class Cia402State(enum.Enum):
    """The states of the CiA 402 power drive state machine."""

    NOT_READY_TO_SWITCH_ON = "not ready to switch on"
    SWITCH_ON_DISABLED = "switch on disabled"
    READY_TO_SWITCH_ON = "ready to switch on"
    SWITCHED_ON = "switched on"
    OPERATION_ENABLED = "operation enabled"
    QUICK_STOP_ACTIVE = "quick stop active"
    FAULT_REACTION_ACTIVE = "fault reaction active"
    FAULT = "fault"


class AbortConnectionOption(enum.IntEnum):
    """0x6007 abort connection option code (CiA 402 part 2): what the drive does when its
    connection to the controller aborts (a heartbeat consumer timeout, bus-off, NMT leaving
    OPERATIONAL). Negative values are manufacturer-specific."""

    NO_ACTION = 0
    FAULT = 1  # "fault signal": to FAULT
    DISABLE_VOLTAGE = 2  # "disable voltage command": to SWITCH ON DISABLED, the motor free
    QUICK_STOP = 3  # "quick stop command": brakes on the quick stop ramp, then SWITCH ON DISABLED


class Controlword(enum.IntEnum):
    """Controlword commands (the bits that select a transition)."""

    DISABLE_VOLTAGE = 0x0000
    QUICK_STOP = 0x0002
    SHUTDOWN = 0x0006
    SWITCH_ON = 0x0007
    ENABLE_OPERATION = 0x000F
    FAULT_RESET = 0x0080


FAULT_RESET_BIT = 0x0080
TARGET_REACHED_BIT = 0x0400
REMOTE_BIT = 0x0200
VOLTAGE_ENABLED_BIT = 0x0010
HALT_BIT = 0x0100  # controlword bit 8: stop (profile modes, homing); no effect in cyclic modes
# Profile position mode (CiA 402 part 2, 0x6040 / 0x6041 "operation mode specific" bits).
NEW_SETPOINT_BIT = 0x0010  # controlword: a rising edge hands the drive 0x607A
CHANGE_SET_IMMEDIATELY_BIT = 0x0020  # controlword: the new set-point replaces the running one
SETPOINT_ACKNOWLEDGE_BIT = 0x1000  # statusword: the drive took the set-point
# Homing mode: controlword bit 4 starts homing (0 -> 1), holding it keeps homing going, 1 -> 0
# interrupts it; statusword bits 13 / 12 / 10 say how it stands (see HomingStatus).
HOMING_START_BIT = 0x0010
HOMING_ATTAINED_BIT = 0x1000
HOMING_ERROR_BIT = 0x2000
# Cyclic synchronous modes: no mode specific controlword bits; statusword bit 12 "the drive
# follows the command value" (0: the target is ignored), and in CSP bit 13 "following error".
DRIVE_FOLLOWS_COMMAND_BIT = 0x1000
FOLLOWING_ERROR_BIT = 0x2000

#: 0x6060 / 0x6061 values and their names in CiA 402 part 2 (0: no mode; -1 is shown by some
#: drives while a mode change is under way).
MODE_NAMES: dict[int, str] = {
    0: "no mode",
    1: "profile position",
    2: "velocity",
    3: "profile velocity",
    4: "profile torque",
    6: "homing",
    7: "interpolated position",
    8: "cyclic synchronous position",
    9: "cyclic synchronous velocity",
    10: "cyclic synchronous torque",
}


def describe_mode(number: int | None) -> str:
    """A 0x6061 value for a person: ``"8 (cyclic synchronous position)"``."""
    if number is None:
        return "unknown (0x6061 not mapped)"
    return f"{number} ({MODE_NAMES.get(number, 'manufacturer specific' if number < 0 else 'reserved')})"


class HomingStatus(enum.Enum):
    """Homing mode's statusword bits 13, 12, 10 (homing error, homing attained, target reached)."""

    IN_PROGRESS = "homing in progress"  # 0 0 0
    INTERRUPTED = "homing interrupted or not started"  # 0 0 1
    ATTAINED = "homing attained, target not reached"  # 0 1 0
    COMPLETED = "homing completed"  # 0 1 1
    ERROR_MOVING = "homing error, velocity not zero"  # 1 0 0
    ERROR_STOPPED = "homing error, velocity zero"  # 1 0 1


_HOMING_BITS = HOMING_ERROR_BIT | HOMING_ATTAINED_BIT | TARGET_REACHED_BIT
_HOMING_STATUS_OF_BITS: dict[int, HomingStatus] = {
    0x0000: HomingStatus.IN_PROGRESS,
    TARGET_REACHED_BIT: HomingStatus.INTERRUPTED,
    HOMING_ATTAINED_BIT: HomingStatus.ATTAINED,
    HOMING_ATTAINED_BIT | TARGET_REACHED_BIT: HomingStatus.COMPLETED,
    HOMING_ERROR_BIT: HomingStatus.ERROR_MOVING,
    HOMING_ERROR_BIT | TARGET_REACHED_BIT: HomingStatus.ERROR_STOPPED,
}
#: The statusword bits a drive in homing mode shows for each status.
STATUSWORD_BITS_OF_HOMING: dict[HomingStatus, int] = {
    status: bits for bits, status in _HOMING_STATUS_OF_BITS.items()
}


def homing_status(statusword: int) -> HomingStatus | None:
    """How homing stands by a statusword from homing mode; None for the reserved 1 1 x."""
    return _HOMING_STATUS_OF_BITS.get(statusword & _HOMING_BITS)

# (mask, value) pairs from the statusword table of CiA 402 part 2.
_STATUSWORD_PATTERNS: tuple[tuple[int, int, Cia402State], ...] = (
    (0x004F, 0x0000, Cia402State.NOT_READY_TO_SWITCH_ON),
    (0x004F, 0x0040, Cia402State.SWITCH_ON_DISABLED),
    (0x006F, 0x0021, Cia402State.READY_TO_SWITCH_ON),
    (0x006F, 0x0023, Cia402State.SWITCHED_ON),
    (0x006F, 0x0027, Cia402State.OPERATION_ENABLED),
    (0x006F, 0x0007, Cia402State.QUICK_STOP_ACTIVE),
    (0x004F, 0x000F, Cia402State.FAULT_REACTION_ACTIVE),
    (0x004F, 0x0008, Cia402State.FAULT),
)

#: The statusword a drive shows in each state (state bits only; remote and voltage bits added by
#: the simulated drive).
STATUSWORD_OF_STATE: dict[Cia402State, int] = {
    Cia402State.NOT_READY_TO_SWITCH_ON: 0x0000,
    Cia402State.SWITCH_ON_DISABLED: 0x0040,
    Cia402State.READY_TO_SWITCH_ON: 0x0021,
    Cia402State.SWITCHED_ON: 0x0023,
    Cia402State.OPERATION_ENABLED: 0x0027,
    Cia402State.QUICK_STOP_ACTIVE: 0x0007,
    Cia402State.FAULT_REACTION_ACTIVE: 0x000F,
    Cia402State.FAULT: 0x0008,
}


def decode_statusword(statusword: int) -> Cia402State | None:
    """The CiA 402 state a statusword shows, or None for a pattern the standard does not define."""
    for mask, value, state in _STATUSWORD_PATTERNS:
        if statusword & mask == value:
            return state
    return None


#: Statusword flags named in every mode (CiA 402 part 2, 0x6041); bits 0-3, 5 and 6 make the state.
STATUSWORD_FLAG_NAMES: dict[int, str] = {
    4: "voltage enabled",
    7: "warning",
    8: "manufacturer specific bit 8",
    9: "remote",
    11: "internal limit active",
    14: "manufacturer specific bit 14",
    15: "manufacturer specific bit 15",
}
#: The statusword's operation mode specific bits (10, 12, 13) per 0x6061 value; "" is reserved.
#: Homing mode's three bits are read together (:class:`HomingStatus`).
STATUSWORD_MODE_BIT_NAMES: dict[int, dict[int, str]] = {
    1: {10: "target reached", 12: "set-point acknowledge", 13: "following error"},
    3: {10: "target reached", 12: "speed zero", 13: "max slippage error"},
    4: {10: "target reached", 12: "", 13: ""},
    8: {10: "", 12: "drive follows the command value", 13: "following error"},
    9: {10: "", 12: "drive follows the command value", 13: ""},
    10: {10: "", 12: "drive follows the command value", 13: ""},
}
#: Controlword bits beside the command, named in every mode (0x6040).
CONTROLWORD_FLAG_NAMES: dict[int, str] = {
    8: "halt",
    10: "reserved bit 10",
    **{bit: f"manufacturer specific bit {bit}" for bit in range(11, 16)},
}
#: The controlword's operation mode specific bits (4, 5, 6, 9) per 0x6060 value; "" is reserved.
CONTROLWORD_MODE_BIT_NAMES: dict[int, dict[int, str]] = {
    1: {4: "new set-point", 5: "change set immediately", 6: "relative", 9: "change on set-point"},
    6: {4: "homing operation start", 5: "", 6: "", 9: ""},
    **{mode: {4: "", 5: "", 6: "", 9: ""} for mode in (3, 4, 8, 9, 10)},
}
_CONTROLWORD_MODE_BITS = (4, 5, 6, 9)
_STATUSWORD_MODE_BITS = (10, 12, 13)
_HOMING_MODE = 6  # the 0x6060 / 0x6061 value of homing mode


def _mode_bit_name(names: dict[int, dict[int, str]] | None, mode: int | None, bit: int) -> str:
    known = names.get(mode) if names is not None and mode is not None else None
    name = known.get(bit) if known is not None else None
    if name:
        return name
    return f"{'reserved' if name == '' else 'operation mode specific'} bit {bit}"


def describe_statusword(statusword: int, mode: int | None) -> str:
    """A statusword for a person: its state and the flags it sets, read for ``mode`` (0x6061).

    ``"operation enabled (voltage enabled, remote, target reached, set-point acknowledge)"``. The
    mode specific bits are named for the mode (homing's three as its :class:`HomingStatus`); with
    no mode known (None, or -1 while a change runs) they are "operation mode specific bit N".
    """
    state = decode_statusword(statusword)
    name = state.value if state is not None else f"no CiA 402 state (state bits 0x{statusword & 0x6F:02X})"
    flags = []
    for bit in range(4, 16):
        if bit in (5, 6) or not statusword >> bit & 1:
            continue  # 5 and 6 belong to the state
        if bit not in _STATUSWORD_MODE_BITS:
            flags.append(STATUSWORD_FLAG_NAMES[bit])
        elif mode != _HOMING_MODE:
            flags.append(_mode_bit_name(STATUSWORD_MODE_BIT_NAMES, mode, bit))
    if mode == _HOMING_MODE:
        status = homing_status(statusword)
        flags.append(status.value if status is not None else "homing status reserved: bits 12 and 13 both set")
    return f"{name} ({', '.join(flags)})" if flags else name


def controlword_command(controlword: int) -> str:
    """The command a controlword gives (bits 0-3 and 7, CiA 402 part 2's table)."""
    if controlword & FAULT_RESET_BIT:
        return "fault reset"  # taken on the rising edge of bit 7, whatever the other bits say
    if not controlword & 0x0002:
        return "disable voltage"
    if not controlword & 0x0004:
        return "quick stop"
    if not controlword & 0x0001:
        return "shutdown"
    if not controlword & 0x0008:
        return "switch on"  # also "disable operation" from OPERATION ENABLED
    return "enable operation"


def describe_controlword(controlword: int, mode: int | None) -> str:
    """A controlword for a person: its command and the other bits it sets, read for ``mode`` (0x6060).

    ``"enable operation (new set-point, change set immediately)"``.
    """
    flags = []
    for bit in range(4, 16):
        if bit == 7 or not controlword >> bit & 1:
            continue
        if bit in _CONTROLWORD_MODE_BITS:
            flags.append(_mode_bit_name(CONTROLWORD_MODE_BIT_NAMES, mode, bit))
        else:
            flags.append(CONTROLWORD_FLAG_NAMES[bit])
    command = controlword_command(controlword)
    return f"{command} ({', '.join(flags)})" if flags else command


def next_controlword(
    state: Cia402State | None, wanted: WantedState, reset_fault: bool, previous: int
) -> int:
    """The controlword that moves a drive in ``state`` one transition toward ``wanted``.

    ``reset_fault`` asks for a fault reset; it is sent as a rising edge of bit 7, so when the
    ``previous`` controlword already had bit 7 set this returns a controlword with it clear first.
    """
    if state in (Cia402State.FAULT, Cia402State.FAULT_REACTION_ACTIVE):
        if reset_fault and state is Cia402State.FAULT and not previous & FAULT_RESET_BIT:
            return Controlword.FAULT_RESET
        return Controlword.DISABLE_VOLTAGE
    if state is None or state is Cia402State.NOT_READY_TO_SWITCH_ON:
        return Controlword.DISABLE_VOLTAGE
    if wanted is WantedState.QUICK_STOP:
        return Controlword.QUICK_STOP
    if wanted is WantedState.DISABLED:
        if state is Cia402State.QUICK_STOP_ACTIVE:
            return Controlword.DISABLE_VOLTAGE
        return Controlword.SHUTDOWN
    # wanted ENABLED
    if state is Cia402State.SWITCH_ON_DISABLED:
        return Controlword.SHUTDOWN
    if state is Cia402State.READY_TO_SWITCH_ON:
        return Controlword.SWITCH_ON
    if state is Cia402State.QUICK_STOP_ACTIVE:
        # Transition 12 (to SWITCH ON DISABLED) exists on every drive; 16 is optional.
        return Controlword.DISABLE_VOLTAGE
    return Controlword.ENABLE_OPERATION


def reduce_state(state: Cia402State | None, wanted: WantedState) -> DriveState:
    """The :class:`DriveState` a host sees for a CiA 402 state and what it asked for."""
    if state in (Cia402State.FAULT, Cia402State.FAULT_REACTION_ACTIVE):
        return DriveState.FAULT
    if state is Cia402State.OPERATION_ENABLED:
        return DriveState.ENABLED
    if state is Cia402State.QUICK_STOP_ACTIVE:
        return DriveState.QUICK_STOP
    if wanted is WantedState.ENABLED:
        return DriveState.ENABLING
    return DriveState.DISABLED


def transition(
    state: Cia402State, controlword: int, previous_controlword: int, reset_on_level: bool = False
) -> Cia402State:
    """Where a drive in ``state`` goes on ``controlword`` (the drive's side of the machine).

    A fault is reset by a rising edge of bit 7, as the standard says; ``reset_on_level`` is a
    drive that also takes bit 7 held high as a reset.
    """
    if state is Cia402State.FAULT:
        reset = controlword & FAULT_RESET_BIT and (
            reset_on_level or not previous_controlword & FAULT_RESET_BIT
        )
        return Cia402State.SWITCH_ON_DISABLED if reset else state
    if state in (Cia402State.FAULT_REACTION_ACTIVE, Cia402State.NOT_READY_TO_SWITCH_ON):
        return state
    if not controlword & 0x0002:  # disable voltage
        return Cia402State.SWITCH_ON_DISABLED
    if controlword & 0x0006 == 0x0002:  # quick stop
        if state is Cia402State.OPERATION_ENABLED:
            return Cia402State.QUICK_STOP_ACTIVE
        if state is Cia402State.QUICK_STOP_ACTIVE:
            return state
        return Cia402State.SWITCH_ON_DISABLED
    if controlword & 0x0007 == 0x0006:  # shutdown, x110: bit 3 is irrelevant
        if state in (
            Cia402State.SWITCH_ON_DISABLED,
            Cia402State.SWITCHED_ON,
            Cia402State.OPERATION_ENABLED,
        ):
            return Cia402State.READY_TO_SWITCH_ON
        return state
    command = controlword & 0x000F  # x111 is left: switch on (0111) or enable operation (1111)
    if command == Controlword.SWITCH_ON:  # also "disable operation" (transition 5)
        if state in (Cia402State.READY_TO_SWITCH_ON, Cia402State.OPERATION_ENABLED):
            return Cia402State.SWITCHED_ON
        return state
    if command == Controlword.ENABLE_OPERATION:
        if state in (Cia402State.SWITCHED_ON, Cia402State.QUICK_STOP_ACTIVE):
            return Cia402State.OPERATION_ENABLED
        if state is Cia402State.READY_TO_SWITCH_ON:
            # "Switch on + enable operation": transition 3, then 4 on its own.
            return Cia402State.OPERATION_ENABLED
        return state
    return state
