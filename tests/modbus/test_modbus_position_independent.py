"""The position servo's map against peers not built on pymodbus: modbus-tk and mbpoll (libmodbus).

modbus-tk serves a servo laid out like ``carts/configs/modbus_steer.real.toml``'s ``[steering]``
(unit 3: control 100, target 101-102, profile velocity 103-104, profile acceleration 105-106,
actual position 110-111, status 112, fault code 113; 32-bit values low word first), written here
by hand from that file, with the words computed by hand (two's complement, low word first), not by
our encoder. The driver is built from the real file by the cart's own reader; only the link points
at loopback. mbpoll reads and writes the same map on our simulated servo, decoding the 32-bit
values itself (no ``-B``: low word first).

The units rule, written out: counts = degrees / 360 × 10000 counts a motor turn × 50 (gear), so
30° = 41666.7 → 41667 counts = 0x0000A2C3 (words A2C3, 0000); -30° = -41667 = 0xFFFF5D3D (words
5D3D, FFFF); the profile of 30 °/s and 60 °/s² is 41667 counts/s (A2C3, 0000) and 83333 counts/s²
= 0x00014585 (4585, 0001).
"""

from __future__ import annotations

import copy
import re
import socket
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from drivers.base import DriveState
from drivers.modbus.position import ModbusPositionDrive
from drivers.modbus.position_sim import SimulatedServo
from drivers.modbus.registers import ServoRegisterMap, register_map_from_config
from drivers.modbus.sim import SimulatedModbusServer

pytestmark = pytest.mark.filterwarnings("ignore:isSet\\(\\) is deprecated:DeprecationWarning")

REAL_CONFIG = Path(__file__).resolve().parents[2] / "carts" / "configs" / "modbus_steer.real.toml"
UNIT = 3
PLUS_30_DEGREES = [0xA2C3, 0x0000]
MINUS_30_DEGREES = [0x5D3D, 0xFFFF]
PROFILE_30_DPS = [0xA2C3, 0x0000]
PROFILE_60_DPS2 = [0x4585, 0x0001]


def real_config() -> dict[str, Any]:
    from ladder.configfile import read_toml

    return copy.deepcopy(read_toml(str(REAL_CONFIG)))


class ModbusTkServo:
    """modbus-tk holding the real config's servo at unit 3.

    Its model: status bit 0 (enabled) follows control bit 0 unless a fault is set, and enabled it
    stands at its target at once (the target words copied to the actual position; status bit 4,
    in position, while the actual position words equal the target's); bit 7 (homed) always; a fault shows status bit 3 and the code at 113; a rising
    edge of control bit 7 clears it. ``hold_actual`` keeps the actual position words still.
    """

    def __init__(self, tk: Any, port: int) -> None:
        self.tk = tk
        self.port = port
        self.fault_code = 0
        self.hold_actual: list[int] | None = None
        self._last_control = 0
        self._lock = threading.Lock()
        self.server = tk.modbus_tcp.TcpServer(port=port, address="127.0.0.1")
        servo = self.server.add_slave(UNIT)
        servo.add_block("commands", tk.defines.HOLDING_REGISTERS, 100, 7)
        servo.add_block("feedback", tk.defines.HOLDING_REGISTERS, 110, 4)

    def words(self, block: str, address: int, count: int) -> list[int]:
        return list(self.server.get_slave(UNIT).get_values(block, address, count))

    def _after_request(self, arguments: tuple[Any, Any]) -> None:
        server, _response = arguments
        if server is not self.server:
            return None
        servo = server.get_slave(UNIT)
        commands = servo.get_values("commands", 100, 7)
        control = commands[0]
        with self._lock:
            if control & 0x80 and not self._last_control & 0x80:
                self.fault_code = 0
            self._last_control = control
            fault_code, hold = self.fault_code, self.hold_actual
        enabled = bool(control & 0x01) and not fault_code
        actual = list(servo.get_values("feedback", 110, 2))
        if hold is not None:
            actual = hold
        elif enabled:
            actual = list(commands[1:3])
        in_position = enabled and actual == list(commands[1:3])
        status = 0x80 | (0x08 if fault_code else (0x01 if enabled else 0x00)) | (0x10 if in_position else 0)
        servo.set_values("feedback", 110, [*actual, status, fault_code])
        return None

    def start(self) -> ModbusTkServo:
        self.tk.hooks.install_hook("modbus.Server.after_handle_request", self._after_request)
        self.server.start()
        deadline = time.monotonic() + 10.0
        while True:  # modbus-tk says nothing once it listens: wait until the port accepts
            try:
                socket.create_connection(("127.0.0.1", self.port), timeout=0.5).close()
                return self
            except OSError:
                if time.monotonic() > deadline:
                    raise TimeoutError("modbus-tk did not listen in time") from None
                time.sleep(0.02)

    def stop(self) -> None:
        self.server.stop()
        try:
            self.tk.hooks.uninstall_hook("modbus.Server.after_handle_request", self._after_request)
        except ValueError:
            pass


