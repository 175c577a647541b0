"""A ``virtual`` CAN channel of one process, carried to this user's other processes on this machine.

python-can's ``virtual`` bus exists inside one process. A bench runs its simulated CANopen nodes
in a process of their own; where there is no SocketCAN ``vcan0`` (a laptop, these machines),
:class:`CanHub` in that process serves the nodes' virtual channel, and the cart opens it as a
python-can bus of the interface ``ladder_hub`` (:class:`HubBus`, registered with python-can by
this package's ``can.interface`` entry point)::

    can.Bus(interface="ladder_hub", channel="/tmp/ladder-can-hub-XXXX/diff-drive-bench.sock")

Who can reach it: the hub listens on a Unix domain socket (``SOCK_SEQPACKET``) in a directory of
its own, made with mode 0700, so no other user of the machine can even open it (root can, as root
can open anything); it reads each connecting process's credentials from the kernel
(``SO_PEERCRED``) and closes the connection of any other user at once, in case the directory is
ever opened up. There is no TCP port, no HTTP and no file serving: nothing a web page in a browser
or another user's process can speak to. What is left is what any process of the same user can
do to the bench anyway (read its memory, signal it).

On the wire each CAN frame is one datagram: a 14-byte header (``<dIBB``: timestamp in seconds,
arbitration id, flags, DLC) and the data bytes (0 to 64). Flags: 1 extended id, 2 remote frame,
4 error frame, 8 CAN FD, 16 bit rate switch, 32 error state indicator. A datagram of any other
shape ends that client's connection. A new client is sent one byte (``WELCOME``) once the hub
counts it among its clients; :class:`HubBus` returns from its constructor only then. The hub hands every frame from a client to the serving
process's virtual channel and to every other client, and every frame of the channel to every
client; like a CAN bus it has no flow control: a client that does not read loses frames (counted
in :attr:`CanHub.dropped`), it never holds the others up.

A client's ``send`` never waits longer than its timeout (None: not at all; a frame the hub cannot
take then is not sent, as on a CAN controller whose transmit buffer is full). A client whose hub
went away (the serving process died) gets one :class:`can.CanOperationError` from ``recv`` and one
from each ``send``; after that ``recv`` waits out its timeout and returns None, as a
silent bus does, so a reader's thread does not spin.
"""

from __future__ import annotations

import logging
import os
import re
import select
import shutil
import socket
import struct
import tempfile
import threading
from pathlib import Path
from typing import Any

import can

logger = logging.getLogger("ladder.drivers.canhub")

#: The python-can interface name of :class:`HubBus` (pyproject.toml's ``can.interface`` entry point).
INTERFACE = "ladder_hub"
HEADER = struct.Struct("<dIBB")
MAX_DATAGRAM = HEADER.size + 64
#: What the hub sends a client once it is registered: from then on the client gets every frame.
WELCOME = b"\x01"
#: How long a new client waits for the hub's welcome.
WELCOME_TIMEOUT_S = 5.0
_EXTENDED, _REMOTE, _ERROR, _FD, _BRS, _ESI = 1, 2, 4, 8, 16, 32
_CREDENTIALS = struct.Struct("3i")  # struct ucred: pid, uid, gid


class HubFrameError(ValueError):
    """A datagram that is not a CAN frame of the hub's format."""


def encode_frame(message: can.Message) -> bytes:
    """One datagram for ``message``."""
    flags = ((_EXTENDED if message.is_extended_id else 0) | (_REMOTE if message.is_remote_frame else 0)
             | (_ERROR if message.is_error_frame else 0) | (_FD if message.is_fd else 0)
             | (_BRS if message.bitrate_switch else 0) | (_ESI if message.error_state_indicator else 0))
    data = bytes(message.data or b"")
    if len(data) > 64:
        raise HubFrameError(f"a CAN frame carries at most 64 data bytes, this one {len(data)}")
    return HEADER.pack(message.timestamp, message.arbitration_id, flags, message.dlc) + data


