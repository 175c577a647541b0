"""One CAN network: the bus, the ``canopen.Network``, SYNC, the controller heartbeat, supervision.

A :class:`CanOpenNetwork` is shared by every drive and battery on one bus. Drives attach to it;
it records each node's heartbeats, boot-ups and EMCY messages as they arrive (on the bus's
receive thread) so that drivers can take them in from their loop without waiting.

Per control tick the cart's loop calls, in this order::

    for drive in drives: drive.read()     # latest TPDO data, supervision, EMCY queue
    ...decide, drive.set_velocity(...), drive.enable() ...
    for drive in drives: drive.write()    # one RPDO each, one CiA 402 step each
    network.send_sync()                   # one SYNC for all drives on the bus

The drives act on the RPDOs at that SYNC and answer with their TPDOs, which the next tick's
``read()`` takes in: feedback is one tick old, as on any SYNC-driven CANopen bus.

Supervision (:meth:`CanOpenNetwork.supervise`, one :class:`NodeSupervisor` per node) is the
heartbeat consumer of CiA 301, for any node: drives, the BMS, any other device a cart uses. Once
its owner calls :meth:`NodeSupervisor.start` (the node was started), the node is *lost* when

- it sends a boot-up (heartbeat state 0x00): ``"it sent a boot-up (it restarted)"``;
- a heartbeat says it left OPERATIONAL (0x04 STOPPED, 0x7F PRE-OPERATIONAL, anything but 0x05),
  whoever caused it (an NMT command from another master, the node itself on an error):
  ``"NMT state STOPPED (heartbeat 0x04)"``; every heartbeat counts, even one followed at once
  by another in OPERATIONAL. A node not yet heard in OPERATIONAL when it was started (its
  heartbeat lags its start) is judged by its heartbeats from a heartbeat timeout (or 1 s) on;
- with a heartbeat timeout, no heartbeat came for longer than it: ``"no heartbeat for 212 ms"``;
- its owner says so with :meth:`NodeSupervisor.lose` (a drive whose TPDOs stopped, see
  :meth:`CanOpenNetwork.pdo_silence`).

The owner calls :meth:`NodeSupervisor.check` from its own ``read()``: it never waits, and
``on_change(lost, reason)`` is called there, on the owner's thread, once per transition. A lost
node with a ``recover`` function (reset communication, configure, start: blocking) is recovered
by a background thread once it is heard again, retried every ``retry_s`` while it fails (the
failures are one :class:`~drivers.base.FaultEpisode`, logged when they start and when they end);
without one, it is recovered when it is heard in OPERATIONAL again with no boot-up in between.
A supervisor made with ``hold_state_changes`` does not recover a node that left OPERATIONAL
without a boot-up (another NMT master's STOP or ENTER PRE-OPERATIONAL, a safety controller or a
service tool, or the node itself) until its owner calls :meth:`NodeSupervisor.release`: such a stop
is somebody's decision, not a fault to undo.

SYNC and TPDO freshness: :meth:`send_sync` keeps the times of the last SYNCs it sent, so a driver
can tell a synchronous TPDO that stopped (``"no TPDO for 80 ms"``: N SYNCs in a row got no
answer) from a host that stopped sending SYNC (then no TPDO is due, and nothing is lost). A SYNC
is held against a node only once it is half a SYNC period old, so the SYNCs of ticks that run
back to back after a stall of the loop are not.

EMCY: each node's EMCYs are one fault episode, logged at WARNING with the first EMCY's code and
text, counted after that, and ended (INFO, with the counts) by an EMCY "error reset / no error"
(code 0x00xx) with the error register clear, or by the owner (a drive leaving FAULT).

Identity: :func:`reset_communication` runs an identity check before anything is written to the
node (before the NMT reset itself when the node already answers SDO), so a wrong device at a
configured node id is refused untouched (:class:`WrongDeviceError`).

Bus errors: :meth:`send`, :meth:`send_pdo` and :meth:`send_sync` swallow ``can.CanError`` and
``OSError`` and count
them in :meth:`diagnostics`; a run of failed sends is one fault episode (WARNING at the first,
INFO with the count at the next frame sent), so a bus fault never raises into a loop thread nor
floods the log. A drive whose bus is gone goes OFFLINE when its heartbeats stop.

The per-tick frames (each drive's RPDO, the SYNC) are :class:`PdoFrame` objects made once: a tick
packs the values into the frame's message in place and hands it to the bus (no ``can.Message``
built per frame, nothing logged while sends succeed).
"""

from __future__ import annotations

import collections
import logging
import struct
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import can
import canopen

from drivers.base import DriverError, FaultEpisode
from drivers.canbus import open_can_bus
from drivers.canopen.settings import SYNC_HISTORY, CanOpenNetworkSettings

logger = logging.getLogger("ladder.drivers.canopen")

NMT_START = 0x01
NMT_STOP = 0x02
NMT_PRE_OPERATIONAL = 0x80
NMT_RESET_NODE = 0x81
NMT_RESET_COMMUNICATION = 0x82

# The NMT state byte of a heartbeat (CiA 301).
NMT_BOOTUP_STATE = 0x00
NMT_STOPPED_STATE = 0x04
NMT_OPERATIONAL_STATE = 0x05
NMT_PRE_OPERATIONAL_STATE = 0x7F
NMT_STATE_NAMES = {
    NMT_BOOTUP_STATE: "BOOT-UP",
    NMT_STOPPED_STATE: "STOPPED",
    NMT_OPERATIONAL_STATE: "OPERATIONAL",
    NMT_PRE_OPERATIONAL_STATE: "PRE-OPERATIONAL",
}