@pytest.fixture
def tk_servos(modbus_tk) -> Iterator[list[ModbusTkServo]]:
    started: list[ModbusTkServo] = []
    yield started
    for server in started:
        server.stop()


@pytest.mark.timeout(90)
def test_real_servo_map_against_modbus_tk(loop, modbus_tk, tk_servos, tcp_port: int) -> None:
    from carts.modbus_steer import ModbusSteerCart

    config = real_config()
    config["steering"]["link"] = {"transport": "tcp", "host": "127.0.0.1", "port": tcp_port, "device_id": UNIT,
                                  "timeout_s": 0.5, "reconnect_max_s": 0.3}
    settings = ModbusSteerCart.check_config(config, str(REAL_CONFIG))
    tk_servos.append(ModbusTkServo(modbus_tk, tcp_port).start())
    servo = ModbusPositionDrive(settings.steering)
    servo.open()
    try:
        servo.set_profile_rad(0.5235987755982988, 1.0471975511965976)  # 30 °/s, 60 °/s²
        servo.enable()
        servo.set_target_position_deg(30.0)
        loop.until(servo, lambda: bool(servo.in_position), 5.0)
        assert servo.state is DriveState.ENABLED and servo.in_position, servo.diagnostics()
        assert tk_servos[0].words("commands", 100, 7) == [0x0001, *PLUS_30_DEGREES, *PROFILE_30_DPS, *PROFILE_60_DPS2]
        assert servo.actual_position == 41667 and servo.actual_position_deg == pytest.approx(30.0, abs=0.001)
        assert (servo.homed, servo.homing_required, servo.positive_limit) == (True, False, False)

        tk_servos[0].hold_actual = MINUS_30_DEGREES  # decoded by us: sign and word order
        loop.until(servo, lambda: servo.actual_position == -41667, 2.0)
        assert servo.actual_position_deg == pytest.approx(-30.0, abs=0.001) and not servo.in_position
        tk_servos[0].hold_actual = None

        tk_servos[0].fault_code = 0x8611  # as the real servo reports a following error
        loop.until(servo, lambda: servo.state is DriveState.FAULT, 3.0)
        assert servo.fault is not None and (servo.fault.code, servo.fault.text) == (0x8611, "following error")
        servo.reset_fault()
        loop.until(servo, lambda: servo.state is DriveState.ENABLED, 3.0)
        assert tk_servos[0].fault_code == 0

        tk_servos.pop().stop()  # the server dies
        loop.until(servo, lambda: servo.state is DriveState.OFFLINE, 5.0)
        assert (servo.actual_position, servo.in_position, servo.homed) == (None, None, None)
        tk_servos.append(ModbusTkServo(modbus_tk, tcp_port).start())  # a fresh device: all zero
        loop.until(servo, lambda: servo.state is not DriveState.OFFLINE, 10.0)
        loop.until(servo, lambda: False, 0.5)
        assert servo.state is DriveState.DISABLED and tk_servos[0].words("commands", 100, 1) == [0]
        # Disabled, the target written is where it stands (0 on the fresh device), not the old 30°.
        assert tk_servos[0].words("commands", 101, 2) == [0, 0]
    finally:
        servo.close()


