"""A CiA 402 drive in profile velocity (or position / torque) mode, driven tick by tick over PDOs.

``open()`` (may block): the identity check, NMT reset communication, wait for the boot-up (else
:class:`~drivers.base.DriveNotFoundError` naming the node), SDO configuration (producer heartbeat
0x1017, consumer heartbeat 0x1016 on the controller, mode 0x6060, RPDO 0x6040 + 0x60FF (+ 0x6060),
TPDO 0x6041 + 0x606C (+ 0x6061), both synchronous), NMT start.

Identity: before anything is written to it, the node's device type 0x1000 is read over SDO; a
device whose profile (the low 16 bits) is not 402 is refused with
:class:`~drivers.canopen.network.WrongDeviceError` ("node 5 is not a CiA 402 drive (device type
0x00030191: device profile 401; ...)"), and so is one whose 0x1018 vendor-ID / product code differ from
``vendor_id`` / ``product_code`` when the settings give them. When the node answers SDO at
``open()`` this happens before the NMT reset, so a wrong device is not touched at all; else right
after its boot-up. Recoveries check it again (a replaced device is refused too).

Per tick (see :mod:`drivers.canopen.network` for the order across drives): ``read()`` takes the
latest TPDO, the supervision verdict and queued EMCYs, with no bus access; ``write()`` sends one
RPDO whose controlword moves the CiA 402 machine one step toward the wanted state; the network's
``send_sync()`` follows. Nothing in ``read()``/``write()`` waits on the bus.

Supervision is the network's (:class:`~drivers.canopen.network.NodeSupervisor`): the drive is lost
when it sent a boot-up, when a heartbeat says it left OPERATIONAL (an NMT STOP or ENTER
PRE-OPERATIONAL from anyone, or the drive dropping to PRE-OPERATIONAL on its own), when no
heartbeat came for ``heartbeat_timeout`` (1.5 periods by default, so a lost drive is seen within
two), or when its TPDO did not answer ``tpdo_timeout_syncs`` SYNCs in a row (3 by default; the
first TPDO after a start has as many SYNCs to come; a host that stops sending SYNC is owed no TPDO,
so its own pause is no loss). A lost drive is OFFLINE with the reason in ``diagnostics()``, its
commands are forgotten (velocity zero, wanted state DISABLED), ``actual_velocity`` (and torque)
read 0 rather than old feedback, and while OFFLINE ``write()`` sends DISABLE VOLTAGE with velocity
zero. Once it is heard again, a background thread resets its communication, checks its identity,
configures and starts it again (retried every ``recovery_retry_s``; repeated failures are logged
once when they start and once when they end); it comes back DISABLED and is enabled again only
when the host asks. A drive lost by a change of NMT state without a boot-up (another master's
STOP or ENTER PRE-OPERATIONAL: a safety controller, a service tool; or the drive on its own) is
somebody's decision: it is held, OFFLINE, until the host calls ``reset_fault()`` (unless the
network's ``sole_nmt_master`` says this controller is the only master). So feedback is at most ``tpdo_timeout_syncs`` SYNC periods old while the drive
is not OFFLINE.

EMCY: an EMCY becomes the :class:`~drivers.base.DriveFault` (code and text) shown while the drive
is in FAULT. EMCYs are logged as one fault episode per drive (the first at WARNING, the rest
counted), ended by an "error reset" EMCY or by the drive leaving FAULT. Send errors are swallowed
and counted (see the network module): they never raise out of ``write()``.

Modes (``mode_of_operation``): velocity is the default and the path described above. In profile
position mode the RPDO carries 0x607A instead of 0x60FF and the TPDO 0x6064 instead of 0x606C; a
new target goes to the drive through the set-point handshake (controlword bit 4 up, wait for
statusword bit 12, bit 4 down), one step per ``write()``. In profile torque mode they carry 0x6071
and 0x6077 (per mille of rated torque). In both, velocity actual 0x606C goes on the next TPDO
(``tpdo_number + 1``) when the EDS has it, so ``actual_velocity`` stays available.

Cyclic synchronous modes (8 position, 9 velocity, 10 torque) carry the same objects as their
profile twins, but the target is the set-point of this SYNC period: the cart sets one every tick
(``set_target_position`` / ``set_velocity`` / ``set_target_torque``), ``write()`` sends it with
the controlword (no mode specific bits), and the network's ``send_sync()`` is the drive's clock.
``open()`` writes the interpolation time period 0x60C2 from ``cycle_period_ms`` (the loop's
interval), and ``read()`` warns once when the SYNC period measured on the bus differs from it by
more than 20 %. A drive that gets no target for a few SYNCs (or no SYNC) faults on its own, as
real ones do: the cart sees FAULT with the drive's EMCY. While the drive is not OPERATION ENABLED,
and until a target is set, the RPDO of cyclic position mode carries the drive's actual position, so
the drive starts where it is. Cyclic velocity mode also maps position actual 0x6064 on the next
TPDO (the host closes position loops in cyclic modes).

Positions are unwrapped: 0x6064 is 32 bits and wraps over a long run; :attr:`actual_position` is
continuous across the wrap (a Python int), and a cyclic position target may be any int (it goes out
wrapped, as the drive counts). Profile position targets are absolute 32-bit drive positions.
With a ``units`` table, positions and velocities are also available in radians / metres and rad/s /
m/s of the driven output (``set_velocity_mps``, ``actual_position_rad``, ...).

Mode switches at run time (:meth:`set_mode`, between modes whose PDOs carry the same objects,
e.g. velocity and cyclic velocity) and homing (:meth:`start_homing`) are stepped by
``write()``/``read()``, never waiting: the halt bit is cleared first (some drives refuse a change
while halted), 0x6060 goes out in the RPDO, and the switch is done once 0x6061 shows the new mode
(-1 or 0 shown meanwhile are waited out), else given up after ``mode_switch_timeout_s``: then the
old mode is asked for again, the drive disabled and :attr:`last_error` says why. Homing runs the
configured ``homing_method`` in mode 6 (controlword bit 4 held up; statusword bits 10/12/13 read
by the standard's table) and comes back to the operating mode; :attr:`homing_attained`,
:attr:`homing_error`, :attr:`homing_in_progress` tell how it went, bounded by ``homing_timeout_s``.

Objects are looked up by index only, so any CiA 402 EDS with the standard objects works.
"""

from __future__ import annotations

import collections
import logging
import math
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import canopen
from canopen import objectdictionary as od_types

from drivers.base import (
    CommandedDrive,
    OperatingMode,
    DriveFault,
    DriveNotFoundError,
    DriverError,
    DriveState,
    FaultEpisode,
    WantedState,
    WrongModeError,
)
from drivers.canopen.cia402 import (
    CHANGE_SET_IMMEDIATELY_BIT,
    HALT_BIT,
    HOMING_START_BIT,
    MODE_NAMES,
    NEW_SETPOINT_BIT,
    SETPOINT_ACKNOWLEDGE_BIT,
    TARGET_REACHED_BIT,
    Cia402State,
    Controlword,
    HomingStatus,
    decode_statusword,
    describe_controlword,
    describe_mode,
    describe_statusword,
    homing_status,
    next_controlword,
    reduce_state,
)
from drivers.canopen.network import (
    DEVICE_TYPE,
    NMT_OPERATIONAL_STATE,
    NMT_PRE_OPERATIONAL,
    NMT_START,
    CanOpenNetwork,
    EmergencyMessage,
    NodeSupervisor,
    PdoFrame,
    WrongDeviceError,
    check_vendor_and_product,
    configure_pdo,
    described_nmt_state,
    pdo_entry,
    read_unsigned32,
    reset_communication,
    sdo_download,
)
from drivers.canopen.settings import (
    HOMING_METHOD_NAMES,
    HOMING_MODE,
    MODE_OF_NUMBER,
    NUMBER_OF_MODE_NAME,
    Cia402DriveSettings,
    Cia402Mode,
    interpolation_time_period,
)
from drivers.units import ScaledMotion, UnitsError  # noqa: F401 - UnitsError: the scaled API's error, importable here

logger = logging.getLogger("ladder.drivers.canopen.drive")