DEVICE_TYPE = 0x1000
IDENTITY = 0x1018
_EMCY = struct.Struct("<HB5s")
_UNSIGNED32 = struct.Struct("<I")

#: ``on_change(lost, reason)``: lost True with why, or False with how it came back.
SupervisionCallback = Callable[[bool, str], None]

_NO_DATA = struct.Struct("")
SYNC_COB_ID = 0x080


class PdoFrame:
    """A frame sent every tick (a PDO, SYNC): its ``can.Message`` is made once and its data packed
    in place by :meth:`CanOpenNetwork.send_pdo`, so a tick allocates no message.

    The message object is sent again and again: a bus wrapper that keeps sent messages (a
    recorder) must copy them.
    """

    __slots__ = ("can_id", "layout", "message", "data")

    def __init__(self, can_id: int, layout: struct.Struct) -> None:
        self.can_id = can_id
        self.layout = layout
        self.message = can.Message(
            arbitration_id=can_id, is_extended_id=can_id > 0x7FF, data=bytes(layout.size)
        )
        self.data = self.message.data  # a bytearray of layout.size bytes


class WrongDeviceError(DriverError):
    """The node at a configured id is not the device the configuration describes."""


class SdoUnansweredError(DriverError):
    """An SDO request got no (usable) answer: the node is not there or does not serve SDO now."""


def describe_nmt_state(state: int | None) -> str:
    """A heartbeat's NMT state for a person: ``"STOPPED (heartbeat 0x04)"``."""
    if state is None:
        return "unknown (no heartbeat yet)"
    return f"{NMT_STATE_NAMES.get(state, 'unknown')} (heartbeat 0x{state:02X})"


def described_nmt_state(state: int | None) -> dict[str, Any]:
    """A heartbeat's NMT state as a described value (``{"value": 5, "text": "OPERATIONAL"}``)."""
    if state is None:
        return {"value": None, "text": "unknown (no heartbeat yet)"}
    return {"value": state, "text": NMT_STATE_NAMES.get(state, f"unknown NMT state 0x{state:02X}")}


#: The bits of the error register (0x1001, also in every EMCY), CiA 301.
ERROR_REGISTER_BITS: dict[int, str] = {
    0: "generic error",
    1: "current",
    2: "voltage",
    3: "temperature",
    4: "communication error",
    5: "device profile specific",
    6: "reserved bit 6",
    7: "manufacturer specific",
}


def describe_error_register(register: int) -> str:
    """An error register for a person: ``"generic error, current"``, or ``"no error"``."""
    names = [name for bit, name in ERROR_REGISTER_BITS.items() if register >> bit & 1]
    return ", ".join(names) or "no error"


#: EMCY error codes of CiA 301 (code, mask, meaning), the most specific first: the first whose
#: ``code & mask`` matches names an emergency's code.
EMERGENCY_CODE_MEANINGS: tuple[tuple[int, int, str], ...] = (
    (0x0000, 0xFF00, "error reset or no error"),
    (0x1000, 0xFF00, "generic error"),
    (0x2100, 0xFF00, "current, device input side"),
    (0x2200, 0xFF00, "current inside the device"),
    (0x2300, 0xFF00, "current, device output side"),
    (0x2000, 0xF000, "current"),
    (0x3100, 0xFF00, "mains voltage"),
    (0x3200, 0xFF00, "voltage inside the device"),
    (0x3300, 0xFF00, "output voltage"),
    (0x3000, 0xF000, "voltage"),
    (0x4100, 0xFF00, "ambient temperature"),
    (0x4200, 0xFF00, "device temperature"),
    (0x4000, 0xF000, "temperature"),
    (0x5000, 0xFF00, "device hardware"),
    (0x6100, 0xFF00, "internal software"),
    (0x6200, 0xFF00, "user software"),
    (0x6300, 0xFF00, "data set"),
    (0x6000, 0xF000, "device software"),
    (0x7000, 0xFF00, "additional modules"),
    (0x8110, 0xFFFF, "CAN overrun (objects lost)"),
    (0x8120, 0xFFFF, "CAN in error passive mode"),
    (0x8130, 0xFFFF, "life guard error or heartbeat error"),
    (0x8140, 0xFFFF, "recovered from bus off"),
    (0x8150, 0xFFFF, "CAN-ID collision"),
    (0x8100, 0xFF00, "communication"),
    (0x8210, 0xFFFF, "PDO not processed due to length error"),
    (0x8220, 0xFFFF, "PDO length exceeded"),
    (0x8230, 0xFFFF, "DAM MPDO not processed, destination object not available"),
    (0x8240, 0xFFFF, "unexpected SYNC data length"),
    (0x8250, 0xFFFF, "RPDO timeout"),
    (0x8200, 0xFF00, "protocol error"),
    (0x8000, 0xF000, "monitoring"),
    (0x9000, 0xFF00, "external error"),
    (0xF000, 0xFF00, "additional functions"),
    (0xFF00, 0xFF00, "device specific"),
)


def emergency_code_meaning(code: int) -> str:
    """What CiA 301 calls an EMCY error code: ``"current, device output side"`` for 0x2310."""
    for value, mask, meaning in EMERGENCY_CODE_MEANINGS:
        if code & mask == value:
            return meaning
    return "not an error code of CiA 301"


