"""No command edge is lost: every control word a tick hands over reaches the device, in order,
even when the background exchange is busy on that tick or the link is down."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import pytest

from drivers.base import DriveState
from drivers.modbus.drive import ControlWordQueue, ModbusDrive, ModbusDriveSettings
from drivers.modbus.sim import SimulatedDrive, SimulatedModbusServer

ENABLE = 0x01  # DriveRegisterMap defaults: enable bit 0, quick stop bit 2, fault reset bit 7
QUICK_STOP = 0x05
RESET = 0x80
DISABLED = 0x00


@pytest.fixture
def patient_drive(tcp_server: SimulatedModbusServer) -> Iterator[ModbusDrive]:
    """A drive whose transactions wait long enough for a test to hold the server's answer."""
    drive = ModbusDrive(
        ModbusDriveSettings.from_mapping(
            {"name": "vfd", "link": {"port": tcp_server.port, "timeout_s": 3.0}}
        )
    )
    drive.open()
    yield drive
    drive.close()


def tick(drive: ModbusDrive) -> None:
    drive.read()
    drive.write()


def hand_over_while_busy(
    drive: ModbusDrive, server: SimulatedModbusServer, commands: list[Callable[[], None]]
) -> None:
    """Hold the server so the exchange is stuck mid-transaction, then run one tick per command."""
    server.hold()
    try:
        tick(drive)  # wakes the exchange, whose next request is held
        assert server.request_held.wait(2.0), "the exchange never reached the held server"
        exchanges = drive.diagnostics()["exchanges"]
        for command in commands:
            command()
            tick(drive)
        # Still stuck on the held request: every word above was handed over to a busy exchange.
        assert drive.diagnostics()["exchanges"] == exchanges
    finally:
        server.release()


def words_since(sim_drive: SimulatedDrive, mark: int) -> list[int]:
    return list(sim_drive.control_words)[mark:]


def is_subsequence(wanted: list[int], seen: list[int]) -> bool:
    remaining = iter(seen)
    return all(word in remaining for word in wanted)


@pytest.mark.parametrize(
    ("setup", "commands", "expected_words"),
    [
        pytest.param(
            "fault",
            [lambda drive: drive.reset_fault(), lambda drive: None],
            [RESET, ENABLE],
            id="fault-reset",
        ),
        pytest.param(
            "at-speed",
            [lambda drive: drive.quick_stop(), lambda drive: drive.enable()],
            [QUICK_STOP, ENABLE],
            id="quick-stop",
        ),
        pytest.param(
            "disabled",
            [lambda drive: drive.enable(), lambda drive: drive.disable()],
            [ENABLE, DISABLED],
            id="enable",
        ),
    ],
)
def test_edge_handed_over_while_exchange_is_busy_reaches_the_drive(
    loop,
    patient_drive: ModbusDrive,
    tcp_server: SimulatedModbusServer,
    sim_drive: SimulatedDrive,
    setup: str,
    commands: list[Callable[[ModbusDrive], None]],
    expected_words: list[int],
) -> None:
    drive = patient_drive
    if setup in ("fault", "at-speed"):
        loop.reach_speed(drive, 300.0)
        assert drive.state is DriveState.ENABLED
    if setup == "fault":
        sim_drive.inject_fault(0x2310)
        loop.until(drive, lambda: drive.state is DriveState.FAULT, 2.0)
        assert drive.state is DriveState.FAULT
    resets_before = sim_drive.fault_resets
    mark = len(sim_drive.control_words)

    # Each command is followed by a tick that hands over a different word: the old hand-over
    # (one pending slot) overwrote the first with the second before the exchange was free.
    hand_over_while_busy(drive, tcp_server, [lambda c=command: c(drive) for command in commands])
    loop.until(drive, lambda: is_subsequence(expected_words, words_since(sim_drive, mark)), 3.0)

    seen = words_since(sim_drive, mark)
    assert is_subsequence(expected_words, seen), f"device saw {[hex(w) for w in seen]}"
    assert drive.diagnostics()["commands_pending"] == 0
    if setup == "fault":
        assert sim_drive.fault_resets == resets_before + 1
        loop.until(drive, lambda: drive.state is DriveState.ENABLED, 3.0)
        assert drive.state is DriveState.ENABLED and drive.fault is None


def test_fault_reset_asked_while_the_link_is_down_is_sent_when_it_returns(
    loop, sim_drive: SimulatedDrive
) -> None:
    server = SimulatedModbusServer([sim_drive], tcp=("127.0.0.1", 0)).start()
    port = server.port
    drive = ModbusDrive(
        ModbusDriveSettings.from_mapping(
            {"name": "vfd", "link": {"port": port, "reconnect_max_s": 0.2}}
        )
    )
    drive.open()
    try:
        loop.reach_speed(drive, 300.0)
        sim_drive.inject_fault(0x2310)
        loop.until(drive, lambda: drive.state is DriveState.FAULT, 2.0)
        assert drive.state is DriveState.FAULT
        server.stop()
        loop.until(drive, lambda: drive.state is DriveState.OFFLINE, 3.0)
        assert drive.state is DriveState.OFFLINE and drive.diagnostics()["link_errors"] >= 1

        # While offline the operator quick-stops, disables, resets the fault and enables again.
        for command in (drive.quick_stop, drive.disable, drive.reset_fault, drive.enable):
            command()
            tick(drive)
        mark = len(sim_drive.control_words)
        resets_before = sim_drive.fault_resets

        server = SimulatedModbusServer([sim_drive], tcp=("127.0.0.1", port)).start()
        loop.until(drive, lambda: drive.state is DriveState.ENABLED, 5.0)
        assert drive.state is DriveState.ENABLED and drive.fault is None
        assert sim_drive.fault_resets == resets_before + 1
        words = words_since(sim_drive, mark)
        # Back, it first gets "disabled, zero"; then only the reset and the latest word asked
        # while it was away: no stale quick stop or disable replayed.
        distinct = [word for index, word in enumerate(words) if index == 0 or word != words[index - 1]]
        assert distinct[:3] == [0, RESET, ENABLE]
    finally:
        drive.close()
        server.stop()


def test_control_word_queue_keeps_order_coalesces_and_collapses() -> None:
    queue = ControlWordQueue(keep_mask=RESET, initial=ENABLE)
    for word in (ENABLE, RESET, RESET, ENABLE, QUICK_STOP):
        queue.hand_over(word)
    assert queue.pending == 3  # the first ENABLE is already in force; RESET twice is one
    sent = []
    for _ in range(3):
        word = queue.next_word()
        queue.sent(word)
        sent.append(word)
    assert sent == [RESET, ENABLE, QUICK_STOP]
    assert queue.next_word() == QUICK_STOP and queue.pending == 0

    # A word whose write was not answered is sent again, not dropped.
    queue.hand_over(DISABLED)
    assert queue.next_word() == DISABLED
    assert queue.next_word() == DISABLED

    for word in (RESET, ENABLE, QUICK_STOP, ENABLE):
        queue.hand_over(word)
    queue.collapse()  # the link went down: only the reset and the latest word survive
    order = []
    while queue.pending:
        word = queue.next_word()
        queue.sent(word)
        order.append(word)
    assert order == [RESET, ENABLE]

    bounded = ControlWordQueue(keep_mask=RESET, limit=4)
    for index in range(100):
        bounded.hand_over(ENABLE if index % 2 else DISABLED)
    assert bounded.pending <= 4
