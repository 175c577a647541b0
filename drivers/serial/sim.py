"""A simulated ODrive-style controller (:mod:`drivers.serial.protocol`) on a serial port or pty.

Same velocity dynamics as the simulated Modbus drive: in closed loop the velocity ramps toward
the command at ``acceleration_rpm_s``; idle, it coasts down at the same rate; with an error set
(``inject_error``) it brakes to zero and stays idle until ``sc``. Malformed requests are
answered with nothing (as ODrive does) and counted.

Fault injection: ``garbage`` (each answer is replaced by random bytes and a newline),
``silent`` (no answers), and :meth:`SimulatedSerialDrive.disconnect` (closes its port; killing
the pty pair makes both ends vanish). :meth:`SimulatedSerialDrive.hold` makes requests wait
until :meth:`~SimulatedSerialDrive.release`, for tests that need the driver's exchange busy at a
known moment. What the driver sent is kept: ``velocity_commands`` and ``state_requests`` (recent
ones, in order) and ``error_clears``.

Command line (a later ``ladder sim`` verb calls :func:`main`)::

    python -m drivers.serial.sim --pty-dir /tmp/cart      # makes a pty pair, prints the driver's path
    python -m drivers.serial.sim --port /dev/ttyUSB0

It prints ``ready <path for the driver>`` and runs until SIGTERM/SIGINT.
"""

from __future__ import annotations

import argparse
import logging
import random
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import Sequence

import serial

from drivers.serial.protocol import (
    AXIS_CLOSED_LOOP,
    AXIS_IDLE,
    INVALID_PROPERTY,
    ProtocolError,
    encode_line,
    parse_request,
)
from drivers.serial.ptypair import PtyPair

logger = logging.getLogger("ladder.drivers.serial.sim")


class SimulatedSerialDrive:
    """Answers the protocol on ``port`` from its own thread; two axes."""

    def __init__(self, port: str, baudrate: int = 115200, acceleration_rpm_s: float = 3000.0) -> None:
        self.port_path = port
        self.baudrate = baudrate
        self.acceleration_rpm_s = acceleration_rpm_s
        self.garbage = False
        self.silent = False
        self.lock = threading.Lock()
        self.command_turns_s = [0.0, 0.0]
        self.velocity_turns_s = [0.0, 0.0]
        self.position_turns = [0.0, 0.0]
        self.axis_state = [AXIS_IDLE, AXIS_IDLE]
        self.error = [0, 0]
        self.bad_requests = 0
        self.requests = 0
        self.error_clears = 0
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
            self.error[motor] = code
            self.axis_state[motor] = AXIS_IDLE

    def _step(self) -> None:
        now = time.monotonic()
        elapsed, self._last_step = now - self._last_step, now
        rate = self.acceleration_rpm_s / 60.0 * elapsed
        for motor in (0, 1):
            running = self.axis_state[motor] == AXIS_CLOSED_LOOP and not self.error[motor]
            target = self.command_turns_s[motor] if running else 0.0
            velocity = self.velocity_turns_s[motor]
            self.velocity_turns_s[motor] = velocity + max(-rate, min(rate, target - velocity))
            self.position_turns[motor] += self.velocity_turns_s[motor] * elapsed

    def _answer(self, line: bytes) -> str | None:
        request = parse_request(line)
        with self.lock:
            self._step()
            if request.verb == "v":
                self.command_turns_s[request.motor] = request.value
                self.velocity_commands.append((request.motor, request.value))
                return None
            if request.verb == "f":
                motor = request.motor
                return f"{self.position_turns[motor]:.4f} {self.velocity_turns_s[motor]:.4f}"
            if request.verb == "sc":
                self.error = [0, 0]
                self.error_clears += 1
                return None
            axis, _, name = (request.prop or "").partition(".")
            if axis not in ("axis0", "axis1"):
                return INVALID_PROPERTY
            motor = int(axis[-1])
            if request.verb == "r":
                if name == "current_state":
                    return str(self.axis_state[motor])
                if name == "error":
                    return str(self.error[motor])
                if name == "requested_state":
                    return str(self.axis_state[motor])
                return INVALID_PROPERTY
            if name == "requested_state" and request.value in (AXIS_IDLE, AXIS_CLOSED_LOOP):
                self.state_requests.append((motor, int(request.value)))
                if not self.error[motor]:
                    self.axis_state[motor] = int(request.value)
                return None
            return INVALID_PROPERTY

    def _run(self) -> None:
        port = self._port
        assert port is not None
        try:
            while not self._stop.is_set():
                try:
                    line = port.readline()
                except (serial.SerialException, OSError) as error:
                    logger.info("serial sim: port gone: %s", error)
                    return
                if not line:
                    continue
                if not self._released.is_set():
                    self.request_held.set()
                    self._released.wait()
                self.requests += 1
                try:
                    answer = self._answer(line)
                    with_checksum = b"*" in line
                except ProtocolError as error:
                    self.bad_requests += 1
                    logger.debug("serial sim: bad request: %s", error)
                    continue
                if answer is None or self.silent:
                    continue
                if self.garbage:
                    data = bytes(self._random.randrange(256) for _ in range(self._random.randrange(1, 30)))
                    payload = data.replace(b"\n", b"") + b"\n"
                else:
                    payload = encode_line(answer, with_checksum)
                try:
                    port.write(payload)
                except (serial.SerialException, OSError):
                    return
        finally:
            port.close()

    def __enter__(self) -> SimulatedSerialDrive:
        return self.start()

    def __exit__(self, *exc_info: object) -> None:
        self.stop()


def main(argv: Sequence[str] | None = None) -> int:
    """Run a simulated serial controller until SIGTERM/SIGINT (see the module docstring)."""
    parser = argparse.ArgumentParser(prog="python -m drivers.serial.sim", description=__doc__.split("\n")[0])
    where = parser.add_mutually_exclusive_group(required=True)
    where.add_argument("--port", help="serve on this serial port")
    where.add_argument("--pty-dir", help="make a pty pair in this folder and serve on one end")
    parser.add_argument("--baudrate", type=int, default=115200)
    arguments = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(name)s: %(message)s")
    pair = None
    if arguments.pty_dir:
        pair = PtyPair(arguments.pty_dir, "odrive").start()
        device_port, driver_port = pair.device_end, pair.driver_end
    else:
        device_port = driver_port = arguments.port
    done = threading.Event()
    for signal_number in (signal.SIGTERM, signal.SIGINT):
        signal.signal(signal_number, lambda *_: done.set())
    try:
        simulator = SimulatedSerialDrive(device_port, arguments.baudrate).start()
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