@dataclass
class EmergencyMessage:
    """One EMCY frame as received."""

    code: int
    register: int
    data: bytes
    time: float  # time.monotonic() at reception

    @property
    def text(self) -> str:
        """The code's meaning in CiA 301 (:func:`emergency_code_meaning`)."""
        return emergency_code_meaning(self.code)

    @property
    def clears(self) -> bool:
        """An "error reset / no error" EMCY (code 0x00xx) with the error register clear."""
        return self.code & 0xFF00 == 0 and self.register == 0

    def describe(self) -> str:
        return f"EMCY 0x{self.code:04X} {self.text} (error register 0x{self.register:02X})"

    def described(self) -> dict[str, Any]:
        """As a described value: the code, with its CiA 301 meaning and the error register's bits."""
        return {
            "value": self.code,
            "text": f"0x{self.code:04X} {self.text} (error register 0x{self.register:02X}: "
                    f"{describe_error_register(self.register)})",
        }


@dataclass
class NodeWatch:
    """What the network has heard from one node, updated on the receive thread."""

    node_id: int
    emergency_episode: FaultEpisode
    last_heartbeat: float | None = None  # time.monotonic() of the last heartbeat or boot-up
    nmt_state: int | None = None  # the last heartbeat's state byte (0 is a boot-up)
    bootups: int = 0
    heartbeats: int = 0  # boot-ups included
    left_operational: int = 0  # heartbeats not in OPERATIONAL that followed one in OPERATIONAL
    left_operational_to: int | None = None  # the state byte of the latest of those
    emergencies_received: int = 0
    bootup_seen: threading.Event = field(default_factory=threading.Event)
    heartbeat_seen: threading.Event = field(default_factory=threading.Event)
    emergencies: collections.deque[EmergencyMessage] = field(
        default_factory=lambda: collections.deque(maxlen=64)
    )

    def on_heartbeat(self, can_id: int, data: bytes, timestamp: float) -> None:
        if not data:
            return
        state = data[0] & 0x7F  # bit 7 is node guarding's toggle bit, reserved in a heartbeat
        if self.nmt_state == NMT_OPERATIONAL_STATE and state != NMT_OPERATIONAL_STATE:
            self.left_operational_to = state
            self.left_operational += 1
        self.last_heartbeat = time.monotonic()
        self.nmt_state = state
        self.heartbeats += 1
        if state == NMT_BOOTUP_STATE:
            self.bootups += 1
            self.bootup_seen.set()
        self.heartbeat_seen.set()

    def on_emergency(self, can_id: int, data: bytes, timestamp: float) -> None:
        if len(data) < 8:
            data = bytes(data) + bytes(8 - len(data))
        code, register, extra = _EMCY.unpack(bytes(data[:8]))
        emergency = EmergencyMessage(code, register, extra, time.monotonic())
        self.emergencies.append(emergency)
        self.emergencies_received += 1
        if emergency.clears:
            self.emergency_episode.ended(f"cleared by EMCY 0x{code:04X} (error reset)")
        elif code & 0xFF00:
            self.emergency_episode.occurred(emergency.describe(), kind=f"0x{code:04X}")

    def snapshot(self) -> tuple[int, int]:
        """The boot-up and left-OPERATIONAL counts now: the baseline of a supervision."""
        return self.bootups, self.left_operational


