"""After a link loss the first words a VFD receives are 0 / 0, whatever was queued before it.

A mutation that keeps the driver's queued control word and setpoint across a link loss survived
every test and scenario: a control tick before the reconnect masks it (read() sees the loss and
write() sends disabled). It shows when the driver's exchange thread reconnects on its own before
any tick: a write() was already waiting when the connection dropped (a gateway that closed it, a
device that restarted at once), while Control waits out its retry delay after an exception. So
here the drive is not ticked after the loss: the connection is cut under a held exchange, the
next connection reaches a new device, and what that device receives first is read from its own
record of writes.
"""

from __future__ import annotations

import socket
import threading
import time

import pytest

from drivers.modbus.drive import ModbusDrive, ModbusDriveSettings
from drivers.modbus.sim import SimulatedDrive, SimulatedModbusServer
from tests.support import time_factor


class Relay:
    """A TCP relay on 127.0.0.1: each connection goes to ``target`` (changeable); :meth:`cut`
    closes the open ones while the relay goes on listening."""

    def __init__(self, target_port: int) -> None:
        self.target_port = target_port
        self._listener = socket.create_server(("127.0.0.1", 0))
        self.port = self._listener.getsockname()[1]
        self._open: list[socket.socket] = []
        self._lock = threading.Lock()
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while True:
            try:
                client, _ = self._listener.accept()
            except OSError:
                return
            upstream = socket.create_connection(("127.0.0.1", self.target_port))
            with self._lock:
                self._open += [client, upstream]
            for source, sink in ((client, upstream), (upstream, client)):
                threading.Thread(target=self._pipe, args=(source, sink), daemon=True).start()

    @staticmethod
    def _pipe(source: socket.socket, sink: socket.socket) -> None:
        try:
            while data := source.recv(4096):
                sink.sendall(data)
        except OSError:
            pass
        for end in (source, sink):
            try:
                end.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass

    def cut(self) -> None:
        with self._lock:
            ends, self._open = self._open, []
        for end in ends:
            try:
                end.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            end.close()

    def close(self) -> None:
        self._listener.close()
        self.cut()


def wait_until(condition, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s * time_factor()
    pause = threading.Event()
    while not condition():
        if time.monotonic() > deadline:
            return False
        pause.wait(0.01)  # polling a peer's record of what reached it: nothing to wait on
    return True


@pytest.mark.timeout(60)
def test_words_queued_before_a_loss_never_reach_the_device_that_comes_back():
    before, after = SimulatedDrive(), SimulatedDrive()
    with SimulatedModbusServer([before], tcp=("127.0.0.1", 0)) as first, \
            SimulatedModbusServer([after], tcp=("127.0.0.1", 0)) as second:
        relay = Relay(first.port)
        drive = ModbusDrive(ModbusDriveSettings.from_mapping(
            {"name": "vfd", "link": {"port": relay.port, "timeout_s": 2.0}}))
        drive.open()
        try:
            drive.read()
            drive.enable()
            drive.set_velocity(1200.0)
            drive.write()
            assert wait_until(lambda: before.enabled and before.setpoint_rpm == 1200.0, 5.0), list(before.control_words)
            first.hold()  # the next exchange waits for its answer...
            drive.set_velocity(1500.0)
            drive.write()
            assert first.request_held.wait(5.0 * time_factor())
            drive.write()  # ...while a further write() waits to wake the exchange thread again
            relay.target_port = second.port  # the next connection reaches another device
            relay.cut()  # the connection drops under the held exchange: the link is lost
            # No read() and no write() from here on: only the driver's exchange thread runs.
            assert wait_until(lambda: len(after.control_words) >= 1, 10.0), "the exchange did not reconnect"
            assert after.control_words[0] == 0 and after.setpoints[0] == 0.0, (
                list(after.control_words), list(after.setpoints))
            assert not after.enabled and after.setpoint_rpm == 0.0
        finally:
            first.release()
            drive.close()
            relay.close()