def decode_frame(datagram: bytes, channel: Any = None) -> can.Message:
    """The CAN frame one datagram holds; :class:`HubFrameError` when it holds none."""
    if not HEADER.size <= len(datagram) <= MAX_DATAGRAM:
        raise HubFrameError(f"a hub datagram is {HEADER.size} to {MAX_DATAGRAM} bytes, this one {len(datagram)}")
    timestamp, arbitration_id, flags, dlc = HEADER.unpack_from(datagram)
    data = datagram[HEADER.size:]
    extended = bool(flags & _EXTENDED)
    fd = bool(flags & _FD)
    if flags & ~(_EXTENDED | _REMOTE | _ERROR | _FD | _BRS | _ESI):
        raise HubFrameError(f"unknown frame flags 0x{flags:02X}")
    if arbitration_id > (0x1FFFFFFF if extended else 0x7FF):
        raise HubFrameError(f"arbitration id 0x{arbitration_id:X} is out of range")
    if len(data) > (64 if fd else 8) or dlc > (64 if fd else 15):
        raise HubFrameError(f"{len(data)} data bytes with DLC {dlc} in a {'FD' if fd else 'classic'} frame")
    return can.Message(
        timestamp=timestamp, arbitration_id=arbitration_id, is_extended_id=extended,
        is_remote_frame=bool(flags & _REMOTE), is_error_frame=bool(flags & _ERROR), is_fd=fd,
        bitrate_switch=bool(flags & _BRS), error_state_indicator=bool(flags & _ESI),
        dlc=dlc if flags & _REMOTE else None, data=data, channel=channel, check=False,
    )


def peer_user(connection: socket.socket) -> int:
    """The user id of the process on the other end of a Unix socket (from the kernel)."""
    _pid, uid, _gid = _CREDENTIALS.unpack(
        connection.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, _CREDENTIALS.size))
    return uid


class _Client:
    def __init__(self, connection: socket.socket, number: int) -> None:
        self.connection = connection
        self.name = f"client {number}"


