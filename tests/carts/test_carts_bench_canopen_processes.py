"""Where a bench's simulated CANopen nodes run, and over which bus the cart reaches them.

A ``virtual`` bus exists inside one process. With ``simulators_in = "auto"`` (or ``"process"``)
and a cart whose bus is ``${NAME.interface}`` / ``${NAME.channel}``, the nodes run in a child
process and the cart reaches them over SocketCAN vcan0 where it is up, else through a CAN hub on a
private Unix socket (drivers/canhub.py). ``"cart"`` keeps them in the cart's process on the virtual bus.
The frames are checked with python canopen's own master, not with our driver.
"""

from __future__ import annotations

import stat
from pathlib import Path

import canopen
import pytest

import bench
from bench import BenchPeers, read_bench_settings
from drivers.canbus import CanBusSettings, open_can_bus
from ladder.configfile import read_toml
from ladder.scenario import run_scenario
from tests.support import inet_sockets_of, time_factor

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


@pytest.mark.timeout(60)
def test_auto_runs_nodes_of_a_virtual_bus_in_a_child_process_reached_across_processes():
    peers = start_peers("auto", {"can": PLACEHOLDER_BUS}, "processes-auto")
    try:
        assert peers.where["can"].startswith("child process")
        values = peers.values["can"]
        reached = peers.substitute({"can": PLACEHOLDER_BUS})["can"]["bus"]
        assert reached == {"interface": values["interface"], "channel": values["channel"]}
        if values["interface"] == "ladder_hub":
            socket_path = Path(values["channel"])
            assert stat.S_IMODE(socket_path.parent.stat().st_mode) == 0o700, "the hub's door: this user only"
            assert socket_path.name == "processes-auto.sock"
            # No port for a browser or another user: the child process holds no TCP or UDP socket.
            child = int(peers.where["can"].split()[2])
            assert inet_sockets_of(child) == set(), peers.where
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
    with caplog.at_level("INFO", logger="ladder.bench"):
        peers = start_peers(simulators_in, {"can": literal}, "processes-literal")
    try:
        assert peers.where["can"] == "cart process"
        assert "${can.interface} / ${can.channel} would let it run in a process of its own" in caplog.text
        assert device_type_over(CanBusSettings(interface="virtual", channel="processes-literal"), 3) & 0xFFFF == 402
    finally:
        peers.stop()


@pytest.mark.timeout(120)
def test_a_reference_scenario_passes_with_its_nodes_in_a_child_process(monkeypatch):
    started: list[BenchPeers] = []
    original = bench.start_bench

    def recording_start_bench(*arguments, **keywords):
        peers, settings = original(*arguments, **keywords)
        started.append(peers)
        return peers, settings

    monkeypatch.setattr(bench, "start_bench", recording_start_bench)
    result = run_scenario(REPO / "carts" / "scenarios" / "diff_drive_heartbeat_lost.scenario.toml")
    assert result.passed, result.report()
    # The fault (the left drive's heartbeat stopped) went over the control channel to the child.
    (peers,) = started
    assert peers.where["can"].startswith("child process"), peers.where


@pytest.mark.timeout(90)
@pytest.mark.parametrize("simulators_in, bus_prefix", [
    ("cart", "can virtual:diff-drive-bench"),
    ("auto", ("can ladder_hub:/", "can socketcan:vcan0")),
])
@pytest.mark.timing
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
    # At least the rate over the run; never more ticks than the loop's own window holds (the
    # host's start and stop may take a while beside a busy process, and the loops tick on).
    assert 0.9 * 50 * summary["ran_s"] <= control["ticks"] <= 50 * control["running_s"] + 1, control
    assert control["restarts"] == 0 and control["errors"] == 0
    assert summary["fields"]["linear_velocity"] == pytest.approx(0.5, abs=0.03), summary["fields"]
    (bus,) = [name for name in summary["diagnostics"] if name.startswith("can ")]
    assert bus.startswith(bus_prefix), summary["diagnostics"].keys()