CONTROLWORD = 0x6040
STATUSWORD = 0x6041
MODES_OF_OPERATION = 0x6060
MODES_OF_OPERATION_DISPLAY = 0x6061
POSITION_ACTUAL = 0x6064
VELOCITY_ACTUAL = 0x606C
TARGET_TORQUE = 0x6071
TORQUE_ACTUAL = 0x6077
TARGET_POSITION = 0x607A
HOME_OFFSET = 0x607C
HOMING_METHOD = 0x6098
HOMING_SPEEDS = 0x6099
HOMING_ACCELERATION = 0x609A
INTERPOLATION_TIME_PERIOD = 0x60C2
TARGET_VELOCITY = 0x60FF
CONSUMER_HEARTBEAT = 0x1016
PRODUCER_HEARTBEAT = 0x1017
ABORT_CONNECTION_OPTION = 0x6007
CIA402_PROFILE = 402  # the device profile number in the low 16 bits of 0x1000
REQUIRED_OBJECTS = (CONTROLWORD, STATUSWORD, TARGET_VELOCITY, VELOCITY_ACTUAL, PRODUCER_HEARTBEAT)
_POSITION_OBJECTS = (CONTROLWORD, STATUSWORD, TARGET_POSITION, POSITION_ACTUAL, MODES_OF_OPERATION, PRODUCER_HEARTBEAT)
_TORQUE_OBJECTS = (CONTROLWORD, STATUSWORD, TARGET_TORQUE, TORQUE_ACTUAL, MODES_OF_OPERATION, PRODUCER_HEARTBEAT)
_CYCLIC_OBJECTS = (MODES_OF_OPERATION, INTERPOLATION_TIME_PERIOD)

#: Per mode: the RPDO's target object, the TPDO's actual-value object, the objects the EDS must have.
MODE_OBJECTS: dict[Cia402Mode, tuple[int, int, tuple[int, ...]]] = {
    Cia402Mode.PROFILE_VELOCITY: (TARGET_VELOCITY, VELOCITY_ACTUAL, REQUIRED_OBJECTS),
    Cia402Mode.PROFILE_POSITION: (TARGET_POSITION, POSITION_ACTUAL, _POSITION_OBJECTS),
    Cia402Mode.PROFILE_TORQUE: (TARGET_TORQUE, TORQUE_ACTUAL, _TORQUE_OBJECTS),
    Cia402Mode.CYCLIC_VELOCITY: (TARGET_VELOCITY, VELOCITY_ACTUAL, REQUIRED_OBJECTS + _CYCLIC_OBJECTS),
    Cia402Mode.CYCLIC_POSITION: (TARGET_POSITION, POSITION_ACTUAL, _POSITION_OBJECTS + _CYCLIC_OBJECTS),
    Cia402Mode.CYCLIC_TORQUE: (TARGET_TORQUE, TORQUE_ACTUAL, _TORQUE_OBJECTS + _CYCLIC_OBJECTS),
}
#: The object each homing setting is written to (checked in the EDS when the setting is given).
HOMING_OBJECTS = {
    "homing_method": HOMING_METHOD,
    "homing_speeds": HOMING_SPEEDS,
    "homing_acceleration": HOMING_ACCELERATION,
    "home_offset": HOME_OFFSET,
}
#: The keys of :meth:`Cia402Drive.diagnostics` a dashboard shows first, in order (those that say
#: why the drive is not running only when they are set).
DIAGNOSTICS_SUMMARY = (
    "state", "fault", "cia402_state", "statusword", "nmt_state", "offline_reason", "last_loss_reason",
    "last_error", "mode", "last_emcy",
)
#: A SYNC period measured on the bus this far (as a share) from ``cycle_period_ms`` is warned of.
CYCLE_PERIOD_TOLERANCE = 0.2

_INTEGER_RANGES = {
    "b": (-0x80, 0x7F), "h": (-0x8000, 0x7FFF), "i": (-0x8000_0000, 0x7FFF_FFFF),
    "B": (0, 0xFF), "H": (0, 0xFFFF), "I": (0, 0xFFFF_FFFF),
}


@dataclass
class _ModeSwitch:
    """A mode change under way: clear halt, send 0x6060, wait for 0x6061 (see the module doc)."""

    number: int  # the 0x6060 value asked for
    previous: int  # the one sent before (asked for again if the switch is given up)
    done: Callable[[str | None], None] | None = None  # called with None once shown, or why it was given up
    sent_at: float | None = None  # when 0x6060 went out with the new value


@dataclass
class _HomingRun:
    """One homing started by :meth:`Cia402Drive.start_homing`, stepped by ``write()``/``read()``."""

    deadline: float
    phase: str = "switching in"  # then "starting", "running", "switching out"
    edge_sync: int | None = None  # SYNCs sent when the RPDO with bit 4 up went out
    seen_in_progress: bool = False
    status: HomingStatus | None = None  # the last fresh homing status read

_STRUCT_CODES = {
    od_types.INTEGER8: "b",
    od_types.INTEGER16: "h",
    od_types.INTEGER32: "i",
    od_types.UNSIGNED8: "B",
    od_types.UNSIGNED16: "H",
    od_types.UNSIGNED32: "I",
}


def _described_mode(number: int | None) -> dict[str, Any]:
    """A 0x6060 / 0x6061 value as a described value: ``{"value": 1, "text": "profile position"}``."""
    if number is None:
        return {"value": None, "text": describe_mode(None)}
    return {"value": number, "text": MODE_NAMES.get(number) or describe_mode(number)}


def load_object_dictionary(path: str, node_id: int, who: str) -> canopen.ObjectDictionary:
    """Read an EDS; a :class:`DriverError` naming ``who`` and the file when it cannot."""
    try:
        return canopen.import_od(path, node_id)
    except Exception as error:  # noqa: BLE001 - the EDS parser raises many types
        raise DriverError(f"{who}: EDS file {path!r} could not be read: {error}") from error


def struct_code(object_dictionary: canopen.ObjectDictionary, index: int, who: str) -> str:
    """The struct format character of a mappable object, or a clear error."""
    variable = object_dictionary[index]
    code = _STRUCT_CODES.get(getattr(variable, "data_type", None))
    if code is None:
        raise DriverError(f"{who}: object 0x{index:04X} has a data type that cannot be mapped")
    return code


