"""Heartbeat-consumer supervision of any CANopen node, in the network layer (issue 10, point 3).

The node under supervision is a plain python-can bus sending heartbeat frames, or python
canopen's ``LocalNode`` (tests/canopen/cia301_peer.py); the table of states is CiA 301's.
"""

from __future__ import annotations

import logging
import re
import threading
import time

import can
import pytest

from drivers.canopen.network import NMT_START

from .cia301_peer import Cia301Peer
from .conftest import IO_MODULE_EDS

NODE = 21

# CiA 301, heartbeat message: the producer's NMT state in the one data byte. Once a node was
# started, anything but OPERATIONAL means it no longer is; 0x00 is its boot-up (it restarted).
HEARTBEAT_STATES = [
    (0x00, "BOOT-UP"),
    (0x04, "STOPPED"),
    (0x05, "OPERATIONAL"),
    (0x7F, "PRE-OPERATIONAL"),
]
NMT_STOP, NMT_RESET_COMMUNICATION = 0x02, 0x82


class Transitions:
    """The supervision callback: records each (lost, reason) call; waits for the n-th."""

    def __init__(self) -> None:
        self.calls: list[tuple[bool, str]] = []
        self._changed = threading.Condition()

    def __call__(self, lost: bool, reason: str) -> None:
        with self._changed:
            self.calls.append((lost, reason))
            self._changed.notify_all()


def check_until(supervisor, condition, timeout_s: float = 3.0, period_s: float = 0.01) -> int:
    """Call ``check()`` as an owner's loop would (every 10 ms) until ``condition()``; checks made."""
    deadline = time.monotonic() + timeout_s
    checks = 0
    while time.monotonic() < deadline:
        supervisor.check(time.monotonic())
        checks += 1
        if condition():
            return checks
        time.sleep(period_s)  # the owner loop's own period
    raise AssertionError(f"not reached in {timeout_s} s; calls so far {getattr(supervisor, 'calls', None)}")


def heartbeat(bus: can.BusABC, state: int) -> None:
    bus.send(can.Message(arbitration_id=0x700 + NODE, data=[state], is_extended_id=False))


def wait_heard(watch, count: int) -> None:
    deadline = time.monotonic() + 2.0
    while watch.heartbeats < count:
        watch.heartbeat_seen.clear()
        if watch.heartbeats >= count:
            break
        assert watch.heartbeat_seen.wait(max(0.0, deadline - time.monotonic())), "no heartbeat"


@pytest.mark.parametrize("state, name", HEARTBEAT_STATES + [(0x7E, "unknown")])
def test_each_heartbeat_state_of_cia301_after_a_start(network, raw_bus, state, name):
    transitions = Transitions()
    supervisor = network.supervise(NODE, timeout_s=1.0, on_change=transitions)
    watch = supervisor.watch
    heartbeat(raw_bus, 0x05)
    wait_heard(watch, 1)
    supervisor.start()
    assert supervisor.check(time.monotonic())
    heartbeat(raw_bus, state)
    heartbeat(raw_bus, 0x05)  # straight back to OPERATIONAL: the one heartbeat still counts
    wait_heard(watch, 3)
    healthy = supervisor.check(time.monotonic())
    if name == "OPERATIONAL":
        assert healthy and transitions.calls == []
    elif name == "BOOT-UP":
        assert not healthy and transitions.calls == [(True, "it sent a boot-up (it restarted)")]
    else:
        assert not healthy
        assert transitions.calls == [(True, f"NMT state {name} (heartbeat 0x{state:02X})")]
    supervisor.check(time.monotonic())
    assert len(transitions.calls) == (0 if name == "OPERATIONAL" else 1)  # once per transition
    supervisor.close()