class CanHub:
    """Serves the ``virtual`` channel ``channel`` of this process to this user's other processes.

    :attr:`path` is the socket (in a 0700 directory of its own, named after the channel), known
    once :meth:`start` returned; :attr:`client_settings` what another process opens the channel with.
    """

    def __init__(self, channel: str, directory: str | None = None) -> None:
        self.channel = channel
        self.dropped = 0  # frames a client did not take in time
        self.refused = 0  # connections of another user, closed at once
        self._directory_parent = directory
        self._directory: Path | None = None
        self.path: Path | None = None
        self._listener: socket.socket | None = None
        self._bus: can.BusABC | None = None
        self._clients: list[_Client] = []
        self._lock = threading.Lock()
        self._stopped = threading.Event()
        self._threads: list[threading.Thread] = []
        self._connections = 0

    @property
    def client_settings(self) -> Any:
        """The settings another process opens the channel with (once :meth:`start` returned)."""
        from drivers.canbus import CanBusSettings

        assert self.path is not None, "start() the hub first"
        return CanBusSettings(interface=INTERFACE, channel=str(self.path))

    def start(self) -> CanHub:
        """Listen (the socket exists when this returns) and serve clients on threads of their own."""
        self._directory = Path(tempfile.mkdtemp(prefix="ladder-can-hub-", dir=self._directory_parent))
        os.chmod(self._directory, 0o700)  # mkdtemp's mode already; said here because it is the door
        # Named after the channel, so what opens it (a CAN log) can tell the channel by its name.
        label = re.sub(r"[^A-Za-z0-9._-]+", "_", self.channel).strip("._")[:48] or "can"
        self.path = self._directory / f"{label}.sock"
        listener = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        try:
            listener.bind(str(self.path))
            os.chmod(self.path, 0o600)
            listener.listen(16)
            self._bus = can.Bus(interface="virtual", channel=self.channel, ignore_config=True)
        except BaseException:
            listener.close()
            shutil.rmtree(self._directory, ignore_errors=True)
            raise
        self._listener = listener
        self._spawn(self._accept, "can-hub-accept")
        self._spawn(self._forward_channel, "can-hub-channel")
        logger.info("serving virtual CAN channel %r on %s (this user only)", self.channel, self.path)
        return self

    def _spawn(self, target: Any, name: str, *arguments: Any) -> None:
        thread = threading.Thread(target=target, args=arguments, name=name, daemon=True)
        self._threads.append(thread)
        thread.start()

    def _accept(self) -> None:
        listener = self._listener
        assert listener is not None
        while not self._stopped.is_set():
            try:
                connection, _address = listener.accept()
            except OSError:
                return  # closed by stop()
            try:
                uid = peer_user(connection)
            except OSError as error:
                logger.warning("CAN hub %s: a connection whose credentials cannot be read was closed: %s",
                               self.path, error)
                connection.close()
                continue
            if uid != os.geteuid():
                self.refused += 1
                logger.warning("CAN hub %s: a process of user %d was refused (the hub serves user %d only)",
                               self.path, uid, os.geteuid())
                connection.close()
                continue
            self._connections += 1
            client = _Client(connection, self._connections)
            with self._lock:
                self._clients.append(client)
            try:
                connection.send(WELCOME)
            except OSError:
                self._drop(client)
                continue
            self._spawn(self._serve, f"can-hub-{client.name}", client)

    def _serve(self, client: _Client) -> None:
        """Frames from one client: onto the channel and to every other client."""
        bus = self._bus
        assert bus is not None
        while not self._stopped.is_set():
            try:
                datagram = client.connection.recv(MAX_DATAGRAM + 1)
            except OSError:
                break
            if not datagram:
                break  # the client closed its end
            try:
                message = decode_frame(datagram, self.channel)
            except HubFrameError as error:
                logger.warning("CAN hub %s: %s sent something that is not a CAN frame (%s): connection closed",
                               self.path, client.name, error)
                break
            try:
                bus.send(message)
            except can.CanError as error:
                logger.warning("CAN hub %s: a frame from %s did not reach the channel: %s", self.path, client.name, error)
            self._to_clients(datagram, but=client)
        self._drop(client)

    def _forward_channel(self) -> None:
        """Frames of the serving process's own buses on the channel: to every client."""
        bus = self._bus
        assert bus is not None
        while not self._stopped.is_set():
            try:
                message = bus.recv(0.2)
            except can.CanError:
                return  # the bus was shut down by stop()
            if message is not None:
                self._to_clients(encode_frame(message))

    def _to_clients(self, datagram: bytes, but: _Client | None = None) -> None:
        with self._lock:
            clients = [client for client in self._clients if client is not but]
        for client in clients:
            try:
                client.connection.send(datagram, socket.MSG_DONTWAIT)
            except BlockingIOError:
                self.dropped += 1
            except OSError:
                self._drop(client)

    def _drop(self, client: _Client) -> None:
        with self._lock:
            if client not in self._clients:
                return
            self._clients.remove(client)
        try:
            client.connection.close()
        except OSError:
            pass

    @property
    def clients(self) -> int:
        """How many processes are connected now."""
        with self._lock:
            return len(self._clients)

    def stop(self) -> None:
        """Stop serving: every client's connection ends (its next recv says so); idempotent."""
        if self._stopped.is_set():
            return
        self._stopped.set()
        if self._listener is not None:
            try:
                self._listener.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            self._listener.close()
        with self._lock:
            clients, self._clients = self._clients, []
        for client in clients:
            try:
                client.connection.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            client.connection.close()
        for thread in self._threads:
            if thread is not threading.current_thread():
                thread.join(1.0)
        if self._bus is not None:
            self._bus.shutdown()
        if self._directory is not None:
            shutil.rmtree(self._directory, ignore_errors=True)

    def __enter__(self) -> CanHub:
        return self.start()

    def __exit__(self, *exc_info: object) -> None:
        self.stop()