class Cia402Drive(ScaledMotion, CommandedDrive):
    """A CiA 402 drive on a :class:`CanOpenNetwork` (implements :class:`Drive`).

    Velocity mode by default; position and torque modes (profile and cyclic synchronous) add
    :meth:`set_target_position`, :meth:`set_target_torque`, :attr:`actual_position`,
    :attr:`actual_torque` and :attr:`target_reached`, each refused with :class:`WrongModeError`
    in a mode whose PDOs do not carry it. :meth:`set_mode` switches between modes of one family,
    :meth:`start_homing` homes the drive, :meth:`set_halt` sets the halt bit; the ``units`` table
    gives the scaled API (``*_rad``, ``*_m``, ``*_radps``, ``*_mps``).
    """

    _logger = logger

    def __init__(self, network: CanOpenNetwork, settings: Cia402DriveSettings) -> None:
        super().__init__()
        self.network = network
        self.settings = settings
        self.name = settings.display_name
        self._who = f"CiA 402 drive '{self.name}' (node {settings.node_id})"
        try:
            self._mode = settings.cia402_mode
        except ValueError as error:
            raise DriverError(f"{self._who}: mode_of_operation: {error}") from None
        self._interpolation: tuple[int, int] | None = None  # 0x60C2 (value, index)
        self._cycle_period_s: float | None = None
        if settings.cycle_period_ms is not None:
            try:
                self._interpolation = interpolation_time_period(settings.cycle_period_ms / 1000.0)
            except ValueError as error:
                raise DriverError(f"{self._who}: cycle_period_ms: {error}") from None
            self._cycle_period_s = settings.cycle_period_ms / 1000.0
        elif self._mode.cyclic:
            raise DriverError(
                f"{self._who}: cycle_period_ms is needed in mode_of_operation "
                f"{settings.mode_of_operation!r} (cyclic synchronous): the loop's interval_ms"
            )
        self._family = self._mode.family
        self._target_object, self._actual_object, self._required_objects = MODE_OBJECTS[self._mode]
        # The standard's data type until open() reads the EDS's (0x6071 is INTEGER16).
        self._target_range = _INTEGER_RANGES["h" if self._family is OperatingMode.TORQUE else "i"]
        self._actual_value = 0  # the mode's actual value (velocity, position or torque), native units
        self._position_command: int | None = None  # None: hold where the drive is
        self._setpoint_new = False  # a target position waits for its rising edge of bit 4
        self._setpoint_in_flight: int | None = None  # sent with bit 4 up, not yet acknowledged
        self._acknowledged_position: int | None = None
        self._torque_command = 0
        self._halted = False
        # Position actual, unwrapped: the last raw 0x6064 and the continuous count built from it.
        self._position_raw: int | None = None
        self._position = 0
        self._position_modulus = 2**32
        self._position_mapped = self._family is OperatingMode.POSITION
        # The second TPDO: velocity actual beside position/torque, position actual beside cyclic
        # velocity (none in profile velocity mode).
        self._second_object: int | None = None
        self._second_tpdo: struct.Struct | None = None
        self._latest_second_tpdo: tuple[bytes, float] | None = None
        self._mode_number_sent = self._mode.number  # what the RPDO's 0x6060 carries
        self._switch: _ModeSwitch | None = None
        self._homing: _HomingRun | None = None
        self._homing_result: str | None = None  # "attained" / "error" of the last homing
        self._last_error: str | None = None
        self._checked_sync_period: float | None = None
        self._cycle_mismatch = FaultEpisode(logger, self._who, "SYNC period differs from cycle_period_ms")
        self._use_units(settings.units)
        self._node: canopen.RemoteNode | None = None
        self._watch: Any = None
        self._supervisor: NodeSupervisor | None = None
        self._opened = False
        self._abort_option_missing_said = False  # said once per drive, not at each recovery
        self._closing = False
        self._online = False
        self._online_since = 0.0
        self._rpdo: struct.Struct | None = None
        self._rpdo_frame: PdoFrame | None = None  # the RPDO's message, made once at open()
        # The TPDOs read() took in last (each decoded once, not every tick until the next comes).
        self._decoded_tpdo: tuple[bytes, float] | None = None
        self._decoded_second_tpdo: tuple[bytes, float] | None = None
        self._rpdo_has_mode = False
        self._tpdo: struct.Struct | None = None
        self._tpdo_has_mode = False
        self._latest_tpdo: tuple[bytes, float] | None = None
        self._tpdo_received = threading.Event()
        self._last_controlword = int(Controlword.DISABLE_VOLTAGE)
        self._cia402_state: Cia402State | None = None
        self._statusword: int | None = None
        self._mode_display: int | None = None
        self._actual_rpm = 0.0
        self._state = DriveState.OFFLINE
        self._fault: DriveFault | None = None
        self._last_emergency: EmergencyMessage | None = None
        self._emergency_history: collections.deque[EmergencyMessage] = collections.deque(maxlen=8)
        self._stats = collections.Counter[str]()
        self._offline_reason: str | None = "not opened"

    # -- opening and closing ----------------------------------------------------------------

    def open(self) -> None:
        """Boot, configure and start the drive; blocks up to a few boot/SDO timeouts."""
        if self._opened:
            return
        settings = self.settings
        self.network.open()
        object_dictionary = load_object_dictionary(settings.eds, settings.node_id, self._who)
        self._check_objects(object_dictionary)
        self._build_pdo_layouts(object_dictionary)
        node = self.network.remote_node(settings.node_id, object_dictionary)
        node.sdo.RESPONSE_TIMEOUT = settings.sdo_timeout_s
        node.sdo.MAX_RETRIES = settings.sdo_tries  # the library counts tries, not retries
        self._node = node
        self._watch = self.network.watch(settings.node_id, self._who)
        if self._supervisor is None:  # subscribed once, also when opened again after close()
            self.network.subscribe(self._tpdo_cob_id, self._on_tpdo, f"TPDO of {self.name}")
            if self._second_tpdo is not None:
                self.network.subscribe(
                    self._second_tpdo_cob_id, self._on_second_tpdo, f"second TPDO of {self.name}"
                )
        self._closing = False
        self._boot_and_configure()
        supervisor = self.network.supervise(
            settings.node_id,
            who=self._who,
            timeout_s=settings.heartbeat_timeout_s,
            on_change=self._on_supervision,
            recover=self._boot_and_configure,
            retry_s=settings.recovery_retry_s,
            log_transitions=False,  # _drive_lost and _on_supervision log them
            hold_state_changes=not self.network.settings.sole_nmt_master,
        )
        supervisor.start()
        self._supervisor = supervisor
        self._online = True
        self._online_since = time.monotonic()
        self._offline_reason = None
        self._mode_number_sent = self._mode.number
        self._position_raw = None
        self._opened = True
        logger.info("%s open on %s", self._who, self.network.description)

    def _check_objects(self, object_dictionary: canopen.ObjectDictionary) -> None:
        missing = [index for index in self._required_objects if index not in object_dictionary]
        pdo = [
            0x1400 + self.settings.rpdo_number - 1,
            0x1600 + self.settings.rpdo_number - 1,
            0x1800 + self.settings.tpdo_number - 1,
            0x1A00 + self.settings.tpdo_number - 1,
        ]
        missing += [index for index in pdo if index not in object_dictionary]
        if missing:
            names = ", ".join(f"0x{index:04X}" for index in missing)
            raise DriverError(
                f"{self._who}: EDS {self.settings.eds!r} lacks required object(s) {names}"
                f" for {self._mode.value} mode"
            )
        for key, index in HOMING_OBJECTS.items():
            if getattr(self.settings, key) is not None and index not in object_dictionary:
                raise DriverError(
                    f"{self._who}: EDS {self.settings.eds!r} lacks 0x{index:04X}, which {key} is written to"
                )

    def _build_pdo_layouts(self, object_dictionary: canopen.ObjectDictionary) -> None:
        who = self._who
        self._rpdo_has_mode = MODES_OF_OPERATION in object_dictionary
        self._tpdo_has_mode = MODES_OF_OPERATION_DISPLAY in object_dictionary
        rpdo_objects = [CONTROLWORD, self._target_object] + (
            [MODES_OF_OPERATION] if self._rpdo_has_mode else []
        )
        tpdo_objects = [STATUSWORD, self._actual_object] + (
            [MODES_OF_OPERATION_DISPLAY] if self._tpdo_has_mode else []
        )
        self._target_range = _INTEGER_RANGES[struct_code(object_dictionary, self._target_object, who)]
        if self._family is OperatingMode.VELOCITY:
            second = POSITION_ACTUAL if self._mode is Cia402Mode.CYCLIC_VELOCITY else None
        else:
            second = VELOCITY_ACTUAL
        number = self.settings.tpdo_number + 1
        if (
            second is not None
            and number <= 4
            and second in object_dictionary
            and 0x1800 + number - 1 in object_dictionary
            and 0x1A00 + number - 1 in object_dictionary
        ):
            self._second_object = second
            self._second_tpdo = struct.Struct("<" + struct_code(object_dictionary, second, who))
        self._position_mapped = self._family is OperatingMode.POSITION or self._second_object == POSITION_ACTUAL
        if self._position_mapped:
            self._position_modulus = 1 << (8 * struct.calcsize(struct_code(object_dictionary, POSITION_ACTUAL, who)))
        self._rpdo_entries = [pdo_entry(object_dictionary, index) for index in rpdo_objects]
        self._tpdo_entries = [pdo_entry(object_dictionary, index) for index in tpdo_objects]
        self._rpdo = struct.Struct(
            "<" + "".join(struct_code(object_dictionary, index, who) for index in rpdo_objects)
        )
        self._rpdo_frame = self.network.pdo_frame(self._rpdo_cob_id, self._rpdo)
        self._tpdo = struct.Struct(
            "<" + "".join(struct_code(object_dictionary, index, who) for index in tpdo_objects)
        )
        self._object_dictionary = object_dictionary

    @property
    def _rpdo_cob_id(self) -> int:
        return 0x200 + 0x100 * (self.settings.rpdo_number - 1) + self.settings.node_id

    @property
    def _tpdo_cob_id(self) -> int:
        return 0x180 + 0x100 * (self.settings.tpdo_number - 1) + self.settings.node_id

    @property
    def _second_tpdo_cob_id(self) -> int:
        return 0x180 + 0x100 * self.settings.tpdo_number + self.settings.node_id

    def _boot_and_configure(self) -> None:
        """Identify, reset communication, wait for boot-up, configure, start; blocks (never in a tick)."""
        settings = self.settings
        watch = self._watch
        if not reset_communication(
            self.network, self._node, watch, settings.boot_timeout_s, self._check_identity
        ):
            raise DriveNotFoundError(
                f"{self._who} on {self.network.description} sent no boot-up within "
                f"{settings.boot_timeout_s:g} s of an NMT reset (not powered, wrong node id "
                f"or bus?)"
            )
        self._configure()
        if self._closing:
            raise DriverError(f"{self._who}: closed while being configured; not started")
        deadline = time.monotonic() + max(settings.boot_timeout_s, 3 * settings.heartbeat_period_ms / 1000)
        self.network.send_nmt(NMT_START, settings.node_id)
        while watch.nmt_state != NMT_OPERATIONAL_STATE:
            remaining = deadline - time.monotonic()
            watch.heartbeat_seen.clear()
            if remaining <= 0 or not watch.heartbeat_seen.wait(remaining):
                if watch.nmt_state == NMT_OPERATIONAL_STATE:
                    break
                raise DriverError(
                    f"{self._who}: no heartbeat in OPERATIONAL after NMT start "
                    f"(last NMT state {watch.nmt_state})"
                )

    def _check_identity(self) -> None:
        """Refuse a node that is not a CiA 402 drive, or not the configured vendor / product."""
        who = f"{self._who} on {self.network.description}"
        device_type = read_unsigned32(self._node, DEVICE_TYPE, 0, who)
        profile = device_type & 0xFFFF
        if profile != CIA402_PROFILE:
            raise WrongDeviceError(
                f"{who}: node {self.settings.node_id} is not a CiA 402 drive (device type "
                f"0x{device_type:08X}: device profile {profile}; a CiA 402 drive has 402 = 0x0192 "
                f"in the low 16 bits of 0x1000)"
            )
        check_vendor_and_product(self._node, who, self.settings.vendor_id, self.settings.product_code)

    def _configure(self) -> None:
        settings = self.settings
        node = self._node
        who = self._who
        object_dictionary = self._object_dictionary
        sdo_download(node, PRODUCER_HEARTBEAT, 0, struct.pack("<H", settings.heartbeat_period_ms), who)
        controller = self.network.settings
        if (
            CONSUMER_HEARTBEAT in object_dictionary
            and settings.controller_heartbeat_timeout_ms
            and controller.controller_heartbeat_ms
        ):
            entry = controller.controller_node_id << 16 | settings.controller_heartbeat_timeout_ms
            sdo_download(node, CONSUMER_HEARTBEAT, 1, struct.pack("<I", entry), who)
        elif settings.controller_heartbeat_timeout_ms:
            logger.info("%s: no consumer heartbeat (0x1016) set; the drive will not watch us", who)
        if ABORT_CONNECTION_OPTION in object_dictionary:
            sdo_download(node, ABORT_CONNECTION_OPTION, 0, struct.pack("<h", settings.abort_connection_code), who)
        elif not self._abort_option_missing_said:
            self._abort_option_missing_said = True
            logger.warning("%s: its EDS has no 0x6007 (abort connection option code): what the drive does "
                           "when it stops hearing this controller is its own default", who)
        if self._interpolation is not None and INTERPOLATION_TIME_PERIOD in object_dictionary:
            value, index = self._interpolation
            sdo_download(node, INTERPOLATION_TIME_PERIOD, 1, struct.pack("<B", value), who)
            sdo_download(node, INTERPOLATION_TIME_PERIOD, 2, struct.pack("<b", index), who)
        if settings.homing_method is not None:
            sdo_download(node, HOMING_METHOD, 0, struct.pack("<b", settings.homing_method), who)
        if settings.homing_speeds is not None:
            for subindex, speed in enumerate(settings.homing_speeds, start=1):
                sdo_download(node, HOMING_SPEEDS, subindex, struct.pack("<I", speed), who)
        if settings.homing_acceleration is not None:
            sdo_download(node, HOMING_ACCELERATION, 0, struct.pack("<I", settings.homing_acceleration), who)
        if settings.home_offset is not None:
            sdo_download(node, HOME_OFFSET, 0, struct.pack("<i", settings.home_offset), who)
        if self._rpdo_has_mode:
            sdo_download(node, MODES_OF_OPERATION, 0, struct.pack("<b", self._mode.number), who)
        synchronous = 1
        configure_pdo(
            node,
            0x1400 + settings.rpdo_number - 1,
            0x1600 + settings.rpdo_number - 1,
            self._rpdo_cob_id,
            synchronous,
            self._rpdo_entries,
            who,
        )
        configure_pdo(
            node,
            0x1800 + settings.tpdo_number - 1,
            0x1A00 + settings.tpdo_number - 1,
            self._tpdo_cob_id,
            synchronous,
            self._tpdo_entries,
            who,
        )
        if self._second_tpdo is not None:
            number = settings.tpdo_number + 1
            configure_pdo(
                node,
                0x1800 + number - 1,
                0x1A00 + number - 1,
                self._second_tpdo_cob_id,
                synchronous,
                [pdo_entry(object_dictionary, self._second_object)],
                who,
            )

    def close(self) -> None:
        """Zero the command, disable (bounded by ``close_timeout_s``), stop the drive's PDOs."""
        if not self._opened:
            return
        self._opened = False
        self._closing = True
        self._forget_commands()
        self._end_mode_work("the drive was closed")
        if self._supervisor is not None:
            self._supervisor.close(self.settings.close_timeout_s)
        self._watch.emergency_episode.ended("given up: drive closed")
        self._cycle_mismatch.ended("given up: drive closed")
        if self._online and self._rpdo is not None:
            deadline = time.monotonic() + self.settings.close_timeout_s
            disabled = False
            while not disabled and time.monotonic() < deadline:
                self._tpdo_received.clear()
                self._send_rpdo(int(Controlword.DISABLE_VOLTAGE), self._hold_target())
                self.network.send_sync()
                if self._tpdo_received.wait(0.02) and self._latest_tpdo is not None:
                    statusword = self._tpdo.unpack(self._latest_tpdo[0][: self._tpdo.size])[0]
                    disabled = decode_statusword(statusword) in (
                        Cia402State.SWITCH_ON_DISABLED,
                        Cia402State.READY_TO_SWITCH_ON,
                        Cia402State.FAULT,
                        Cia402State.NOT_READY_TO_SWITCH_ON,
                    )
            if not disabled:
                logger.warning("%s did not confirm DISABLED within %.2f s on close", self._who,
                               self.settings.close_timeout_s)
        self.network.send_nmt(NMT_PRE_OPERATIONAL, self.settings.node_id)
        self._online = False
        self._state = DriveState.OFFLINE
        self._offline_reason = "closed"
        logger.info("%s closed", self._who)

    # -- receive thread -------------------------------------------------------------------------

    def _on_tpdo(self, can_id: int, data: bytes, timestamp: float) -> None:
        self._latest_tpdo = (bytes(data), time.monotonic())
        self._stats["tpdo_received"] += 1
        received = self._tpdo_received  # waited on by close() only: set() takes a lock each time
        if not received.is_set():
            received.set()

    def _on_second_tpdo(self, can_id: int, data: bytes, timestamp: float) -> None:
        self._latest_second_tpdo = (bytes(data), time.monotonic())

    # -- per tick -------------------------------------------------------------------------------

    def read(self) -> None:
        """Take in the latest TPDO, the supervision verdict and EMCYs; no bus access."""
        if not self._opened:
            self._state = DriveState.OFFLINE
            return
        now = time.monotonic()
        if self._watch.emergencies:
            self._take_emergencies()
        supervisor = self._supervisor
        if not supervisor.check(now):  # calls _on_supervision on a loss or a recovery
            self._state = DriveState.OFFLINE
            return
        latest = self._latest_tpdo
        second = self._latest_second_tpdo
        last_sync_at = self.network.last_sync_at
        # A TPDO that came after the latest SYNC answered it (the usual case): nothing to ask.
        if (
            latest is None
            or latest[1] < last_sync_at
            or (self._second_tpdo is not None and (second is None or second[1] < last_sync_at))
        ):
            silence = self._tpdo_silence(now)
            if silence is not None:
                supervisor.lose(silence, now)
                self._state = DriveState.OFFLINE
                return
        if latest is not None and latest is not self._decoded_tpdo and latest[1] >= self._online_since:
            self._decoded_tpdo = latest  # decoded once, not again each tick until the next comes
            layout = self._tpdo
            values = layout.unpack_from(latest[0]) if len(latest[0]) >= layout.size else None
            if values is None:
                self._stats["short_tpdo"] += 1
            else:
                statusword = values[0]
                changed = statusword != self._statusword or self._cia402_state is None
                self._statusword = statusword
                self._actual_value = values[1]
                family = self._family
                if family is OperatingMode.VELOCITY:
                    self._actual_rpm = values[1] / self.settings.velocity_units_per_rpm
                elif family is OperatingMode.POSITION:
                    self._take_position(values[1])
                self._mode_display = values[2] if self._tpdo_has_mode else None
                previous_state = self._cia402_state
                if changed:
                    self._cia402_state = decode_statusword(statusword)
                if (
                    previous_state is Cia402State.OPERATION_ENABLED
                    and self._cia402_state is not previous_state
                    and self._mode is Cia402Mode.CYCLIC_POSITION
                ):
                    self._position_command = None  # enabled again, the drive starts where it is
        if (
            second is not None
            and second is not self._decoded_second_tpdo
            and second[1] >= self._online_since
            and len(second[0]) >= self._second_tpdo.size
        ):
            self._decoded_second_tpdo = second
            (raw,) = self._second_tpdo.unpack_from(second[0])
            if self._second_object == VELOCITY_ACTUAL:
                self._actual_rpm = raw / self.settings.velocity_units_per_rpm
            else:
                self._take_position(raw)
        was_fault = self._state is DriveState.FAULT
        self._state = reduce_state(self._cia402_state, self._wanted)
        if self._state is DriveState.FAULT:
            if self._fault is None:
                self._fault = self._fault_from_emergency(now)
        elif self._fault is not None:
            self._fault = None
            self._last_emergency = None
        if was_fault and self._state is not DriveState.FAULT:
            self._watch.emergency_episode.ended("ended: the drive left FAULT")
        if self._switch is not None or self._homing is not None:
            self._follow_mode_work(now)
        if self._cycle_period_s is not None:
            self._check_cycle_period()

    def _take_position(self, raw: int) -> None:
        """Unwrap position actual: a step of more than half the counter's range is a wrap."""
        last = self._position_raw
        if last is None:
            self._position = raw
        elif raw != last:
            half = self._position_modulus >> 1
            self._position += (raw - last + half) % self._position_modulus - half
        self._position_raw = raw

    def _check_cycle_period(self) -> None:
        measured = self.network.sync_period
        if measured is None or measured == self._checked_sync_period:
            return  # re-measured only every few SYNCs
        self._checked_sync_period = measured
        expected = self._cycle_period_s
        if abs(measured - expected) > CYCLE_PERIOD_TOLERANCE * expected:
            self._cycle_mismatch.occurred(
                f"SYNC comes every {measured * 1000:.1f} ms but cycle_period_ms (0x60C2, the drive's "
                f"interpolation time period) is {expected * 1000:g} ms: set it to the interval_ms "
                f"of the loop that calls write() and send_sync()",
                kind="mismatch",
            )
        elif self._cycle_mismatch.active:
            self._cycle_mismatch.ended(f"ended: SYNC every {measured * 1000:.1f} ms")

    def _tpdo_silence(self, now: float) -> str | None:
        """Why the TPDO freshness rule finds the drive lost, or None."""
        syncs = self.settings.tpdo_timeout_syncs
        latest = self._latest_tpdo
        reason = self.network.pdo_silence(
            None if latest is None else latest[1], self._online_since, syncs, now
        )
        if reason is None and self._second_tpdo is not None:
            second = self._latest_second_tpdo
            reason = self.network.pdo_silence(
                None if second is None else second[1], self._online_since, syncs, now
            )
            if reason is not None:
                reason += f" (second TPDO 0x{self._second_tpdo_cob_id:03X})"
        return reason

    def _fault_from_emergency(self, now: float) -> DriveFault:
        emergency = self._last_emergency
        if emergency is None:
            return DriveFault(
                code=0,
                text=f"{self.name}: drive reports FAULT (statusword 0x{self._statusword or 0:04X}), no EMCY received",
                time=now,
                detail={"node_id": self.settings.node_id},
            )
        if emergency.code == self.settings.sto_emcy_code:
            return DriveFault(
                code=emergency.code,
                text=f"{self.name}: STO active: drive cannot enable (its Safe Torque Off input is open; "
                     f"EMCY 0x{emergency.code:04X})",
                time=emergency.time,
                detail={"node_id": self.settings.node_id, "error_register": emergency.register, "sto": True},
            )
        return DriveFault(
            code=emergency.code,
            text=f"{self.name}: EMCY 0x{emergency.code:04X} {emergency.text}",
            time=emergency.time,
            detail={
                "node_id": self.settings.node_id,
                "error_register": emergency.register,
                "manufacturer_data": emergency.data.hex(),
            },
        )

    def _take_emergencies(self) -> None:
        # Logged by the network's EMCY episode of this node (once per episode, not per EMCY).
        emergencies = self._watch.emergencies
        while emergencies:
            emergency = emergencies.popleft()
            self._emergency_history.append(emergency)
            if emergency.code & 0xFF00 == 0:
                continue  # "error reset / no error"
            self._last_emergency = emergency
            self._fault = None  # rebuilt from this EMCY if the drive is in FAULT

    def write(self) -> None:
        """Send this tick's RPDO: the controlword one step toward the wanted state, the target.

        While the drive is OFFLINE the RPDO carries DISABLE VOLTAGE and velocity zero, so a drive
        that only lost its heartbeat (and still listens) is stopped too.
        """
        if not self._opened:
            return
        if not self._online:
            supervisor = self._supervisor
            if supervisor is not None and supervisor.held and self._take_reset_request():
                supervisor.release()  # the cart's reset: the deliberate restart of a stopped drive
            self._send_rpdo(int(Controlword.DISABLE_VOLTAGE), 0)
            return
        state = self._cia402_state
        controlword = int(
            next_controlword(state, self._wanted, self._reset_pending, self._last_controlword)
        )
        # The request stays pending until its rising edge goes out (or there is no fault left).
        if self._reset_pending and (
            controlword == Controlword.FAULT_RESET
            or state not in (Cia402State.FAULT, Cia402State.FAULT_REACTION_ACTIVE)
        ):
            self._take_reset_request()
        if self._switch is not None or self._homing is not None:
            controlword = self._mode_work_controlword(state, controlword)
            if self._homing is None and self._family is not OperatingMode.POSITION:
                target = self._family_target()  # a velocity or torque command means the same in both
            else:
                target = self._hold_target()
        else:
            mode = self._mode
            if self._halted and controlword == Controlword.ENABLE_OPERATION and not mode.cyclic:
                controlword |= HALT_BIT
            if mode is Cia402Mode.PROFILE_POSITION:
                controlword, target = self._position_step(state, controlword)
            elif mode is Cia402Mode.CYCLIC_POSITION:
                command = self._position_command
                if command is None or state is not Cia402State.OPERATION_ENABLED:
                    target = self._hold_target()
                else:
                    half = self._position_modulus >> 1
                    target = (command + half) % self._position_modulus - half
            else:
                target = self._family_target()
        self._send_rpdo(controlword, target)

    def _family_target(self) -> int:
        """The velocity or torque command in drive units (zero unless enabled is wanted)."""
        if self._wanted is not WantedState.ENABLED:
            return 0
        if self._family is OperatingMode.TORQUE:
            return self._torque_command
        return round(self._command_rpm * self.settings.velocity_units_per_rpm)

    def _hold_target(self) -> int:
        """The target that keeps the drive where it is: its position, or zero velocity / torque."""
        if self._family is OperatingMode.POSITION:
            return self._position_raw or 0
        return 0

    def _position_step(self, state: Cia402State | None, controlword: int) -> tuple[int, int]:
        """One step of the set-point handshake: the controlword with bits 4/5, and 0x607A."""
        if state is not Cia402State.OPERATION_ENABLED or controlword & ~HALT_BIT != Controlword.ENABLE_OPERATION:
            # A drive drops its set-point outside OPERATION ENABLED; like a velocity command, the
            # target is handed over again once enabled (unless the drive was lost meanwhile).
            if self._setpoint_in_flight is not None or self._acknowledged_position is not None:
                self._setpoint_new = True
                self._setpoint_in_flight = None
                self._acknowledged_position = None
            return controlword, self._position_target()
        acknowledged = bool((self._statusword or 0) & SETPOINT_ACKNOWLEDGE_BIT)
        controlword |= CHANGE_SET_IMMEDIATELY_BIT
        in_flight = self._setpoint_in_flight
        if in_flight is not None:
            if not acknowledged:
                return controlword | NEW_SETPOINT_BIT, in_flight
            self._acknowledged_position = in_flight
            self._setpoint_in_flight = None
            return controlword, self._position_target()
        if self._setpoint_new and not acknowledged and not self._last_controlword & NEW_SETPOINT_BIT:
            self._setpoint_new = False
            self._setpoint_in_flight = self._position_command
            return controlword | NEW_SETPOINT_BIT, self._position_command
        return controlword, self._position_target()

    def _position_target(self) -> int:
        command = self._position_command
        return self._hold_target() if command is None else command

    def _send_rpdo(self, controlword: int, target: int) -> None:
        low, high = self._target_range
        if target < low:
            target = low
        elif target > high:
            target = high
        if self._rpdo_has_mode:
            sent = self.network.send_pdo(self._rpdo_frame, controlword, target, self._mode_number_sent)
        else:
            sent = self.network.send_pdo(self._rpdo_frame, controlword, target)
        if sent:
            self._stats["rpdo_sent"] += 1
            self._last_controlword = controlword
        else:
            self._stats["rpdo_send_failed"] += 1

    # -- mode switches and homing ------------------------------------------------------------------

    def _mode_work_controlword(self, state: Cia402State | None, controlword: int) -> int:
        """``write()`` during a mode switch or homing: the controlword (and 0x6060 to send)."""
        switch = self._switch
        if switch is not None:
            # No halt during a switch; 0x6060 changes once an RPDO without halt went out.
            if switch.sent_at is None and not self._last_controlword & HALT_BIT:
                self._mode_number_sent = switch.number
                switch.sent_at = time.monotonic()
            return controlword
        homing = self._homing
        if controlword == Controlword.ENABLE_OPERATION:
            if homing.phase == "starting" and state is Cia402State.OPERATION_ENABLED:
                homing.phase = "running"
                homing.edge_sync = self.network.syncs_sent
                controlword |= HOMING_START_BIT  # bit 4 was low during the switch: a rising edge
            elif homing.phase == "running":
                controlword |= HOMING_START_BIT
            if self._halted:
                controlword |= HALT_BIT  # the drive interrupts homing, as halt says
        return controlword

    def _follow_mode_work(self, now: float) -> None:
        """``read()`` during a mode switch or homing: is the new mode shown, how is homing doing."""
        switch = self._switch
        if switch is not None:
            if switch.sent_at is None:
                return
            if self._mode_display == switch.number or not self._tpdo_has_mode:
                self._switch_done(switch)  # without 0x6061 in the TPDO: once the RPDO went out
            elif now - switch.sent_at > self.settings.mode_switch_timeout_s:
                self._switch_given_up(switch)
            return
        homing = self._homing
        if homing.phase == "switching out":
            return
        state = self._cia402_state
        if self._wanted is not WantedState.ENABLED:
            self._homing_failed(f"interrupted: {self._wanted.value} was asked for")
            return
        if homing.phase == "running":
            if state is not Cia402State.OPERATION_ENABLED:
                self._homing_failed(
                    f"interrupted: the drive left OPERATION ENABLED ({state.value if state else 'unknown'})"
                )
                return
            if self._fresh_since_sync(homing.edge_sync):
                statusword = self._statusword or 0
                status = homing_status(statusword)
                homing.status = status
                if status is HomingStatus.COMPLETED:
                    self._homing_attained()
                    return
                if status is HomingStatus.IN_PROGRESS:
                    homing.seen_in_progress = True
                elif status in (HomingStatus.ERROR_MOVING, HomingStatus.ERROR_STOPPED) or (
                    status is HomingStatus.INTERRUPTED and homing.seen_in_progress
                ):
                    self._homing_failed(f"the drive reports {status.value} (statusword 0x{statusword:04X})")
                    return
        elif state in (Cia402State.FAULT, Cia402State.FAULT_REACTION_ACTIVE):
            self._homing_failed("the drive is in FAULT")
            return
        if now > homing.deadline:
            if homing.status is not None:
                seen = homing.status.value
            elif homing.phase == "starting":
                seen = "never OPERATION ENABLED in homing mode"
            else:
                seen = "no homing status yet"
            self._homing_failed(
                f"not attained within homing_timeout_s = {self.settings.homing_timeout_s:g} s "
                f"(statusword 0x{self._statusword or 0:04X}: {seen})"
            )

    def _fresh_since_sync(self, sync_number: int | None) -> bool:
        """The latest TPDO answered a SYNC sent after ``sync_number`` SYNCs had gone out."""
        network = self.network
        ago = network.syncs_sent - (sync_number or 0)
        if sync_number is None or ago < 1:
            return False
        sent_at = network.sync_sent_at(ago)
        latest = self._latest_tpdo
        return sent_at is None or (latest is not None and latest[1] > sent_at)

    def _start_switch(self, number: int, done: Callable[[str | None], None] | None = None) -> None:
        self._switch = _ModeSwitch(number, self._mode_number_sent, done)

    def _switch_done(self, switch: _ModeSwitch) -> None:
        self._switch = None
        mode = MODE_OF_NUMBER.get(switch.number)
        if mode is not None and mode is not self._mode:
            self._mode = mode
            logger.info("%s now in %s mode", self._who, describe_mode(switch.number))
        if mode is not None:  # a position target of the mode before means something else here
            self._position_command = None
            self._setpoint_new = False
            self._setpoint_in_flight = None
            self._acknowledged_position = None
        if switch.done is not None:
            switch.done(None)

    def _switch_given_up(self, switch: _ModeSwitch) -> None:
        self._switch = None
        self._mode_number_sent = switch.previous
        reason = (
            f"mode switch to {describe_mode(switch.number)} not shown in 0x6061 within "
            f"mode_switch_timeout_s = {self.settings.mode_switch_timeout_s:g} s (it shows "
            f"{describe_mode(self._mode_display)}); asked for {describe_mode(switch.previous)} again "
            f"and disabled the drive"
        )
        self._forget_commands()
        if switch.done is not None:
            switch.done(reason)
        else:
            self._last_error = f"{self._who}: {reason}"
            logger.warning("%s", self._last_error)

    def _homing_switched_in(self, failure: str | None) -> None:
        if self._homing is None:
            return
        if failure is None:
            self._homing.phase = "starting"
            return
        self._homing = None
        self._homing_result = "error"
        self._last_error = f"{self._who}: homing ({self._homing_method_text()}) failed: {failure}"
        logger.warning("%s", self._last_error)

    def _homing_attained(self) -> None:
        self._homing_result = "attained"
        self._position = self._position_raw if self._position_raw is not None else 0  # a new origin
        self._position_command = None
        logger.info("%s homed (%s): position %d", self._who, self._homing_method_text(), self._position)
        self._leave_homing()

    def _homing_failed(self, reason: str) -> None:
        self._homing_result = "error"
        self._last_error = f"{self._who}: homing ({self._homing_method_text()}) failed: {reason}"
        logger.warning("%s", self._last_error)
        self._leave_homing()

    def _leave_homing(self) -> None:
        self._homing.phase = "switching out"

        def back(failure: str | None) -> None:
            self._homing = None
            if failure is not None:
                self._last_error = f"{self._who}: after homing, {failure}"
                logger.warning("%s", self._last_error)

        self._start_switch(self._mode.number, back)

    def _homing_method_text(self) -> str:
        method = self.settings.homing_method
        if method is None:
            return "the drive's own homing method"
        return f"method {method}" + (f", {HOMING_METHOD_NAMES[method]}" if method in HOMING_METHOD_NAMES else "")

    def _end_mode_work(self, reason: str) -> None:
        """Drop a mode switch or homing under way (the drive was lost or closed)."""
        if self._homing is not None and self._homing_result is None:
            self._homing_result = "error"
            self._last_error = f"{self._who}: homing ({self._homing_method_text()}) failed: {reason}"
            logger.warning("%s", self._last_error)
        elif self._switch is not None:
            self._last_error = f"{self._who}: mode switch to {describe_mode(self._switch.number)} abandoned: {reason}"
            logger.warning("%s", self._last_error)
        self._homing = None
        self._switch = None
        self._mode_number_sent = self._mode.number
        if self._homing_result == "attained":
            self._homing_result = None  # a drive that restarts has lost its home

    # -- supervision ------------------------------------------------------------------------------

    def _on_supervision(self, lost: bool, reason: str) -> None:
        """The network's supervisor found the drive lost, or its recovery brought it back."""
        now = time.monotonic()
        if lost:
            self._go_offline(now, reason)
            return
        self._online = True
        self._online_since = now
        self._last_controlword = int(Controlword.DISABLE_VOLTAGE)
        self._offline_reason = None
        self._position_raw = None  # the drive restarted: its position counts from a new origin
        logger.info("%s back online (DISABLED until enabled)", self._who)

    def _go_offline(self, now: float, reason: str) -> None:
        self._online = False
        self._decoded_tpdo = self._decoded_second_tpdo = None
        self._offline_reason = reason
        self._state = DriveState.OFFLINE
        self._drive_lost(reason)
        self._end_mode_work(f"the drive was lost ({reason})")
        self._cia402_state = None
        self._statusword = None
        self._mode_display = None

    # -- commands -------------------------------------------------------------------------------

    def describe(self) -> str:
        return self._who

    def _require_family(self, family: OperatingMode, what: str) -> None:
        if self._family is not family:
            names = " or ".join(
                repr(mode.value) for mode in MODE_OF_NUMBER.values() if mode.family is family
            )
            raise WrongModeError(
                f"{self._who}: {what} needs mode_of_operation {names}; this drive is set up for "
                f"{self._mode.value!r} (mode_of_operation = {self.settings.mode_of_operation!r})"
            )

    def _require_mode(self, mode: Cia402Mode, what: str) -> None:
        if self._mode is not mode:
            raise WrongModeError(
                f"{self._who}: {what} needs mode_of_operation {mode.value!r}; this drive is set "
                f"up for {self._mode.value!r} (mode_of_operation = {self.settings.mode_of_operation!r})"
            )

    def _checked_number(self, value: float, what: str) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ValueError(f"{self._who}: {what} must be a finite number, got {value!r}")
        return value

    def _checked_integer(self, value: float, low: int | None, high: int | None, what: str) -> int:
        rounded = round(self._checked_number(value, what))
        if low is not None and not low <= rounded <= high:
            raise ValueError(f"{self._who}: {what} must be {low}..{high}, got {value!r}")
        return rounded

    def set_velocity(self, rpm: float) -> None:
        """Set the velocity command in motor rpm (velocity modes only), sent by the next ``write()``.

        In cyclic synchronous velocity mode this is the set-point of the coming SYNC period: set
        it every tick.
        """
        self._require_family(OperatingMode.VELOCITY, "set_velocity()")
        super().set_velocity(rpm)

    def set_target_position(self, counts: int) -> None:
        """Set the target position 0x607A in the drive's position units: position modes only.

        Profile position: an absolute 32-bit drive position, handed to the drive through the
        set-point handshake once it is OPERATION ENABLED; a new target replaces the one being
        approached. Cyclic synchronous position: the set-point of the coming SYNC period (set
        it every tick), any int on the continuous scale of :attr:`actual_position` (sent
        wrapped to 32 bits, as the drive counts).
        """
        self._require_family(OperatingMode.POSITION, "set_target_position()")
        if self._mode is Cia402Mode.CYCLIC_POSITION:
            self._position_command = self._checked_integer(counts, None, None, "target position")
            return
        low, high = self._target_range
        self._position_command = self._checked_integer(counts, low, high, "target position")
        self._setpoint_new = True

    def set_target_torque(self, per_mille: int) -> None:
        """Set the torque command (0x6071, per mille of rated torque): torque modes only."""
        self._require_family(OperatingMode.TORQUE, "set_target_torque()")
        low, high = self._target_range
        self._torque_command = self._checked_integer(per_mille, low, high, "target torque")

    def set_halt(self, halted: bool) -> None:
        """Set or clear the halt bit (controlword bit 8) while the drive is enabled.

        Profile velocity / position / torque: the drive stops on its own ramp and holds, and goes
        on when halt is cleared; homing: interrupts it. Cyclic synchronous modes have no halt (the
        standard gives them no mode specific controlword bits): there the cart stops the motion
        through its set-points. A mode switch clears the bit while it runs (some drives refuse a
        change while halted) and sets it again after.
        """
        self._halted = bool(halted)

    def set_mode(self, mode: Cia402Mode | int | str) -> None:
        """Switch the operating mode at run time, stepped by the next ticks (see the module doc).

        Only between modes whose PDOs carry the same objects: profile and cyclic synchronous
        velocity, position or torque (another pair needs another ``mode_of_operation`` and
        ``open()``). Targets of the old mode are dropped; until 0x6061 shows the new mode the
        RPDO holds the drive (its position, or zero velocity / torque). :attr:`mode_switching`
        says when it is done; if the drive does not show it within ``mode_switch_timeout_s``
        the old mode is asked for again, the drive is disabled and :attr:`last_error` says why.
        """
        wanted = self._parse_mode(mode)
        if wanted.family is not self._family:
            raise WrongModeError(
                f"{self._who}: set_mode({mode!r}): this drive's PDOs carry the objects of "
                f"{self._family.value!r} modes (mode_of_operation = {self.settings.mode_of_operation!r}); "
                f"{wanted.value!r} needs a mode_of_operation of its own"
            )
        if self._homing is not None:
            raise DriverError(f"{self._who}: set_mode({mode!r}) while homing; wait until homing_in_progress is False")
        if wanted.cyclic and self._cycle_period_s is None:
            raise DriverError(f"{self._who}: set_mode({mode!r}) needs cycle_period_ms (0x60C2) in the settings")
        if not self._opened or not self._online:
            self._mode = wanted  # configured by SDO when the drive is opened or recovered
            self._mode_number_sent = wanted.number
            self._switch = None
            return
        if not self._rpdo_has_mode:
            raise DriverError(
                f"{self._who}: set_mode() needs 0x6060 in the RPDO, and EDS {self.settings.eds!r} has no 0x6060"
            )
        pending = self._switch.number if self._switch is not None else self._mode.number
        if wanted.number == pending:
            return
        self._start_switch(wanted.number)

    def _parse_mode(self, mode: Cia402Mode | int | str) -> Cia402Mode:
        if isinstance(mode, Cia402Mode):
            return mode
        if isinstance(mode, str) and mode in NUMBER_OF_MODE_NAME:
            return MODE_OF_NUMBER[NUMBER_OF_MODE_NAME[mode]]
        if isinstance(mode, int) and not isinstance(mode, bool) and mode in MODE_OF_NUMBER:
            return MODE_OF_NUMBER[mode]
        hint = "; homing is started with start_homing()" if mode == HOMING_MODE else ""
        raise ValueError(
            f"{self._who}: set_mode({mode!r}): not a mode this driver runs (one of "
            f"{', '.join(repr(name) for name in NUMBER_OF_MODE_NAME)} or their numbers){hint}"
        )

    def start_homing(self) -> None:
        """Home the drive with the configured method; returns at once, stepped by the next ticks.

        The drive must be asked to be enabled (:meth:`enable`): homing runs in OPERATION ENABLED.
        The driver switches to homing mode (6), raises controlword bit 4, and reads statusword
        bits 10/12/13 until the drive reports homing completed (:attr:`homing_attained`; the
        position then reads ``home_offset``) or an error, or ``homing_timeout_s`` passes
        (:attr:`homing_error`, with :attr:`last_error` naming the drive, the method and what was
        seen); then it switches back to the operating mode. A homing already under way goes on.
        """
        if not self._opened or not self._online:
            raise DriverError(f"{self._who}: start_homing() needs the drive open and online (it is {self._state.value})")
        if not self._rpdo_has_mode:
            raise DriverError(
                f"{self._who}: start_homing() needs 0x6060 in the RPDO, and EDS {self.settings.eds!r} has no 0x6060"
            )
        if self._wanted is not WantedState.ENABLED:
            raise DriverError(
                f"{self._who}: start_homing() needs the drive enabled (call enable() first; it is "
                f"{self._wanted.value}): homing runs in OPERATION ENABLED"
            )
        if self._homing is not None and self._homing_result is None:
            return
        if self._switch is not None:
            raise DriverError(f"{self._who}: start_homing() during a mode switch; wait until mode_switching is False")
        self._homing_result = None
        self._last_error = None
        self._homing = _HomingRun(deadline=time.monotonic() + self.settings.homing_timeout_s)
        self._start_switch(HOMING_MODE, self._homing_switched_in)

    def _forget_commands(self) -> None:
        super()._forget_commands()
        self._torque_command = 0
        self._position_command = None
        self._halted = False
        self._setpoint_new = False
        self._setpoint_in_flight = None
        self._acknowledged_position = None

    # -- state -----------------------------------------------------------------------------------

    @property
    def state(self) -> DriveState:
        return self._state

    @property
    def actual_velocity(self) -> float:
        """Motor rpm from the last TPDO; 0.0 while OFFLINE (no feedback is current then)."""
        return self._actual_rpm if self._state is not DriveState.OFFLINE else 0.0

    @property
    def fault(self) -> DriveFault | None:
        return self._fault

    @property
    def operating_mode(self) -> OperatingMode:
        """What the drive follows: velocity, position or torque (the family of :attr:`cia402_mode`)."""
        return self._family

    @property
    def cia402_mode(self) -> Cia402Mode:
        """The CiA 402 mode the driver runs the drive in (``mode_of_operation``, or the last
        :meth:`set_mode` once the drive showed it)."""
        return self._mode

    @property
    def mode_display(self) -> int | None:
        """0x6061 (the mode the drive says it runs) from the last TPDO, when mapped."""
        return self._mode_display

    @property
    def mode_switching(self) -> bool:
        """A :meth:`set_mode` (or homing's own switch) is under way."""
        return self._switch is not None

    @property
    def halted(self) -> bool:
        """What :meth:`set_halt` last asked for."""
        return self._halted

    @property
    def homing_in_progress(self) -> bool:
        """:meth:`start_homing` was called and homing has not yet ended either way."""
        return self._homing is not None and self._homing_result is None

    @property
    def homing_attained(self) -> bool:
        """The last homing ended with the drive reporting homing completed (statusword bits 12 and
        10 in homing mode); False again once a new homing starts or the drive is lost."""
        return self._homing_result == "attained"

    @property
    def homing_error(self) -> bool:
        """The last homing failed: the drive reported a homing error (statusword bit 13), it was
        interrupted, or it was not attained within ``homing_timeout_s`` (see :attr:`last_error`)."""
        return self._homing_result == "error"

    @property
    def last_error(self) -> str | None:
        """Why the last homing or mode switch failed, naming the drive; None when none did."""
        return self._last_error

    @property
    def actual_position(self) -> int:
        """Position actual 0x6064 as of the last ``read()``, unwrapped (continuous across the
        32-bit wrap): position modes and cyclic velocity mode.

        While OFFLINE this is the last position known before the loss; check :attr:`state`.
        """
        if not self._position_mapped:
            names = " or ".join(
                repr(mode.value) for mode in MODE_OF_NUMBER.values()
                if mode.family is OperatingMode.POSITION or mode is Cia402Mode.CYCLIC_VELOCITY
            )
            raise WrongModeError(
                f"{self._who}: actual_position needs mode_of_operation {names} (its PDOs carry "
                f"0x6064); this drive's PDOs were set up for mode_of_operation = "
                f"{self.settings.mode_of_operation!r}"
            )
        return self._position

    @property
    def actual_torque(self) -> int:
        """Torque actual 0x6077 in per mille of rated torque as of the last ``read()`` (torque modes only).

        0 while OFFLINE.
        """
        self._require_family(OperatingMode.TORQUE, "actual_torque")
        return self._actual_value if self._state is not DriveState.OFFLINE else 0

    @property
    def target_reached(self) -> bool:
        """The drive is OPERATION ENABLED at the last target handed over (profile position mode only)."""
        self._require_mode(Cia402Mode.PROFILE_POSITION, "target_reached")
        return (
            self._cia402_state is Cia402State.OPERATION_ENABLED
            and self._position_command is not None
            and not self._setpoint_new
            and self._setpoint_in_flight is None
            and self._acknowledged_position == self._position_command
            and bool((self._statusword or 0) & TARGET_REACHED_BIT)
        )

    @property
    def cia402_state(self) -> Cia402State | None:
        """The CiA 402 state from the last statusword (None when offline or not yet known)."""
        return self._cia402_state

    def diagnostics(self) -> dict[str, Any]:
        """State, link health and counters, decoded for people as the dashboard shows them.

        ``statusword`` and ``controlword`` are ``{"value": raw, "text": ...}`` with the state or
        command and the bits they set, read for the mode in force (:func:`describe_statusword`,
        :func:`describe_controlword`); ``nmt_state`` the heartbeat's NMT state by name; ``mode``,
        ``mode_requested``, ``mode_display`` the 0x6060 / 0x6061 numbers by name; ``fault`` and
        ``last_emcy`` the EMCY code with its CiA 301 meaning. ``summary`` names the keys shown
        first: the state, then whatever says why the drive is not running, when there is any.
        """
        watch = self._watch
        supervisor = self._supervisor
        last = watch.last_heartbeat if watch is not None else None
        latest = self._latest_tpdo
        now = time.monotonic()
        sync_period = self.network.sync_period
        fault = self._fault
        history = list(self._emergency_history)
        mode_shown = self._mode_display if self._mode_display is not None else self._mode_number_sent
        values = {
            "node_id": self.settings.node_id,
            "state": self._state.value,
            "fault": None if fault is None else {"value": fault.code, "text": fault.text},
            "cia402_state": self._cia402_state.value if self._cia402_state else None,
            "statusword": None if self._statusword is None else {
                "value": self._statusword, "text": describe_statusword(self._statusword, mode_shown),
            },
            "controlword": {
                "value": self._last_controlword,
                "text": describe_controlword(self._last_controlword, self._mode_number_sent),
            },
            "nmt_state": described_nmt_state(watch.nmt_state if watch is not None else None),
            "mode": _described_mode(self._mode.number),
            "mode_requested": _described_mode(self._mode_number_sent),
            "mode_display": _described_mode(self._mode_display),
            "mode_switching": self._switch is not None,
            "halted": self._halted,
            "homing": (
                "in progress" if self.homing_in_progress else self._homing_result or "not run"
            ),
            "last_error": self._last_error,
            "position": self._position if self._position_mapped else None,
            "cycle_period_ms": self.settings.cycle_period_ms,
            "sync_period_ms": None if sync_period is None else sync_period * 1000.0,
            "heartbeat_age_s": None if last is None else now - last,
            "feedback_age_s": None if latest is None else now - latest[1],
            "offline_reason": self._offline_reason,
            "last_loss_reason": supervisor.last_loss_reason if supervisor is not None else None,
            "recovering": supervisor is not None and supervisor.recovering,
            "last_emcy": history[-1].described() if history else None,
            "recent_emcy": [emergency.described()["text"] for emergency in history],
            "bus": self.network.diagnostics(),
            "emcy_received": watch.emergencies_received if watch is not None else 0,
            "lost": supervisor.losses if supervisor is not None else 0,
            "recovered": supervisor.recoveries if supervisor is not None else 0,
            "recovery_failed": supervisor.recovery_failures if supervisor is not None else 0,
            **{key: self._stats[key] for key in ("tpdo_received", "rpdo_sent", "rpdo_send_failed", "short_tpdo")},
        }
        shown_when_set = ("fault", "offline_reason", "last_loss_reason", "last_error", "last_emcy")
        summary = [key for key in DIAGNOSTICS_SUMMARY if key not in shown_when_set or values[key] is not None]
        return {"summary": summary, **values}
