"""A simulated ODrive controller (ASCII protocol, firmware 0.5.x) on a serial port or pty.

It reads and answers lines as the firmware does (``Firmware/communication/ascii_protocol.cpp``):
a line ends at ``\\r``, ``\\n`` or ``!``; ``;`` starts a comment; a line with a wrong checksum is
ignored; the command is the line's first letter and its arguments are scanned like the
firmware's ``sscanf`` (``v 0 1.5``, ``v0 1.5`` and ``v 0 1.5 0`` are one command); error cases
are answered with the firmware's error lines (``invalid command format``, ``invalid motor N``,
``invalid property``, ``not implemented``, ``unknown command``, the last also for an empty
line); replies end in CRLF and carry a checksum when the request did.

Two axes. The velocity follows the command at ``acceleration_rpm_s`` in closed loop and coasts
down at that rate otherwise; an error (``inject_error``) brakes the axis to idle until ``sc``.
A stall (:meth:`SimulatedSerialDrive.stall`, a blocked motor) holds the axis's velocity at 0 and
its position where it stands while the controller notices nothing: the axis stays in closed loop
without an error, and takes velocity commands as before; once :meth:`~SimulatedSerialDrive.end_stall`
frees it, the velocity ramps toward the command again.
``axis<m>.requested_state`` reads 0 once taken, as in the firmware, and any write to it while the
axis is in closed loop ends the closed-loop handler (the firmware's ``axis.cpp``): the motor is
disarmed (counted in ``disarms``); a request for closed loop again re-arms it with the velocity
integrator zeroed (counted in ``rearms``), which shows as a dip of the velocity by
``REARM_VELOCITY_DIP``. An unknown state number sets the axis error ``INVALID_STATE`` (0x1).

Firmware version (``firmware``, default 0.5.6) as read from ``fw_version_*``; older versions
answer as those did: before 0.5.2 there is no ``sc`` and an empty line gets no answer; before
0.5.4 ``r axis<m>.error`` answers ``0d`` and ``w axis<m>.requested_state N`` answers
``not implemented``; before 0.5 ``v`` and ``f`` are in counts/s and counts (8192 a turn).

Fault injection: :meth:`~SimulatedSerialDrive.stall`, ``garbage`` (each answer is replaced by random bytes and a newline),
``silent`` (no answers, though requests are still obeyed), ``scripted_replies`` (lines that
start with a given text are answered with a given line instead of being obeyed), and
:meth:`SimulatedSerialDrive.disconnect` (closes its port; killing the pty pair makes both ends
vanish). :meth:`SimulatedSerialDrive.hold` makes requests wait until
:meth:`~SimulatedSerialDrive.release`, for tests that need the driver's exchange busy at a known
moment. What the driver sent is kept: ``velocity_commands`` and ``state_requests`` (recent ones,
in order), ``error_clears``, ``disarms``, ``rearms``, ``error_replies``.

Command line (``ladder sim serial`` calls :func:`main`; see ``--help``)::

    python -m drivers.serial.sim --pty-dir /tmp/cart      # makes a pty pair, prints the driver's path
    python -m drivers.serial.sim --port /dev/ttyUSB0 --firmware 0.5.4

It prints ``ready <path for the driver>`` and runs until SIGTERM/SIGINT.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import random
import re
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import serial

from drivers.serial.protocol import (
    AXIS_CLOSED_LOOP,
    AXIS_IDLE,
    AXIS_STATES,
    AXIS_UNDEFINED,
    INVALID_COMMAND_FORMAT,
    INVALID_PROPERTY,
    NOT_IMPLEMENTED,
    UNKNOWN_COMMAND,
    checksum,
)
from drivers.serial.ptypair import PtyPair, PtyPairError
from drivers.sim_commands import ArgumentParser, number_in

logger = logging.getLogger("ladder.drivers.serial.sim")

FIRMWARE_LINE_LENGTH = 256  # longer lines are dropped up to the next line end
LINE_ENDS = frozenset(b"\r\n!")
AXIS_ERROR_INVALID_STATE = 0x1
COUNTS_PER_TURN = 8192  # firmware before 0.5 spoke counts and counts/s
REARM_VELOCITY_DIP = 0.5  # share of the velocity lost when closed loop is re-armed
DEFAULT_FIRMWARE = (0, 5, 6)
_UINT32 = 1 << 32
# What the firmware's sscanf conversions accept after skipping white space.
_SCAN_UNSIGNED = re.compile(r"\s*([+-]?\d+)")
_SCAN_FLOAT = re.compile(r"\s*([+-]?(?:inf(?:inity)?|nan|(?:\d+\.?\d*|\.\d+)(?:e[+-]?\d+)?))", re.IGNORECASE)
_SCAN_WORD = re.compile(r"\s*(\S{1,255})")
_SCAN_INTEGER = re.compile(r"\s*([+-]?\d+)")


def parse_firmware_version(text: str) -> tuple[int, int, int]:
    """``"0.5.6"`` as ``(0, 5, 6)``; ValueError naming the text otherwise."""
    parts = text.split(".")
    if len(parts) != 3 or not all(part.isdigit() and int(part) <= 255 for part in parts):
        raise ValueError(f"firmware version must be MAJOR.MINOR.REVISION (each 0-255), got {text!r}")
    major, minor, revision = (int(part) for part in parts)
    return major, minor, revision


def _scan(text: str, conversions: str) -> list[str]:
    """The fields ``sscanf(text, "<verb> %c %c ...")`` would convert, stopping at the first miss.

    ``conversions`` holds ``u`` (unsigned), ``f`` (float) or ``s`` (word) per field; ``text`` starts
    after the verb letter.
    """
    patterns = {"u": _SCAN_UNSIGNED, "f": _SCAN_FLOAT, "s": _SCAN_WORD}
    fields: list[str] = []
    position = 0
    for conversion in conversions:
        match = patterns[conversion].match(text, position)
        if match is None:
            break
        fields.append(match.group(1))
        position = match.end()
    return fields


def _as_unsigned(field: str) -> int:
    """A ``%u`` field as C stores it in an unsigned int (negative numbers wrap)."""
    return min(int(field), _UINT32 - 1) % _UINT32


def _scan_integer(value: str) -> int | None:
    match = _SCAN_INTEGER.match(value)
    return int(match.group(1)) if match else None


def _scan_float(value: str) -> float | None:
    match = _SCAN_FLOAT.match(value)
    return float(match.group(1)) if match else None


@dataclass
class _Property:
    read: Callable[[], str]
    write: Callable[[str], bool] | None = None  # False: the value did not convert


class SimulatedSerialDrive:
    """Answers the protocol on ``port`` from its own thread; two axes."""

    def __init__(
        self,
        port: str,
        baudrate: int = 115200,
        acceleration_rpm_s: float = 3000.0,
        firmware: tuple[int, int, int] = DEFAULT_FIRMWARE,
    ) -> None:
        self.port_path = port
        self.baudrate = baudrate
        self.acceleration_rpm_s = acceleration_rpm_s
        self.firmware = tuple(firmware)
        self.garbage = False
        self.silent = False
        #: Lines starting with a key are answered with its value instead of being obeyed: a
        #: firmware error line ("not implemented") or a bad value, for tests of the driver.
        self.scripted_replies: dict[str, str] = {}
        self.lock = threading.Lock()
        self.command_turns_s = [0.0, 0.0]
        self.velocity_turns_s = [0.0, 0.0]
        self.position_turns = [0.0, 0.0]
        self.axis_state = [AXIS_IDLE, AXIS_IDLE]
        self.error = [0, 0]
        self.stalled = [False, False]  # fault injection: the motor is blocked (see stall())
        self.vbus_voltage = 24.0
        self.requests = 0
        self.error_replies = 0  # requests answered with one of the firmware's error lines
        self.ignored_lines = 0  # bad checksum or too long: no answer, as the firmware
        self.error_clears = 0
        self.disarms = [0, 0]  # requested_state writes that ended closed loop
        self.rearms = [0, 0]  # ... of which asked for closed loop again (integrator zeroed)
        self.velocity_commands: deque[tuple[int, float]] = deque(maxlen=1024)  # (motor, turns/s)
        self.state_requests: deque[tuple[int, int]] = deque(maxlen=1024)  # (motor, state)
        self.request_held = threading.Event()  # set while a request waits in hold()
        self._released = threading.Event()
        self._released.set()
        self._last_step = time.monotonic()
        self._random = random.Random(7)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._port: serial.Serial | None = None
        self._properties = self._make_properties()

    # --- lifecycle -------------------------------------------------------------------

    def start(self) -> SimulatedSerialDrive:
        """Open the port and start answering."""
        self._port = serial.Serial(self.port_path, self.baudrate, timeout=0.05)
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="serial-sim", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop answering and close the port; idempotent."""
        self._stop.set()
        self._released.set()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None

    disconnect = stop

    def hold(self) -> None:
        """Make requests wait until :meth:`release`; ``request_held`` is set once one waits."""
        self.request_held.clear()
        self._released.clear()

    def release(self) -> None:
        """Answer held and later requests again."""
        self._released.set()
        self.request_held.clear()

    def inject_error(self, code: int, motor: int = 0) -> None:
        """Set an axis error (the axis brakes and goes idle)."""
        with self.lock:
            self._step()
            self.error[motor] |= code
            self.axis_state[motor] = AXIS_IDLE

    def stall(self, motor: int = 0) -> None:
        """Block the axis's motor: its velocity drops to 0 and stays there, unnoticed by the
        controller (closed loop, no error), until :meth:`end_stall`."""
        with self.lock:
            self._step()
            self.stalled[motor] = True
            self.velocity_turns_s[motor] = 0.0

    def end_stall(self, motor: int = 0) -> None:
        """Free the axis's motor: its velocity follows the command again."""
        with self.lock:
            self._step()
            self.stalled[motor] = False

    def __enter__(self) -> SimulatedSerialDrive:
        return self.start()

    def __exit__(self, *exc_info: object) -> None:
        self.stop()

    # --- the model -------------------------------------------------------------------

    @property
    def _old_units(self) -> bool:
        return self.firmware < (0, 5, 0)

    def _step(self) -> None:
        now = time.monotonic()
        elapsed, self._last_step = now - self._last_step, now
        rate = self.acceleration_rpm_s / 60.0 * elapsed
        for motor in (0, 1):
            if self.stalled[motor]:
                self.velocity_turns_s[motor] = 0.0
                continue
            running = self.axis_state[motor] == AXIS_CLOSED_LOOP and not self.error[motor]
            target = self.command_turns_s[motor] if running else 0.0
            velocity = self.velocity_turns_s[motor]
            self.velocity_turns_s[motor] = velocity + max(-rate, min(rate, target - velocity))
            self.position_turns[motor] += self.velocity_turns_s[motor] * elapsed

    def _request_state(self, motor: int, state: int) -> None:
        """A write to requested_state, taken at once (``axis.cpp``'s state machine loop)."""
        self.state_requests.append((motor, state))
        if state == AXIS_UNDEFINED:
            return  # "no request": the running state goes on
        self.error[motor] &= ~AXIS_ERROR_INVALID_STATE  # each new request clears it
        if self.axis_state[motor] == AXIS_CLOSED_LOOP:
            self.disarms[motor] += 1
        if state == AXIS_CLOSED_LOOP:
            if self.error[motor]:
                self.axis_state[motor] = AXIS_IDLE  # arming fails on a pending error
                return
            if self.axis_state[motor] == AXIS_CLOSED_LOOP:
                self.rearms[motor] += 1
                self.velocity_turns_s[motor] *= 1.0 - REARM_VELOCITY_DIP
            self.axis_state[motor] = AXIS_CLOSED_LOOP
        elif state in AXIS_STATES:
            # Idle, or a calibration sequence (not modelled: it ends at once, in idle).
            self.axis_state[motor] = AXIS_IDLE
        else:
            self.error[motor] |= AXIS_ERROR_INVALID_STATE
            self.axis_state[motor] = AXIS_IDLE

    def _make_properties(self) -> dict[str, _Property]:
        def constant(value: str) -> _Property:
            return _Property(lambda: value)

        def unsigned_text(value: int) -> str:
            # Before 0.5.4, unsigned int properties were printed with "%ud".
            return f"{value}d" if self.firmware < (0, 5, 4) else str(value)

        def float_text(value: float) -> str:
            return f"{value:f}"[:9]  # the firmware's reply buffer holds 9 characters

        major, minor, revision = self.firmware
        properties = {
            "fw_version_major": constant(str(major)),
            "fw_version_minor": constant(str(minor)),
            "fw_version_revision": constant(str(revision)),
            "fw_version_unreleased": constant("0"),
            "hw_version_major": constant("3"),
            "hw_version_minor": constant("6"),
            "hw_version_variant": constant("56"),
            "vbus_voltage": _Property(lambda: float_text(self.vbus_voltage)),
        }
        for motor in (0, 1):
            axis = f"axis{motor}"

            def write_requested_state(value: str, motor: int = motor) -> bool:
                if self.firmware < (0, 5, 4):
                    return False  # "not implemented": the enum did not convert on those builds
                state = _scan_integer(value)
                if state is None:
                    return False
                self._request_state(motor, state % 256)  # the enum is stored in a byte
                return True

            def write_error(value: str, motor: int = motor) -> bool:
                code = _scan_integer(value)
                if code is None:
                    return False
                self.error[motor] = code % _UINT32
                return True

            def write_input_velocity(value: str, motor: int = motor) -> bool:
                velocity = _scan_float(value)
                if velocity is None:
                    return False
                if math.isfinite(velocity):
                    self.command_turns_s[motor] = velocity
                return True

            properties.update({
                f"{axis}.current_state": _Property(lambda motor=motor: str(self.axis_state[motor])),
                f"{axis}.requested_state": _Property(lambda: str(AXIS_UNDEFINED), write_requested_state),
                f"{axis}.error": _Property(lambda motor=motor: unsigned_text(self.error[motor]), write_error),
                f"{axis}.controller.input_vel": _Property(
                    lambda motor=motor: float_text(self.command_turns_s[motor]), write_input_velocity
                ),
                f"{axis}.encoder.pos_estimate": _Property(
                    lambda motor=motor: float_text(self.position_turns[motor])
                ),
                f"{axis}.encoder.vel_estimate": _Property(
                    lambda motor=motor: float_text(self.velocity_turns_s[motor])
                ),
            })
        return properties

    # --- the protocol ----------------------------------------------------------------

    def process_line(self, line: bytes) -> list[bytes]:
        """What the controller sends back for one line (without its line end), as bytes."""
        line = line.split(b";", 1)[0]  # a comment
        star = line.find(b"*")
        use_checksum = 0 <= star < len(line) - 1
        if use_checksum:
            given = _SCAN_UNSIGNED.match(line[star + 1:].decode("latin-1"))
            if given is None or _as_unsigned(given.group(1)) != checksum(line[:star]):
                with self.lock:
                    self.ignored_lines += 1
                return []
            line = line[:star]
        command = line.decode("latin-1")
        with self.lock:
            self._step()
            scripted = [
                reply for prefix, reply in tuple(self.scripted_replies.items()) if command.startswith(prefix)
            ]
            replies = scripted[:1] or self._answer(command)
            self.error_replies += sum(
                reply in _ERROR_TEXTS or reply.startswith("invalid motor") for reply in replies
            )
        return [_encode_reply(reply, use_checksum) for reply in replies]

    def _answer(self, command: str) -> list[str]:
        verb, arguments = command[:1], command[1:]
        if verb == "v":
            return self._velocity(arguments)
        if verb == "f":
            return self._feedback(arguments)
        if verb == "r":
            return self._read(arguments)
        if verb == "w":
            return self._write(arguments)
        if verb == "s":
            if arguments[:1] == "c" and self.firmware >= (0, 5, 2):
                self.error = [0, 0]
                self.error_clears += 1
            return []  # ss, se, sr and any other s...: no answer either
        if verb in ("p", "q", "c", "t", "u"):
            # Position, torque, trajectory and watchdog commands: checked as the firmware does,
            # otherwise not modelled (this simulator follows velocity commands only).
            return self._motor_fields(arguments, "u" if verb == "u" else "uff")[1]
        if verb == "i":
            major, minor, revision = self.firmware
            return ["Hardware version: 3.6-56V", f"Firmware version: {major}.{minor}.{revision}",
                    "Serial number: 2061376D5753"]
        if verb in ("h", "e"):
            return []  # help text and encoder commands: not modelled
        if verb == "" and self.firmware < (0, 5, 2):
            return []
        return [UNKNOWN_COMMAND]

    def _motor_fields(self, arguments: str, conversions: str) -> tuple[list[str], list[str]]:
        """The scanned fields and, when they do not make a command, the firmware's error line."""
        fields = _scan(arguments, conversions)
        if len(fields) < min(2, len(conversions)):
            return fields, [INVALID_COMMAND_FORMAT]
        motor = _as_unsigned(fields[0])
        if motor >= 2:
            return fields, [f"invalid motor {motor}"]
        return fields, []

    def _velocity(self, arguments: str) -> list[str]:
        fields, error = self._motor_fields(arguments, "uff")
        if error:
            return error
        motor, velocity = _as_unsigned(fields[0]), float(fields[1])
        if self._old_units:
            velocity /= COUNTS_PER_TURN
        self.velocity_commands.append((motor, velocity))
        if math.isfinite(velocity):
            self.command_turns_s[motor] = velocity
        return []

    def _feedback(self, arguments: str) -> list[str]:
        fields, error = self._motor_fields(arguments, "u")
        if error:
            return error
        motor = _as_unsigned(fields[0])
        scale = COUNTS_PER_TURN if self._old_units else 1
        return [f"{self.position_turns[motor] * scale:f} {self.velocity_turns_s[motor] * scale:f}"]

    def _read(self, arguments: str) -> list[str]:
        fields = _scan(arguments, "s")
        if not fields:
            return [INVALID_COMMAND_FORMAT]
        prop = self._properties.get(fields[0])
        if prop is None:
            return [INVALID_PROPERTY]
        return [prop.read()]

    def _write(self, arguments: str) -> list[str]:
        fields = _scan(arguments, "ss")
        if not fields:
            return [INVALID_COMMAND_FORMAT]
        prop = self._properties.get(fields[0])
        if prop is None:
            return [INVALID_PROPERTY]
        # A write without a value reads an unset buffer in the firmware; here it does not convert.
        if prop.write is None or len(fields) < 2 or not prop.write(fields[1]):
            return [NOT_IMPLEMENTED]
        return []

    def _run(self) -> None:
        port = self._port
        assert port is not None
        buffer = bytearray()
        dropping = False  # inside a line that grew too long: skip to its end
        try:
            while not self._stop.is_set():
                try:
                    data = port.read(max(1, port.in_waiting))
                except (serial.SerialException, OSError) as error:
                    logger.info("serial sim: port gone: %s", error)
                    return
                for byte in data:
                    if byte not in LINE_ENDS:
                        if not dropping:
                            buffer.append(byte)
                            if len(buffer) >= FIRMWARE_LINE_LENGTH:
                                buffer.clear()
                                dropping = True
                                with self.lock:
                                    self.ignored_lines += 1
                        continue
                    if dropping:
                        dropping = False
                        continue
                    line = bytes(buffer)
                    buffer.clear()
                    if not self._serve(port, line):
                        return
        finally:
            port.close()

    def _serve(self, port: serial.Serial, line: bytes) -> bool:
        """Answer one line; False once the port is gone."""
        if not self._released.is_set():
            self.request_held.set()
            self._released.wait()
        self.requests += 1
        replies = self.process_line(line)
        if not replies or self.silent:
            return True
        if self.garbage:
            replies = [self._garbage_line() for _ in replies]
        try:
            port.write(b"".join(replies))
        except (serial.SerialException, OSError):
            return False
        return True


    def _garbage_line(self) -> bytes:
        data = bytes(self._random.randrange(256) for _ in range(self._random.randrange(1, 30)))
        return data.replace(b"\n", b"") + b"\n"


