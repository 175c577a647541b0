"""The CAN hub (drivers/canhub.py): frames across processes, and the door closed to strangers.

The attacks are the ones seen against the hub it replaced (python-can-remote's server on
127.0.0.1): a file read through its web page (``GET /../../etc/shadow``), a WebSocket from a
foreign web page, and frames injected by any local process with no credential. Here there is no
TCP port at all, the socket sits in a directory only its user can enter, and a connection of
another user is closed by the hub itself (its credentials come from the kernel).
"""

from __future__ import annotations

import os
import shutil
import socket
import stat
import subprocess
import sys
from pathlib import Path

import can
import pytest

from drivers.canbus import CanBusSettings, open_can_bus
from drivers.canhub import HEADER, WELCOME, CanHub, HubBus, HubFrameError, decode_frame, encode_frame
from tests.support import inet_sockets_of, time_factor

NOBODY = 65534


def frame(**fields) -> can.Message:
    return can.Message(**{"arbitration_id": 0x181, "data": b"\x01\x02", "is_extended_id": False, **fields})


def wait_for_frame(bus: can.BusABC, timeout_s: float = 5.0) -> can.Message | None:
    return bus.recv(timeout_s * time_factor())


# --- the frames ---------------------------------------------------------------------------------


@pytest.mark.parametrize("message", [
    frame(),
    frame(arbitration_id=0x1FFFFFFF, is_extended_id=True, data=bytes(range(8))),
    frame(arbitration_id=0x601, is_remote_frame=True, dlc=8, data=b""),
    frame(arbitration_id=0x123, is_fd=True, bitrate_switch=True, error_state_indicator=True, data=bytes(64)),
    frame(arbitration_id=0x000, data=b""),
], ids=["classic", "extended", "remote", "fd", "empty"])
def test_a_frame_survives_the_wire(message: can.Message):
    back = decode_frame(encode_frame(message))
    assert back.equals(message, timestamp_delta=None, check_channel=False), (message, back)


@pytest.mark.parametrize("datagram, problem", [
    (b"", "this one 0"),
    (b"GET /../../../../etc/shadow HTTP/1.1\r\nHost: x\r\n\r\n", "arbitration id 0x2E2F2E2E is out of range"),
    (HEADER.pack(0.0, 0x800, 0, 0), "arbitration id 0x800 is out of range"),
    (HEADER.pack(0.0, 0x20000000, 1, 0), "arbitration id 0x20000000 is out of range"),
    (HEADER.pack(0.0, 0x100, 0, 9) + bytes(9), "9 data bytes"),
    (HEADER.pack(0.0, 0x100, 0x40, 0), "unknown frame flags 0x40"),
    (HEADER.pack(0.0, 0x100, 8, 0) + bytes(65), "this one 79"),
])
def test_what_is_not_a_frame_is_refused(datagram: bytes, problem: str):
    with pytest.raises(HubFrameError, match=problem):
        decode_frame(datagram)


@pytest.mark.timeout(60)
def test_a_hub_carries_frames_both_ways_between_its_clients_and_its_own_buses():
    with CanHub("hub-both-ways") as hub:
        local = open_can_bus(CanBusSettings(interface="virtual", channel="hub-both-ways"))
        first, second = open_can_bus(hub.client_settings), open_can_bus(hub.client_settings)
        try:
            assert isinstance(first, HubBus) and hub.client_settings.interface == "ladder_hub"
            first.send(frame())
            for receiver in (local, second):
                message = wait_for_frame(receiver)
                assert message is not None and (message.arbitration_id, bytes(message.data)) == (0x181, b"\x01\x02")
            local.send(frame(arbitration_id=0x080, data=b""))
            for receiver in (first, second):
                message = wait_for_frame(receiver)
                assert message is not None and message.arbitration_id == 0x080
            assert first.recv(0.2) is None, "a client does not get its own frames back"
        finally:
            for bus in (local, first, second):
                bus.shutdown()


@pytest.mark.timeout(60)
def test_a_client_whose_hub_went_away_is_told_once_then_hears_nothing():
    hub = CanHub("hub-gone").start()
    client = HubBus(channel=str(hub.path))
    try:
        hub.stop()
        with pytest.raises(can.CanOperationError, match="closed the connection"):
            client.recv(5.0 * time_factor())
        assert client.recv(0.05) is None  # a silent bus from now on: a reader's thread does not spin
        with pytest.raises(can.CanOperationError):
            client.send(frame())
    finally:
        client.shutdown()


@pytest.mark.timeout(60)
def test_a_hub_that_stops_reading_never_holds_a_sender_up():
    with CanHub("hub-full") as hub:
        client = HubBus(channel=str(hub.path))
        receiver = HubBus(channel=str(hub.path))  # never reads: its frames are dropped, not queued
        try:
            # The sender waits for room (up to 2 s a frame), so every frame reaches the hub however
            # slowly the hub's thread runs beside other load; a hub held up by the stuck receiver
            # would stop taking frames and this send would raise.
            sent = 0
            while hub.dropped == 0 and sent < 100_000:
                client.send(frame(), timeout=2.0 * time_factor())
                sent += 1
            assert hub.dropped > 0, f"{sent} frames sent, none dropped for the receiver that never reads"
            for _ in range(200):  # and the sender goes on being served after the first drop
                client.send(frame(), timeout=2.0 * time_factor())
        finally:
            client.shutdown()
            receiver.shutdown()