class NodeSupervisor:
    """The heartbeat consumer of CiA 301 for one node, evaluated by its owner without waiting.

    The rules are in the module docstring. Made by :meth:`CanOpenNetwork.supervise`; the owner
    calls :meth:`start` once the node is started, :meth:`check` from each ``read()``, and
    :meth:`close` when done. ``on_change`` runs inside those calls, on the owner's thread.
    """

    def __init__(
        self,
        network: CanOpenNetwork,
        watch: NodeWatch,
        who: str,
        timeout_s: float | None,
        on_change: SupervisionCallback | None = None,
        recover: Callable[[], None] | None = None,
        retry_s: float = 1.0,
        log_transitions: bool = True,
        hold_state_changes: bool = False,
    ) -> None:
        self.network = network
        self.hold_state_changes = hold_state_changes
        #: Lost by a change of NMT state that ``hold_state_changes`` keeps: no recovery until
        #: :meth:`release`.
        self.held = False
        self.watch = watch
        self.node_id = watch.node_id
        self.who = who
        self.timeout_s = timeout_s or None
        # A node started but heard in another state for this long after did not take the start.
        self._start_grace_s = self.timeout_s or 1.0
        self._on_change = on_change
        self._recover = recover
        self.retry_s = retry_s
        self.started = False
        self.lost = False
        self.closed = False
        self.reason: str | None = "not started"
        self.last_loss_reason: str | None = None
        self.losses = 0
        self.recoveries = 0
        self.recovery_failures = 0
        self._started_at = 0.0
        self._bootups = 0
        self._left_operational = 0
        self._heartbeats_at_loss = 0
        self._next_attempt = 0.0
        self._thread: threading.Thread | None = None
        self._result: BaseException | None = None
        self._recovered_snapshot: tuple[int, int] | None = None
        self._lost_episode = FaultEpisode(logger, who, "lost") if log_transitions else None
        self._recovery_episode = FaultEpisode(logger, who, "recovery failing")

    @property
    def healthy(self) -> bool:
        """Started, not lost and not closed (as of the last :meth:`check`)."""
        return self.started and not self.lost and not self.closed

    @property
    def recovering(self) -> bool:
        """A background recovery is under way."""
        return self._thread is not None

    def start(self, now: float | None = None, snapshot: tuple[int, int] | None = None) -> None:
        """The node was just started (it is or is about to be OPERATIONAL): watch it from now.

        After a loss this is its recovery: ``on_change(False, ...)`` is called. ``snapshot``
        (from :meth:`NodeWatch.snapshot`) is the baseline, when taken earlier than now.
        """
        if self.closed:
            return
        now = time.monotonic() if now is None else now
        self._bootups, self._left_operational = snapshot or self.watch.snapshot()
        self._started_at = now
        was_lost = self.lost
        self.started = True
        self.lost = False
        self.reason = None
        if was_lost:
            self.recoveries += 1
            self._recovery_episode.ended("ended: recovered")
            if self._lost_episode is not None:
                self._lost_episode.ended("ended: back in OPERATIONAL")
            self._notify(False, "back in OPERATIONAL")

    def check(self, now: float) -> bool:
        """Apply the rules (and move a recovery on); True while the node is healthy."""
        if not self.started or self.closed:
            return False
        if self.lost:
            self._progress_recovery(now)
            return not self.lost
        watch = self.watch
        last = watch.last_heartbeat
        if (  # the healthy case in one test; _loss_reason tells the rest apart
            self.network.receive_failure is None
            and watch.bootups == self._bootups
            and watch.left_operational == self._left_operational
            and watch.nmt_state == NMT_OPERATIONAL_STATE
            and (self.timeout_s is None or (last is not None and now - last <= self.timeout_s))
        ):
            return True
        reason = self._loss_reason(now)
        if reason is None:
            return True
        self._go_lost(now, reason)
        return False

    def release(self) -> None:
        """The owner's deliberate go-ahead: a held node is recovered once it is heard (as any other)."""
        if self.held:
            self.held = False
            logger.info("%s: released by its owner; recovering it", self.who)

    def lose(self, reason: str, now: float | None = None) -> None:
        """The owner found the node lost by a rule of its own (a PDO that stopped)."""
        if self.started and not self.lost and not self.closed:
            self._go_lost(time.monotonic() if now is None else now, reason)

    def close(self, timeout_s: float = 0.5) -> None:
        """Stop supervising: no more callbacks or recoveries; waits up to ``timeout_s`` for one."""
        if self.closed:
            return
        self.closed = True
        thread = self._thread
        if thread is not None:
            thread.join(timeout_s)
        self._recovery_episode.ended("given up: supervision closed")
        if self._lost_episode is not None:
            self._lost_episode.ended("given up: supervision closed")
        self.network._forget_supervisor(self)

    def _loss_reason(self, now: float) -> str | None:
        watch = self.watch
        failure = self.network.receive_failure
        if failure is not None:
            return f"the bus stopped receiving ({failure})"
        if watch.bootups != self._bootups:
            return "it sent a boot-up (it restarted)"
        if watch.left_operational != self._left_operational:
            return self._state_change(watch.left_operational_to)
        last = watch.last_heartbeat
        state = watch.nmt_state
        if (
            state is not None
            and state != NMT_OPERATIONAL_STATE
            and last is not None
            and last - self._started_at > self._start_grace_s
        ):
            return self._state_change(state)  # it did not take the start, or left
        timeout = self.timeout_s
        if timeout is not None:
            since = self._started_at if last is None or last < self._started_at else last
            age = now - since
            if age > timeout:
                return f"no heartbeat for {age * 1000:.0f} ms"
        return None

    def _state_change(self, state: int | None) -> str:
        """The reason for a loss by a change of NMT state; holds the node when told to."""
        reason = f"NMT state {describe_nmt_state(state)}"
        if self.hold_state_changes:
            self.held = True
            reason += ": held until reset"
        return reason

    def _go_lost(self, now: float, reason: str) -> None:
        self.lost = True
        self.reason = reason
        self.last_loss_reason = reason
        self.losses += 1
        self._heartbeats_at_loss = self.watch.heartbeats
        if self._lost_episode is not None:
            self._lost_episode.occurred(reason, kind="loss")
        self._notify(True, reason)
        self._progress_recovery(now)

    def _notify(self, lost: bool, reason: str) -> None:
        if self._on_change is not None:
            self._on_change(lost, reason)

    def _progress_recovery(self, now: float) -> None:
        watch = self.watch
        thread = self._thread
        if thread is not None:
            if thread.is_alive():
                return
            self._thread = None
            if self._result is None:
                self.start(now, self._recovered_snapshot)
            else:
                self.recovery_failures += 1
                self._recovery_episode.occurred(str(self._result), kind="failed attempt")
                self._next_attempt = now + self.retry_s
            return
        # Heard since the loss (or since the last attempt began); a restarted node that sends
        # no heartbeat (its 0x1017 back at 0) said enough with its boot-up.
        heard = watch.heartbeats != self._heartbeats_at_loss or watch.bootups != self._bootups
        if self.held:
            return
        if self._recover is None:
            if (
                watch.heartbeats != self._heartbeats_at_loss
                and watch.nmt_state == NMT_OPERATIONAL_STATE
                and watch.bootups == self._bootups
            ):
                self.start(now)
            return
        if not heard or now < self._next_attempt or self.closed:
            return
        # The next attempt needs the node heard again after this one started.
        self._heartbeats_at_loss = watch.heartbeats
        self._result = None
        self._thread = threading.Thread(
            target=self._run_recovery, name=f"canopen-recover-{self.node_id}", daemon=True
        )
        self._thread.start()

    def _run_recovery(self) -> None:
        try:
            self._recover()
            self._recovered_snapshot = self.watch.snapshot()
        except Exception as error:  # noqa: BLE001 - reported to the owner through check()
            self._result = error

    def diagnostics(self) -> dict[str, Any]:
        """State, reasons, NMT state, heartbeat age and the loss / recovery counts."""
        watch = self.watch
        last = watch.last_heartbeat
        if self.closed:
            state = "closed"
        elif not self.started:
            state = "not started"
        elif self.lost:
            state = "lost, held until reset" if self.held else "lost"
        else:
            state = "ok"
        return {
            "supervision": state,
            "reason": self.reason if self.lost else None,
            "last_loss_reason": self.last_loss_reason,
            "nmt_state": describe_nmt_state(watch.nmt_state),
            "heartbeat_age_s": None if last is None else time.monotonic() - last,
            "losses": self.losses,
            "recoveries": self.recoveries,
            "recovery_failures": self.recovery_failures,
            "recovering": self.recovering,
        }