_ERROR_TEXTS = frozenset({INVALID_COMMAND_FORMAT, INVALID_PROPERTY, NOT_IMPLEMENTED, UNKNOWN_COMMAND})


def _encode_reply(text: str, with_checksum: bool) -> bytes:
    payload = text.encode("latin-1")
    if with_checksum:
        payload += b"*%d" % checksum(payload)
    return payload + b"\r\n"


DESCRIPTION = """\
Run a simulated ODrive controller (ASCII protocol, firmware 0.5.x)
until SIGTERM or Ctrl-C.

Where it serves: --pty-dir DIR makes a linked pty pair in DIR (needs
socat) and serves on one end; --port PATH serves on an existing serial
port. Either way it prints "ready <path>": the path the driver opens.

It answers as the firmware does: error lines for unknown or malformed
commands, CRLF line ends, checksums, ';' comments, requested_state
reading 0 once taken, and a disarm / re-arm when requested_state is
written while the axis is in closed loop. --firmware sets the version
it reports, and for versions before 0.5.4 it answers as those did.

Fault modes: --garbage answers every request with random bytes;
--silent answers nothing (requests are still obeyed).
"""


def _firmware_argument(text: str) -> tuple[int, int, int]:
    try:
        return parse_firmware_version(text)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


def build_parser(prog: str | None = None) -> argparse.ArgumentParser:
    """The command line of :func:`main`."""
    parser = ArgumentParser(
        prog=prog or "python -m drivers.serial.sim",
        description=DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    where = parser.add_mutually_exclusive_group(required=True)
    where.add_argument("--port", metavar="PATH", help="serve on this serial port (e.g. /dev/ttyUSB0)")
    where.add_argument(
        "--pty-dir", metavar="DIR",
        help="make a pty pair in this folder (odrive-driver, odrive-device) and serve on the device end",
    )
    parser.add_argument("--baudrate", type=number_in(1, 10_000_000, integer=True, what="a baud rate"), default=115200,
                        help="baud rate of the port (default: 115200)")
    parser.add_argument(
        "--firmware", type=_firmware_argument, default=".".join(map(str, DEFAULT_FIRMWARE)), metavar="X.Y.Z",
        help="firmware version to report in fw_version_* and to answer as (default: %(default)s)",
    )
    parser.add_argument(
        "--acceleration-rpm-s", type=number_in(0, 1e7, above_low=True, what="rpm per second"), default=3000.0,
        metavar="RPM_S",
        help="how fast the velocity follows the command, in rpm per second (default: 3000)",
    )
    parser.add_argument("--garbage", action="store_true", help="answer every request with random bytes")
    parser.add_argument("--silent", action="store_true", help="answer nothing (requests are still obeyed)")
    return parser


def main(argv: Sequence[str] | None = None, prog: str | None = None) -> int:
    """Run a simulated serial controller until SIGTERM/SIGINT (see the module docstring)."""
    parser = build_parser(prog)
    arguments = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(name)s: %(message)s")
    pair = None
    if arguments.pty_dir:
        if not os.path.isdir(arguments.pty_dir):
            parser.error(f"--pty-dir {arguments.pty_dir}: no such folder")
        try:
            pair = PtyPair(arguments.pty_dir, "odrive").start()
        except (PtyPairError, OSError) as error:
            print(f"error {error}", file=sys.stderr, flush=True)
            return 1
        device_port, driver_port = pair.device_end, pair.driver_end
    else:
        device_port = driver_port = arguments.port
    done = threading.Event()
    for signal_number in (signal.SIGTERM, signal.SIGINT):
        signal.signal(signal_number, lambda *_: done.set())
    try:
        simulator = SimulatedSerialDrive(
            device_port, arguments.baudrate, arguments.acceleration_rpm_s, arguments.firmware
        )
        simulator.garbage = arguments.garbage
        simulator.silent = arguments.silent
        simulator.start()
    except serial.SerialException as error:
        print(f"error {error}", file=sys.stderr, flush=True)
        if pair:
            pair.stop()
        return 1
    print(f"ready {driver_port}", flush=True)
    done.wait()
    simulator.stop()
    if pair:
        pair.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