# --- mbpoll (libmodbus) against the simulated servo, laid out like the real config -------------


def mbpoll_ok(mbpoll: str, port: int, *arguments: str) -> dict[int, int]:
    """One mbpoll poll of unit 3, PDU addressing; values to write after ``--`` (a negative one
    would read as an option)."""
    options = list(arguments)
    values: list[str] = []
    if "--" in options:
        values = options[options.index("--") + 1:]
        options = options[:options.index("--")]
    result = subprocess.run([mbpoll, "-m", "tcp", "-p", str(port), "-a", str(UNIT), "-0", "-1", "-o", "2",
                             *options, "--", "127.0.0.1", *values], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, f"mbpoll {' '.join(arguments)}: {result.stdout[-400:]} {result.stderr}"
    return {int(address): int(value) for address, value in re.findall(r"^\[(\d+)\]:\s+(-?\d+)", result.stdout, re.M)}


@pytest.mark.timeout(60)
def test_mbpoll_reads_and_writes_the_simulated_servo(mbpoll: str) -> None:
    registers = register_map_from_config(real_config(), "steering", ServoRegisterMap, str(REAL_CONFIG))
    now = [0.0]
    servo = SimulatedServo(registers, device_id=UNIT, clock=lambda: now[0])
    with SimulatedModbusServer([servo], tcp=("127.0.0.1", 0)) as server:
        # Profile 100000 counts/s and 200000 counts/s² (32-bit, low word first), then the target
        # -41667 (-30°) and the enable bit.
        mbpoll_ok(mbpoll, server.port, "-t", "4:int", "-r", "103", "--", "100000", "200000")
        mbpoll_ok(mbpoll, server.port, "-t", "4:int", "-r", "101", "--", "-41667")
        mbpoll_ok(mbpoll, server.port, "-t", "4", "-r", "100", "--", "1")
        assert (servo.profile_velocity, servo.profile_acceleration, servo.target) == (100000.0, 200000.0, -41667.0)
        assert servo.enabled
        # The words as the standard carries them: -41667 = 0xFFFF5D3D, low word first.
        assert mbpoll_ok(mbpoll, server.port, "-t", "4", "-r", "101", "-c", "2") == {101: 0x5D3D, 102: 0xFFFF}
        # 41667 counts at 100000 counts/s, 200000 counts/s²: d < v²/a, a triangle of 2 √(d / a) = 0.913 s.
        now[0] += 0.85
        moving = mbpoll_ok(mbpoll, server.port, "-t", "4", "-r", "112")[112]
        assert moving & 0x01 and not moving & 0x10  # enabled, not yet in position
        now[0] += 0.1
        assert mbpoll_ok(mbpoll, server.port, "-t", "4:int", "-r", "110") == {110: -41667}
        status = mbpoll_ok(mbpoll, server.port, "-t", "4", "-r", "112", "-c", "2")
        assert status == {112: 0x01 | 0x10 | 0x80, 113: 0}  # enabled, in position, homed; no fault
        # A read-only register refuses a write (exception 0x02), as the map says.
        result = subprocess.run([mbpoll, "-m", "tcp", "-p", str(server.port), "-a", str(UNIT), "-0", "-1", "-o", "2",
                                 "-t", "4", "-r", "112", "127.0.0.1", "5"], capture_output=True, text=True, timeout=60)
        assert result.returncode != 0 and "Illegal data address" in (result.stdout + result.stderr)