# --- the door -----------------------------------------------------------------------------------


def test_the_socket_is_in_a_directory_only_its_user_can_enter():
    with CanHub("hub-door") as hub:
        directory = hub.path.parent
        assert stat.S_IMODE(directory.stat().st_mode) == 0o700
        assert directory.stat().st_uid == os.geteuid()
        assert stat.S_ISSOCK(hub.path.stat().st_mode) and stat.S_IMODE(hub.path.stat().st_mode) == 0o600
    assert not directory.exists(), "stop() removes the directory"


def test_the_hub_opens_no_network_port(tmp_path: Path):
    """Nothing for a browser's page (a cross-site WebSocket) or a file request to reach."""
    before = inet_sockets_of(os.getpid())
    with CanHub("hub-no-port") as hub:
        client = HubBus(channel=str(hub.path))
        try:
            assert inet_sockets_of(os.getpid()) == before
        finally:
            client.shutdown()


def test_a_web_request_to_the_socket_gets_no_file(tmp_path: Path):
    secret = tmp_path / "secret"
    secret.write_text("the contents of a file")
    with CanHub("hub-web") as hub:
        # A byte-stream client (curl --unix-socket, a web server's proxy) cannot even connect.
        stream = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        with pytest.raises(OSError):
            stream.connect(str(hub.path))
        stream.close()
        if shutil.which("curl"):
            result = subprocess.run(
                ["curl", "--silent", "--max-time", "5", "--unix-socket", str(hub.path), "--path-as-is",
                 f"http://localhost/../../../../../..{secret}"],
                capture_output=True, timeout=30)
            assert result.returncode != 0 and b"contents" not in result.stdout, result
        # One that speaks datagrams and sends a request: the connection ends, nothing comes back.
        datagrams = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        datagrams.settimeout(5.0 * time_factor())
        datagrams.connect(str(hub.path))
        assert datagrams.recv(4096) == WELCOME
        datagrams.send(f"GET /../../../../../..{secret} HTTP/1.1\r\nHost: localhost\r\n\r\n".encode())
        assert datagrams.recv(4096) == b""
        datagrams.close()


def run_as_nobody(code: str, timeout_s: float = 30.0) -> subprocess.CompletedProcess:
    """Run ``code`` as user nobody, with a Python that user can start."""
    if os.geteuid() != 0:
        pytest.skip("needs root to run a process as another user")
    setpriv = shutil.which("setpriv")
    if setpriv is None:
        pytest.skip("needs setpriv (util-linux) to run a process as another user")
    python = "/usr/bin/python3" if os.access("/usr/bin/python3", os.X_OK) else sys.executable
    command = [setpriv, f"--reuid={NOBODY}", f"--regid={NOBODY}", "--clear-groups", python, "-c", code]
    probe = subprocess.run(command[:-1] + ["pass"], capture_output=True, timeout=timeout_s)
    if probe.returncode != 0:
        pytest.skip(f"{python} does not start as user nobody here: {probe.stderr.decode()[-300:]}")
    return subprocess.run(command, capture_output=True, text=True, timeout=timeout_s)


INJECT = """
import socket, struct, sys
sock = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
try:
    sock.connect(sys.argv[1] if len(sys.argv) > 1 else {path!r})
except OSError as error:
    print("connect refused:", type(error).__name__)
    sys.exit(0)
sock.settimeout(5)
try:
    for _ in range(100):  # a flood of RPDO 0x201 at 3000 rpm, as was seen against the old hub
        sock.send(struct.pack("<dIBB", 0.0, 0x201, 0, 6) + struct.pack("<HI", 0x0F, 300000))
    print("sent; then read:", sock.recv(64))  # the hub's welcome, were this user let in
except OSError as error:
    print("send refused:", type(error).__name__)
"""


@pytest.mark.timeout(60)
def test_another_user_cannot_reach_the_socket():
    with CanHub("hub-other-user") as hub:
        channel = open_can_bus(CanBusSettings(interface="virtual", channel="hub-other-user"))
        try:
            result = run_as_nobody(INJECT.format(path=str(hub.path)))
            assert result.returncode == 0, result.stderr
            assert result.stdout.strip() == "connect refused: PermissionError", result.stdout
            assert channel.recv(0.3) is None, "nothing reached the channel"
        finally:
            channel.shutdown()


@pytest.mark.timeout(60)
def test_the_hub_closes_another_users_connection_even_through_an_opened_door():
    """Were the directory ever opened up, the kernel's credentials still tell the hub who calls."""
    with CanHub("hub-opened-door") as hub:
        channel = open_can_bus(CanBusSettings(interface="virtual", channel="hub-opened-door"))
        try:
            os.chmod(hub.path.parent, 0o755)
            os.chmod(hub.path, 0o777)
            result = run_as_nobody(INJECT.format(path=str(hub.path)))
            assert result.returncode == 0, result.stderr
            assert result.stdout.strip() in ("send refused: BrokenPipeError", "send refused: ConnectionResetError",
                                             "sent; then read: b''"), result.stdout
            assert hub.refused == 1
            assert channel.recv(0.3) is None, "no injected frame reached the channel"
        finally:
            channel.shutdown()
