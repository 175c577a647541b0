"""``ladder bench CART --duration S`` for each reference cart, judged from its summary and exit code.

Each run starts the simulated peers its packaged bench config names in a child process (the
CANopen nodes' virtual bus carried there over SocketCAN vcan0 or a hub on 127.0.0.1, the Modbus
server, the serial controller), drives the
cart with the config's script, and must show: every loop ticking at its rate, no restart and no
error, the cart at the commanded speed, nothing stopping it.
"""

from __future__ import annotations

import pytest

DURATION_S = 6.0
RATES_HZ = {"Control": 50.0, "Battery": 5.0, "Diagnostics": 1.0}

CARTS = [
    # cart, the lower IO field that measures speed, the speed the bench script commands
    pytest.param("diff_drive", "linear_velocity", 0.5, id="diff_drive-canopen"),
    pytest.param("modbus_vfd", "speed", 0.8, id="modbus_vfd-modbus-tcp"),
    pytest.param("serial_drive", "speed", 0.6, id="serial_drive-serial-pty"),
]


@pytest.mark.timing
@pytest.mark.timeout(90)
@pytest.mark.parametrize("cart, speed_field, commanded", CARTS)
def test_bench_runs_the_cart_at_its_rates_and_reaches_the_commanded_speed(ladder, cart, speed_field, commanded):
    result = ladder("bench", cart, "--duration", str(DURATION_S), "--no-dashboard", summary=True)
    assert result.returncode == 0, result
    summary = result.summary
    assert summary is not None, result
    assert summary["init_error"] is None and summary["ended_loops"] == []

    loops = summary["loops"]
    assert set(loops) == set(RATES_HZ), result
    for name, rate in RATES_HZ.items():
        loop = loops[name]
        # A tick is due at start + k * interval, so within the loop's own window the count is
        # exact up to the last one; the lower margin is for a loaded 2-core machine, not for drift.
        assert rate * summary["ran_s"] * 0.9 <= loop["ticks"] <= rate * loop["running_s"] + 1, (name, loop, result)
        assert loop["restarts"] == 0 and loop["errors"] == 0, (name, loop["last_error"])
        assert loop["skipped"] == 0
    # Parseable closing lines as well, for someone reading the terminal.
    summary_lines = [line for line in result.stdout.splitlines() if " ticks every " in line]
    assert len(summary_lines) == 3 and all("restarts 0, errors 0" in line for line in summary_lines)

    fields = summary["fields"]
    assert fields[speed_field] == pytest.approx(commanded, abs=0.03), fields
    assert fields["stop_reason"] == "", fields
    assert not any("does not follow" in toast or "lost" in toast for toast in summary["toasts"]), summary["toasts"]
    # The cart's diagnostics() reached the summary: each device reports a state.
    assert summary["diagnostics"] and all("state" in device for device in summary["diagnostics"].values())


@pytest.mark.timeout(90)
def test_bench_with_no_arguments_benches_the_differential_drive_cart(ladder):
    result = ladder("bench", "--duration", "3", "--no-dashboard", summary=True)
    assert result.returncode == 0, result
    assert result.summary["cart"] == "DiffDriveCart"
    assert result.summary["config"].endswith("diff_drive.bench.toml")
    assert "cart DiffDriveCart (diff_drive)" in result.stdout  # the live view was shown
    assert {"left", "right", "bms"} <= set(result.summary["diagnostics"])


@pytest.mark.timeout(90)
def test_bench_shuts_the_drives_down_within_a_bounded_time(ladder):
    result = ladder("bench", "diff_drive", "--duration", "2", "--no-dashboard", summary=True)
    assert result.returncode == 0, result
    assert result.summary["stop_s"] < 3.0  # two drive closes bounded at 0.5 s each, then the bus
    assert "drives stopped and links closed" in result.stderr


@pytest.mark.timeout(90)
def test_the_summary_shows_the_devices_as_they_were_while_the_loops_ran(ladder):
    result = ladder("bench", "diff_drive", "--duration", "3", "--no-dashboard", summary=True)
    assert result.returncode == 0, result
    devices = result.summary["diagnostics"]
    for wheel in ("left", "right"):
        assert (devices[wheel]["state"], devices[wheel]["cia402_state"]) == ("enabled", "operation enabled"), devices
        assert devices[wheel]["nmt_state"] == {"value": 0x05, "text": "OPERATIONAL"}, devices[wheel]  # CiA 301 heartbeat
    assert devices["bms"]["state"] != "offline", devices["bms"]
    # The CAN bus the nodes were reached over: their process's, not a virtual bus of the cart's.
    (bus,) = [name for name in devices if name.startswith("can ")]
    assert bus.startswith(("can ladder_hub:/", "can socketcan:vcan0")), devices
    assert devices[bus]["state"] == "open"
    assert result.summary["fields"]["drive_states"] == "left=enabled right=enabled"