def _guarded(callback: Any, what: str) -> Any:
    """Wrap a receive callback so an exception is logged instead of killing the notifier."""

    def guarded(can_id: int, data: bytes, timestamp: float) -> None:
        try:
            callback(can_id, data, timestamp)
        except Exception:  # noqa: BLE001 - a listener exception stops all reception
            logger.exception("error handling %s frame 0x%03X", what, can_id)

    return guarded


class _HeartbeatProducer:
    """The controller's heartbeat (state OPERATIONAL) every period, to absolute deadlines.

    Sent through :meth:`CanOpenNetwork.send`, so a failing bus (a hub that died, a link down)
    costs a counted send error, never the producer's thread: the heartbeat comes back with the
    bus. (python-can's own periodic task ends its thread on the first failed send, or logs a
    traceback each period when told to go on.)
    """

    def __init__(self, network: CanOpenNetwork, can_id: int, period_s: float) -> None:
        self.network = network
        self.can_id = can_id
        self.period_s = period_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"canopen-heartbeat-0x{can_id:03X}", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        frame = bytes([NMT_OPERATIONAL_STATE])
        due = time.monotonic()
        while not self._stop.wait(max(0.0, due + self.period_s - time.monotonic())):
            # the producer's own timing (the first heartbeat a period after the boot-up); stop()
            # ends the wait
            self.network.send(self.can_id, frame)
            due += self.period_s
            if due < time.monotonic() - self.period_s:  # a stall: on from now, not a burst
                due = time.monotonic()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not threading.current_thread():
            self._thread.join(1.0)


class _ReceiveFailure(can.Listener):
    """Takes the receive errors of a network's bus (python-can calls ``on_error``), so the
    notifier's thread lives on and the network knows its bus is gone."""

    def __init__(self, network: CanOpenNetwork) -> None:
        self.network = network

    def on_message_received(self, msg: can.Message) -> None:
        pass

    def stop(self) -> None:  # abstract in python-can < 4.5's Listener
        pass

    def on_error(self, exc: Exception) -> None:
        if self.network.receive_failure is None:
            self.network.receive_failure = str(exc) or type(exc).__name__
            logger.error("CAN bus %s stopped receiving: %s (every node on it is lost)",
                         self.network.description, self.network.receive_failure)


