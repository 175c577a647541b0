"""Where a bench's simulated CANopen nodes run, and over which bus the cart reaches them.

A ``virtual`` bus exists inside one process. With ``simulators_in = "auto"`` (or ``"process"``)
and a cart whose bus is ``${NAME.interface}`` / ``${NAME.channel}``, the nodes run in a child
process and the cart reaches them over SocketCAN vcan0 where it is up, else through a hub on
127.0.0.1 (python-can-remote). ``"cart"`` keeps them in the cart's process on the virtual bus.
The frames are checked with python canopen's own master, not with our driver.
"""

from __future__ import annotations

import socket
from pathlib import Path

import canopen
import pytest

import carts.bench
from carts.bench import BenchPeers, read_bench_settings
from drivers.canbus import CanBusHub, CanBusSettings, open_can_bus
from drivers.testing import time_factor
from ladder.configfile import read_toml
from ladder.scenario import run_scenario

REPO = Path(__file__).resolve().parents[2]
DIFF_DRIVE_BENCH = REPO / "carts" / "configs" / "diff_drive.bench.toml"
CIA402_DEVICE_TYPE_PROFILE = 402

PLACEHOLDER_BUS = {"bus": {"interface": "${can.interface}", "channel": "${can.channel}"}}


def bench_table(simulators_in: str, channel: str) -> dict:
    return {
        "simulators_in": simulators_in,
        "simulator": [{"kind": "canopen", "name": "can", "bus": {"interface": "virtual", "channel": channel},
                       "drives": [3]}],
    }


def start_peers(simulators_in: str, cart_config: dict, channel: str) -> BenchPeers:
    settings = read_bench_settings(bench_table(simulators_in, channel), "test.bench.toml", cart_config)
    return BenchPeers(settings, cart_config, "test.bench.toml").start()


def device_type_over(bus_settings: CanBusSettings, node_id: int) -> int:
    """0x1000 of ``node_id`` read by python canopen's own master over that bus."""
    network = canopen.Network(open_can_bus(bus_settings))
    network.connect()
    try:
        node = canopen.RemoteNode(node_id, canopen.ObjectDictionary())
        node.sdo.RESPONSE_TIMEOUT = 2.0 * time_factor()
        network.add_node(node)
        return int.from_bytes(node.sdo.upload(0x1000, 0), "little")
    finally:
        network.disconnect()


def listening_addresses(port: int) -> set[str]:
    """The local addresses a TCP socket listens on at ``port`` (from /proc/net/tcp, tcp6)."""
    found = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            local, state = line.split()[1], line.split()[3]
            address, hex_port = local.split(":")
            if state == "0A" and int(hex_port, 16) == port:  # 0A: LISTEN
                found.add(address)
    return found


@pytest.mark.timeout(60)
def test_auto_runs_nodes_of_a_virtual_bus_in_a_child_process_reached_across_processes():
    peers = start_peers("auto", {"can": PLACEHOLDER_BUS}, "processes-auto")
    try:
        assert peers.where["can"].startswith("child process")
        values = peers.values["can"]
        reached = peers.substitute({"can": PLACEHOLDER_BUS})["can"]["bus"]
        assert reached == {"interface": values["interface"], "channel": values["channel"]}
        if values["interface"] == "remote":
            host, port = values["channel"].removeprefix("ws://").rstrip("/").rsplit(":", 1)
            assert host == "127.0.0.1"
            # Its server has no authentication: it must not listen on any other address.
            assert listening_addresses(int(port)) == {"0100007F"}, listening_addresses(int(port))
        else:
            assert values == {"interface": "socketcan", "channel": "vcan0"}
        bus = CanBusSettings(interface=values["interface"], channel=values["channel"])
        assert device_type_over(bus, 3) & 0xFFFF == CIA402_DEVICE_TYPE_PROFILE
    finally:
        peers.stop()


@pytest.mark.timeout(60)
def test_cart_keeps_the_nodes_in_this_process_on_the_virtual_bus():
    peers = start_peers("cart", {"can": PLACEHOLDER_BUS}, "processes-cart")
    try:
        assert peers.where["can"] == "cart process"
        assert peers.values["can"] == {"interface": "virtual", "channel": "processes-cart"}
        assert device_type_over(CanBusSettings(interface="virtual", channel="processes-cart"), 3) & 0xFFFF == 402
    finally:
        peers.stop()