class HubBus(can.BusABC):
    """A python-can bus on a :class:`CanHub`'s channel (interface ``ladder_hub``, channel: its socket)."""

    def __init__(self, channel: Any = None, receive_own_messages: bool = False, **kwargs: Any) -> None:
        if not channel:
            raise can.CanInterfaceNotImplementedError("the ladder_hub interface needs channel = the hub's socket path")
        if receive_own_messages:
            raise can.CanInterfaceNotImplementedError("the ladder_hub interface does not echo a bus's own frames")
        self.channel = str(channel)
        self.channel_info = f"ladder CAN hub {self.channel}"
        self._socket = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        try:
            self._socket.connect(self.channel)
            # Registered with the hub once welcomed: no frame sent after this returns is missed.
            self._socket.settimeout(WELCOME_TIMEOUT_S)
            welcome = self._socket.recv(MAX_DATAGRAM + 1)
            self._socket.settimeout(None)
        except OSError as error:
            self._socket.close()
            raise can.CanInitializationError(f"cannot reach the CAN hub {self.channel}: {error}") from error
        if welcome != WELCOME:
            self._socket.close()
            raise can.CanInitializationError(
                f"the CAN hub {self.channel} did not welcome this bus (it refused it, or it is no CAN hub)")
        self._closed_reason: str | None = None
        self._told = False
        self._shut = threading.Event()
        super().__init__(channel=channel, **kwargs)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self._closed_reason is not None:
            raise can.CanOperationError(f"{self.channel_info}: {self._closed_reason}")
        # Never waits longer than ``timeout`` (None: not at all): a control loop's write() must not
        # block on a hub that stopped reading; a frame the hub cannot take is not sent, as on a
        # CAN controller whose transmit buffer is full.
        datagram = encode_frame(msg)
        try:
            if timeout and not select.select([], [self._socket], [], timeout)[1]:
                raise can.CanOperationError(f"{self.channel_info}: the hub took no frame within {timeout} s")
            self._socket.send(datagram, socket.MSG_DONTWAIT)
        except BlockingIOError as error:
            raise can.CanOperationError(f"{self.channel_info}: the hub is not taking frames: frame not sent") from error
        except OSError as error:
            self._hub_gone(f"sending failed: {error}")
            raise can.CanOperationError(f"{self.channel_info}: {self._closed_reason}") from error

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self._closed_reason is not None:
            if not self._told:
                self._told = True
                raise can.CanOperationError(f"{self.channel_info}: {self._closed_reason}")
            self._shut.wait(1.0 if timeout is None else timeout)  # a silent bus: nothing comes
            return None, False
        try:
            if not select.select([self._socket], [], [], timeout)[0]:
                return None, False
            datagram = self._socket.recv(MAX_DATAGRAM + 1, socket.MSG_DONTWAIT)
        except BlockingIOError:
            return None, False
        except (OSError, ValueError) as error:  # ValueError: select() on a socket shutdown() closed
            self._hub_gone(f"receiving failed: {error}")
            return self._recv_internal(timeout)
        if not datagram:
            self._hub_gone("the hub closed the connection (its process ended?)")
            return self._recv_internal(timeout)
        try:
            return decode_frame(datagram, self.channel), False
        except HubFrameError as error:
            self._hub_gone(f"the hub sent something that is not a CAN frame ({error})")
            return self._recv_internal(timeout)

    def _hub_gone(self, reason: str) -> None:
        if self._closed_reason is None:
            self._closed_reason = reason
            if not self._shut.is_set():
                logger.warning("%s: %s", self.channel_info, reason)

    def fileno(self) -> int:
        return self._socket.fileno()

    def shutdown(self) -> None:
        self._shut.set()
        self._closed_reason = self._closed_reason or "the bus was shut down"
        self._told = True
        super().shutdown()
        try:
            self._socket.close()
        except OSError:
            pass


__all__ = ["INTERFACE", "CanHub", "HubBus", "HubFrameError", "decode_frame", "encode_frame", "peer_user"]