class CanOpenNetwork:
    """The controller's side of one CAN network, shared by the drivers on it."""

    def __init__(self, settings: CanOpenNetworkSettings, bus: can.BusABC | None = None) -> None:
        """``bus``: an already-open python-can bus to use instead of opening one from settings."""
        self.settings = settings
        self._given_bus = bus
        self.network: canopen.Network | None = None
        self._watches: dict[int, NodeWatch] = {}
        self._supervisors: dict[int, NodeSupervisor] = {}
        self._subscriptions: list[tuple[int, Any]] = []
        self._controller_heartbeat: Any = None
        self._lock = threading.Lock()
        self.send_errors = 0
        self.frames_sent = 0
        self.syncs_sent = 0
        self.last_send_error: str | None = None
        #: Why the bus stopped receiving (its transport went away), None while it receives: every
        #: node on it is lost from then on.
        self.receive_failure: str | None = None
        self._send_failures = FaultEpisode(logger, f"CAN bus {self.description}", "sends failing")
        # time.monotonic() just before each of the last SYNC_HISTORY SYNCs that went out.
        self._sync_times = [0.0] * SYNC_HISTORY
        self._sync_period: float | None = None  # the median interval between them
        self._sync_frame = PdoFrame(SYNC_COB_ID, _NO_DATA)
        #: time.monotonic() just before the latest SYNC went out (0.0: none yet). A PDO received
        #: after it answered it: :meth:`pdo_silence` has nothing to say then.
        self.last_sync_at = 0.0

    @property
    def description(self) -> str:
        return f"{self.settings.bus.interface}:{self.settings.bus.channel}"

    def open(self) -> None:
        """Open the bus and start the controller heartbeat; idempotent.

        Raises :class:`drivers.canbus.CanBusError` naming the bus when it cannot be opened.
        """
        if self.network is not None:
            return
        bus = self._given_bus
        if bus is None:
            bus = open_can_bus(self.settings.bus)  # CanBusError (a DriverError) says why not
        network = canopen.Network(bus)
        network.connect()
        # A bus whose receive fails (a hub's process that died) would otherwise end the notifier's
        # thread with a traceback; told here, the nodes on it are lost at their next check.
        network.notifier.add_listener(_ReceiveFailure(self))
        self.network = network
        if self.settings.controller_heartbeat_ms:
            # A heartbeat producer's first frame is its boot-up (CiA 301), the NMT master's too.
            self.send(0x700 + self.settings.controller_node_id, b"\x00")
            self._controller_heartbeat = _HeartbeatProducer(
                self, 0x700 + self.settings.controller_node_id, self.settings.controller_heartbeat_ms / 1000.0)
        logger.info("CANopen network %s open", self.description)

    def close(self) -> None:
        """Stop the controller heartbeat and release the bus; idempotent."""
        network, self.network = self.network, None
        if network is None:
            return
        if self._controller_heartbeat is not None:
            self._controller_heartbeat.stop()
            self._controller_heartbeat = None
        for can_id, callback in self._subscriptions:
            try:
                network.unsubscribe(can_id, callback)
            except (KeyError, ValueError):
                pass
        self._subscriptions.clear()
        try:
            network.disconnect()
        except (can.CanError, OSError) as error:
            logger.warning("closing CAN bus %s: %s", self.description, error)
        if self._given_bus is not None:
            self._given_bus = None
        logger.info("CANopen network %s closed", self.description)

    def __enter__(self) -> CanOpenNetwork:
        self.open()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def _require_open(self) -> canopen.Network:
        if self.network is None:
            raise DriverError(f"CANopen network {self.description} is not open")
        return self.network

    def subscribe(self, can_id: int, callback: Any, what: str) -> None:
        """Call ``callback(can_id, data, timestamp)`` on the receive thread for each frame."""
        network = self._require_open()
        guarded = _guarded(callback, what)
        network.subscribe(can_id, guarded)
        self._subscriptions.append((can_id, guarded))

    def watch(self, node_id: int, who: str | None = None) -> NodeWatch:
        """The record of heartbeats, boot-ups and EMCYs of ``node_id`` (created on first call).

        ``who`` names the node in the log (its EMCY episodes); the latest caller's name is kept.
        """
        with self._lock:
            watch = self._watches.get(node_id)
            if watch is None:
                episode = FaultEpisode(logger, who or f"CANopen node {node_id} on {self.description}", "EMCY")
                watch = NodeWatch(node_id, episode)
                self._watches[node_id] = watch
                self.subscribe(0x700 + node_id, watch.on_heartbeat, "heartbeat")
                self.subscribe(0x080 + node_id, watch.on_emergency, "EMCY")
            elif who is not None:
                watch.emergency_episode.who = who
            return watch

    def supervise(
        self,
        node_id: int,
        who: str | None = None,
        timeout_s: float | None = None,
        on_change: SupervisionCallback | None = None,
        recover: Callable[[], None] | None = None,
        retry_s: float = 1.0,
        log_transitions: bool = True,
        hold_state_changes: bool = False,
    ) -> NodeSupervisor:
        """Supervise ``node_id`` by the rules of the module docstring (one supervisor per node).

        ``timeout_s``: the heartbeat timeout (None: the node sends no heartbeat; boot-ups are
        still watched). ``on_change(lost, reason)`` is called on each transition. ``recover``:
        a blocking function that brings the node back (run on a background thread; it raises
        when it cannot). ``log_transitions``: log losses and recoveries as a fault episode (off
        when the owner logs them itself). ``hold_state_changes``: a node lost by a change of NMT
        state is recovered only after :meth:`NodeSupervisor.release`. Call
        :meth:`NodeSupervisor.start` once it is started.
        """
        who = who or f"CANopen node {node_id} on {self.description}"
        watch = self.watch(node_id, who)
        with self._lock:
            existing = self._supervisors.get(node_id)
            if existing is not None and not existing.closed:
                raise DriverError(
                    f"{who}: node {node_id} on {self.description} is already supervised "
                    f"(by {existing.who})"
                )
            supervisor = NodeSupervisor(
                self, watch, who, timeout_s, on_change, recover, retry_s, log_transitions, hold_state_changes
            )
            self._supervisors[node_id] = supervisor
        return supervisor

    def _forget_supervisor(self, supervisor: NodeSupervisor) -> None:
        with self._lock:
            if self._supervisors.get(supervisor.node_id) is supervisor:
                del self._supervisors[supervisor.node_id]

    def remote_node(self, node_id: int, object_dictionary: Any) -> canopen.RemoteNode:
        """The library's remote node for SDO access (added to the network on first call)."""
        network = self._require_open()
        with self._lock:
            node = network.nodes.get(node_id)
            if node is None:
                node = canopen.RemoteNode(node_id, object_dictionary)
                network.add_node(node)
            return node

    def send(self, can_id: int, data: bytes | bytearray | Sequence[int]) -> bool:
        """Send one frame; False (counted, logged) when the bus refused it."""
        network = self.network
        if network is None:
            return False
        try:
            network.send_message(can_id, data)
        except (can.CanError, OSError, RuntimeError) as error:
            return self._send_failed(can_id, error)
        self.frames_sent += 1
        if self._send_failures.active:
            self._send_failures.ended(f"ended: 0x{can_id:03X} sent")
        return True

    def pdo_frame(self, can_id: int, layout: struct.Struct) -> PdoFrame:
        """A frame for :meth:`send_pdo`: ``layout`` packs its data (``struct.Struct("")``: none)."""
        return PdoFrame(can_id, layout)

    def send_pdo(self, frame: PdoFrame, *values: int) -> bool:
        """Pack ``values`` into ``frame`` and send it, as :meth:`send` does (bus errors counted,
        never raised), without building a message: the hot path of a tick. Values the layout
        cannot hold raise ``struct.error`` (a caller's bug, not a bus fault)."""
        network = self.network
        if network is None:
            return False
        try:
            with network.send_lock:  # the frame's bytes are shared: packed and sent in one go
                if values:
                    frame.layout.pack_into(frame.data, 0, *values)
                network.bus.send(frame.message)
            network.check()  # a receive thread that died is an error here, as in send()
        except (can.CanError, OSError, RuntimeError) as error:
            return self._send_failed(frame.can_id, error)
        self.frames_sent += 1
        if self._send_failures.active:
            self._send_failures.ended(f"ended: 0x{frame.can_id:03X} sent")
        return True

    def _send_failed(self, can_id: int, error: BaseException) -> bool:
        self.send_errors += 1
        self.last_send_error = f"{type(error).__name__}: {error}"
        self._send_failures.occurred(
            f"send of 0x{can_id:03X} failed: {self.last_send_error}", kind="failed send"
        )
        return False

    def send_nmt(self, command: int, node_id: int) -> bool:
        """Send an NMT command to one node (0: all nodes)."""
        return self.send(0x000, bytes([command, node_id]))

    def send_sync(self) -> bool:
        """Send one SYNC (call once per control tick, after the drives' ``write()``)."""
        stamp = time.monotonic()  # before the send: an answer to this SYNC always comes later
        sent = self.send_pdo(self._sync_frame)
        if sent:
            syncs = self.syncs_sent
            self._sync_times[syncs % SYNC_HISTORY] = stamp
            self.last_sync_at = stamp
            syncs += 1
            self.syncs_sent = syncs
            if syncs % SYNC_HISTORY == 0 or syncs in (4, 8, 16, 32):
                self._measure_sync_period()
        return sent

    def _measure_sync_period(self) -> None:
        count = min(self.syncs_sent, SYNC_HISTORY)
        times = sorted(self._sync_times[:count]) if count < SYNC_HISTORY else sorted(self._sync_times)
        intervals = sorted(later - earlier for earlier, later in zip(times, times[1:]))
        self._sync_period = intervals[len(intervals) // 2] if intervals else None

    @property
    def sync_period(self) -> float | None:
        """The usual time between SYNCs in seconds (the median of the recent intervals)."""
        return self._sync_period

    def sync_sent_at(self, ago: int) -> float | None:
        """When the ``ago``-th latest SYNC went out (1: the latest); None if fewer were sent.

        ``ago`` is at most ``SYNC_HISTORY``.
        """
        count = self.syncs_sent
        if ago > count or not 1 <= ago <= SYNC_HISTORY:
            return None
        return self._sync_times[(count - ago) % SYNC_HISTORY]

    def pdo_silence(self, last_received: float | None, since: float, syncs: int, now: float) -> str | None:
        """Why a synchronous PDO counts as stopped, or None: ``syncs`` SYNCs went unanswered.

        ``last_received``: when the PDO last came (None: never); ``since``: when waiting for it
        began (the node was started), so the first PDO has ``syncs`` SYNCs to come. Counted in
        SYNCs that were sent, not in time: a host that stops sending SYNC is owed no PDO. A SYNC
        counts once it is half a SYNC period old (a fair chance to be answered), and the silence
        must also have lasted ``syncs`` SYNC periods, so the SYNCs of ticks run back to back after
        a stall are not held against the node.
        """
        period = self._sync_period
        if period is None:
            return None
        reference = since if last_received is None or last_received < since else last_received
        times = self._sync_times
        latest = self.syncs_sent - 1
        if times[latest % SYNC_HISTORY] <= reference:
            return None  # answered after the latest SYNC: the usual case
        kept = min(latest + 1, SYNC_HISTORY)
        fair = now - period / 2
        ago = 0  # how many SYNCs back from the latest: the first with a fair chance
        while True:
            if ago >= kept:
                return None
            sent_at = times[(latest - ago) % SYNC_HISTORY]
            if sent_at <= reference:
                return None
            if sent_at <= fair:
                break
            ago += 1
        oldest = ago + syncs - 1
        if oldest >= kept or times[(latest - oldest) % SYNC_HISTORY] <= reference:
            return None
        if now - reference < syncs * period:
            # SYNCs sent back to back (ticks caught up after a stall) are no SYNC periods of silence.
            return None
        return f"no TPDO for {(now - reference) * 1000:.0f} ms (the last {syncs} SYNCs got no answer)"

    def diagnostics(self) -> dict[str, Any]:
        """Bus-level counters: frames and SYNCs sent, send errors, receive thread health."""
        network = self.network
        notifier = network.notifier if network is not None else None
        receiving = notifier is not None and notifier.exception is None and self.receive_failure is None
        with self._lock:
            supervisors = list(self._supervisors.values())
        return {
            "bus": self.description,
            "open": network is not None,
            "receiving": receiving,
            "frames_sent": self.frames_sent,
            "syncs_sent": self.syncs_sent,
            "send_errors": self.send_errors,
            "last_send_error": self.last_send_error,
            "receive_failure": self.receive_failure,
            "nodes": {
                supervisor.node_id: (
                    f"lost: {supervisor.reason}" if supervisor.lost
                    else "ok" if supervisor.started else "not started"
                )
                for supervisor in supervisors
            },
        }


def sdo_upload(node: canopen.RemoteNode, index: int, subindex: int, who: str) -> bytes:
    """Read one object over SDO; :class:`SdoUnansweredError` when no answer came, a
    :class:`DriverError` naming ``who`` and the object when the node refused."""
    try:
        return node.sdo.upload(index, subindex)
    except canopen.SdoAbortedError as error:
        raise DriverError(
            f"{who}: SDO read of 0x{index:04X}:{subindex:02X} refused, abort code "
            f"0x{error.code:08X} ({error})"
        ) from error
    except (canopen.SdoCommunicationError, can.CanError, OSError) as error:
        raise SdoUnansweredError(
            f"{who}: SDO read of 0x{index:04X}:{subindex:02X} failed: {error}"
        ) from error


def read_unsigned32(node: canopen.RemoteNode, index: int, subindex: int, who: str) -> int:
    """An UNSIGNED32 object read over SDO (a :class:`DriverError` if it is not 4 bytes)."""
    data = sdo_upload(node, index, subindex, who)
    if len(data) != 4:
        raise DriverError(
            f"{who}: 0x{index:04X}:{subindex:02X} should be UNSIGNED32, the node sent {len(data)} "
            f"byte(s) ({bytes(data).hex() or 'nothing'})"
        )
    return _UNSIGNED32.unpack(data)[0]


def check_vendor_and_product(
    node: canopen.RemoteNode,
    who: str,
    vendor_id: int | None,
    product_code: int | None,
) -> None:
    """Compare 0x1018:01 / :02 with the configured values (each only when given).

    :class:`WrongDeviceError` naming both values when they differ.
    """
    for subindex, key, expected in ((1, "vendor_id", vendor_id), (2, "product_code", product_code)):
        if expected is None:
            continue
        found = read_unsigned32(node, IDENTITY, subindex, who)
        if found != expected:
            what = "vendor-ID" if subindex == 1 else "product code"
            raise WrongDeviceError(
                f"{who}: node {node.id} has {what} 0x{found:08X} (0x1018:{subindex:02X}), "
                f"the configuration expects {key} = 0x{expected:08X}"
            )


def reset_communication(
    network: CanOpenNetwork,
    node: canopen.RemoteNode,
    watch: NodeWatch,
    timeout_s: float,
    identify: Callable[[], None] | None = None,
) -> bool:
    """NMT reset communication of a node and wait for its boot-up; False when none came.

    ``identify`` (reads over SDO and raises when the node is the wrong device) runs before the
    reset when the node answers SDO now (so a wrong device is refused before anything is sent
    to it), else right after the boot-up, before any SDO write. A node whose last heartbeat
    said STOPPED serves no SDO (CiA 301) and is not asked before the reset.
    """
    identified = False
    if identify is not None and watch.nmt_state != NMT_STOPPED_STATE:
        tries, node.sdo.MAX_RETRIES = node.sdo.MAX_RETRIES, 1  # a probe: one SDO timeout at most
        try:
            identify()
            identified = True
        except SdoUnansweredError:
            pass  # not booted yet, or serving no SDO now: asked again after the boot-up
        finally:
            node.sdo.MAX_RETRIES = tries
    watch.bootup_seen.clear()
    network.send_nmt(NMT_RESET_COMMUNICATION, node.id)
    if not watch.bootup_seen.wait(timeout_s):
        return False
    if identify is not None and not identified:
        identify()
    return True


def sdo_download(node: canopen.RemoteNode, index: int, subindex: int, data: bytes, who: str) -> None:
    """Write one object over SDO; a :class:`DriverError` naming ``who`` and the object on failure."""
    try:
        node.sdo.download(index, subindex, data)
    except canopen.SdoAbortedError as error:
        raise DriverError(
            f"{who}: SDO write of 0x{index:04X}:{subindex:02X} refused, abort code "
            f"0x{error.code:08X} ({error})"
        ) from error
    except (canopen.SdoCommunicationError, can.CanError, OSError) as error:
        raise DriverError(
            f"{who}: SDO write of 0x{index:04X}:{subindex:02X} failed: {error}"
        ) from error


def pdo_entry(object_dictionary: Any, index: int, subindex: int = 0) -> int:
    """The 32-bit PDO mapping entry for an object (its length from the object dictionary)."""
    variable = object_dictionary[index]
    if not isinstance(variable, canopen.objectdictionary.ODVariable):
        variable = variable[subindex]
    return index << 16 | subindex << 8 | len(variable)


def configure_pdo(
    node: canopen.RemoteNode,
    communication_index: int,
    mapping_index: int,
    cob_id: int,
    transmission_type: int,
    entries: Sequence[int],
    who: str,
    event_timer_ms: int | None = None,
) -> None:
    """Map a PDO over SDO the CiA 301 way: invalidate, map, set type, validate."""
    sdo_download(node, communication_index, 1, struct.pack("<I", cob_id | 0x8000_0000), who)
    sdo_download(node, communication_index, 2, struct.pack("<B", transmission_type), who)
    if event_timer_ms is not None:
        sdo_download(node, communication_index, 5, struct.pack("<H", event_timer_ms), who)
    sdo_download(node, mapping_index, 0, b"\x00", who)
    for subindex, entry in enumerate(entries, start=1):
        sdo_download(node, mapping_index, subindex, struct.pack("<I", entry), who)
    sdo_download(node, mapping_index, 0, struct.pack("<B", len(entries)), who)
    sdo_download(node, communication_index, 1, struct.pack("<I", cob_id), who)