@pytest.mark.timeout(30)
def test_one_callback_per_lost_and_recovered_transition(network, channel, other_master, caplog):
    caplog.set_level(logging.INFO, logger="ladder")
    peer = Cia301Peer(channel, NODE, IO_MODULE_EDS, heartbeat_ms=50)
    try:
        transitions = Transitions()
        supervisor = network.supervise(
            NODE, who="I/O module", timeout_s=0.3, on_change=transitions
        )
        watch = supervisor.watch
        peer.boot()
        network.send_nmt(NMT_START, NODE)  # the owner starts it, and sees it OPERATIONAL
        deadline = time.monotonic() + 2.0
        while watch.nmt_state != 0x05 and time.monotonic() < deadline:
            watch.heartbeat_seen.clear()
            watch.heartbeat_seen.wait(0.2)
        supervisor.start()
        someone_else = other_master.add_node(NODE, IO_MODULE_EDS)
        calls = transitions.calls

        someone_else.nmt.send_command(NMT_STOP)
        checks = check_until(supervisor, lambda: len(calls) == 1)
        assert calls[0] == (True, "NMT state STOPPED (heartbeat 0x04)")
        assert network.diagnostics()["nodes"] == {NODE: "lost: NMT state STOPPED (heartbeat 0x04)"}

        someone_else.nmt.send_command(NMT_START)  # OPERATIONAL again, not restarted: back
        checks += check_until(supervisor, lambda: len(calls) == 2)
        assert calls[1] == (False, "back in OPERATIONAL")

        peer.stop_heartbeat()
        checks += check_until(supervisor, lambda: len(calls) == 3)
        assert calls[2][0] is True
        silence_ms = int(re.fullmatch(r"no heartbeat for (\d+) ms", calls[2][1]).group(1))
        assert silence_ms >= 300  # lost once the silence passed 0.3 s; the text rounds it to the ms
        peer.start_heartbeat()
        checks += check_until(supervisor, lambda: len(calls) == 4)
        assert calls[3] == (False, "back in OPERATIONAL")

        someone_else.nmt.send_command(NMT_RESET_COMMUNICATION)  # it boots: its setup is gone
        checks += check_until(supervisor, lambda: len(calls) == 5)
        assert calls[4] == (True, "it sent a boot-up (it restarted)")
        someone_else.nmt.send_command(NMT_START)
        # Heard in OPERATIONAL again, but a restarted node is back only when its owner says so.
        seen = watch.heartbeats
        checks += check_until(supervisor, lambda: watch.heartbeats >= seen + 3 and watch.nmt_state == 0x05)
        assert len(calls) == 5 and supervisor.lost
        supervisor.start()
        assert calls[5] == (False, "back in OPERATIONAL")
        assert supervisor.check(time.monotonic())

        assert checks > 3 * len(calls)  # many checks, still one call per transition
        assert len(calls) == 6
        assert (supervisor.losses, supervisor.recoveries) == (3, 3)
        # Logged once per loss and once per recovery, not per check.
        records = [r for r in caplog.records if r.name.startswith("ladder.drivers.canopen")]
        assert [r.levelname for r in records] == ["WARNING", "INFO"] * 3
        assert records[0].getMessage() == "I/O module: lost: NMT state STOPPED (heartbeat 0x04)"
        supervisor.close()
        assert network.diagnostics()["nodes"] == {}
    finally:
        peer.close()


def test_a_node_that_does_not_take_its_start_is_lost_after_the_timeout(network, channel):
    peer = Cia301Peer(channel, NODE, IO_MODULE_EDS, heartbeat_ms=20)
    try:
        transitions = Transitions()
        supervisor = network.supervise(NODE, timeout_s=0.1, on_change=transitions)
        peer.boot()  # PRE-OPERATIONAL, and nobody starts it
        wait_heard(supervisor.watch, 2)  # its boot-up and a first heartbeat
        supervisor.start()
        check_until(supervisor, lambda: len(transitions.calls) == 1)
        assert transitions.calls == [(True, "NMT state PRE-OPERATIONAL (heartbeat 0x7F)")]
        supervisor.close()
    finally:
        peer.close()


def test_a_node_is_supervised_once(network):
    supervisor = network.supervise(NODE, who="first owner", timeout_s=0.5)
    with pytest.raises(Exception, match=r"node 21 .* already supervised \(by first owner\)"):
        network.supervise(NODE, timeout_s=0.5)
    supervisor.close()
    network.supervise(NODE, timeout_s=0.5).close()  # a closed one is replaced


def test_the_controller_boots_up_before_its_first_heartbeat(channel):
    """CiA 301: a heartbeat producer's first frame is its boot-up (0x700 + id, data 00); the
    controller produces the heartbeat the drives consume, so it follows the rule too."""
    from drivers.canbus import CanBusSettings
    from drivers.canopen.network import CanOpenNetwork
    from drivers.canopen.settings import CanOpenNetworkSettings

    from .wire import Wire

    wire = Wire(can.Bus(interface="virtual", channel=channel))
    settings = CanOpenNetworkSettings(
        bus=CanBusSettings(interface="virtual", channel=channel), controller_node_id=100,
        controller_heartbeat_ms=20,
    )
    try:
        with CanOpenNetwork(settings):
            heartbeats = [wire.wait_for(lambda m: m.arbitration_id == 0x764, 2.0, 0)]
            heartbeats.append(wire.wait_for(lambda m: m.arbitration_id == 0x764, 2.0,
                                            wire.frames.index(heartbeats[0]) + 1))
    finally:
        wire.close()
    assert [bytes(m.data) for m in heartbeats if m is not None] == [b"\x00", b"\x05"]