@pytest.mark.timeout(60)
@pytest.mark.parametrize("simulators_in", ["auto", "process"])
def test_a_cart_that_names_the_virtual_bus_itself_keeps_the_nodes_beside_it(simulators_in, caplog):
    literal = {"bus": {"interface": "virtual", "channel": "processes-literal"}}
    with caplog.at_level("INFO", logger="ladder.carts.bench"):
        peers = start_peers(simulators_in, {"can": literal}, "processes-literal")
    try:
        assert peers.where["can"] == "cart process"
        assert "${can.interface} / ${can.channel} would let it run in a process of its own" in caplog.text
        assert device_type_over(CanBusSettings(interface="virtual", channel="processes-literal"), 3) & 0xFFFF == 402
    finally:
        peers.stop()


def test_a_hub_refuses_an_address_other_than_loopback():
    for host in ("0.0.0.0", "192.0.2.1", "localhost.example", ""):
        with pytest.raises(ValueError, match=f"listens on a loopback address only, got host {host!r}"):
            CanBusHub("x", host=host)


@pytest.mark.timeout(60)
def test_a_hub_carries_frames_both_ways_between_its_clients_and_its_own_buses():
    with CanBusHub("hub-both-ways") as hub:
        local = open_can_bus(CanBusSettings(interface="virtual", channel="hub-both-ways"))
        first, second = open_can_bus(hub.client_settings), open_can_bus(hub.client_settings)
        try:
            import can

            first.send(can.Message(arbitration_id=0x181, data=b"\x01\x02", is_extended_id=False))
            for receiver in (local, second):
                message = receiver.recv(5.0 * time_factor())
                assert message is not None and (message.arbitration_id, bytes(message.data)) == (0x181, b"\x01\x02")
            local.send(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))
            for receiver in (first, second):
                message = receiver.recv(5.0 * time_factor())
                assert message is not None and message.arbitration_id == 0x080
        finally:
            for bus in (first, second, local):
                bus.shutdown()
    with pytest.raises(OSError):  # stopped: nothing listens there any more
        socket.create_connection(("127.0.0.1", hub.port), timeout=2.0).close()


@pytest.mark.timeout(120)
def test_a_reference_scenario_passes_with_its_nodes_in_a_child_process(monkeypatch):
    started: list[BenchPeers] = []
    original = carts.bench.start_bench

    def recording_start_bench(*arguments, **keywords):
        peers, settings = original(*arguments, **keywords)
        started.append(peers)
        return peers, settings

    monkeypatch.setattr(carts.bench, "start_bench", recording_start_bench)
    result = run_scenario(REPO / "carts" / "scenarios" / "diff_drive_heartbeat_lost.scenario.toml")
    assert result.passed, result.report()
    # The fault (the left drive's heartbeat stopped) went over the control channel to the child.
    (peers,) = started
    assert peers.where["can"].startswith("child process"), peers.where


@pytest.mark.timeout(90)
@pytest.mark.parametrize("simulators_in, bus_prefix", [
    ("cart", "can virtual:diff-drive-bench"),
    ("auto", ("can remote:ws://127.0.0.1:", "can socketcan:vcan0")),
])
def test_the_reference_cart_runs_at_rate_and_speed_either_way(ladder, tmp_path, simulators_in, bus_prefix):
    text = DIFF_DRIVE_BENCH.read_text()
    assert 'simulators_in = "auto"' in text
    config = tmp_path / "diff_drive.toml"
    config.write_text(text.replace('simulators_in = "auto"', f'simulators_in = "{simulators_in}"'))
    assert read_toml(str(config))["bench"]["simulators_in"] == simulators_in
    result = ladder("bench", "diff_drive", "--config", str(config), "--duration", "4", "--no-dashboard",
                    summary=True)
    assert result.returncode == 0, result
    summary = result.summary
    control = summary["loops"]["Control"]
    assert 0.9 * 50 * summary["ran_s"] <= control["ticks"] <= 50 * summary["ran_s"] + 2, control
    assert control["restarts"] == 0 and control["errors"] == 0
    assert summary["fields"]["linear_velocity"] == pytest.approx(0.5, abs=0.03), summary["fields"]
    (bus,) = [name for name in summary["diagnostics"] if name.startswith("can ")]
    assert bus.startswith(bus_prefix), summary["diagnostics"].keys()
