"""Carrying faults out on running simulators, and reading their devices (``observe``): one
:class:`SimulatorControl` per simulator, in whichever process it runs."""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping, Sequence
from typing import Any

from bench.faults import Device, device_faults
from drivers.serial.protocol import AXIS_CLOSED_LOOP

logger = logging.getLogger("ladder.bench")

REQUIRED: Any = object()



class SimulatorControl:
    """Faults and observation for one running simulator (in whichever process it runs)."""

    def __init__(self, devices: Sequence[Device]) -> None:
        self.devices = {device.name: device for device in devices}

    def inject(self, device: str, kind: str, arguments: Mapping[str, Any]) -> None:
        """Carry out a fault checked by :meth:`BenchVocabulary.check_fault` (``device`` is the
        device's own name, without the simulator)."""
        target = self.devices[device]
        if kind not in device_faults(target.kind):
            raise ValueError(f"{target.full_name} (a {target.kind}) has no fault {kind!r}")
        self._apply(target, kind, arguments)
        logger.info("fault %s on %s%s", kind, target.full_name,
                    "".join(f" {name}={value!r}" for name, value in arguments.items()))

    def _apply(self, device: Device, kind: str, arguments: Mapping[str, Any]) -> None:  # pragma: no cover
        raise NotImplementedError

    def observe(self) -> dict[str, dict[str, Any]]:
        """Every device's state now, by full device name."""
        return {device.full_name: self._observe(device) for device in self.devices.values()}

    def _observe(self, device: Device) -> dict[str, Any]:  # pragma: no cover - overridden
        raise NotImplementedError

    def stop(self) -> None:
        """Stop the simulator (what it runs now, after any restart a fault made)."""


class CanOpenControl(SimulatorControl):
    """A CANopen :class:`~drivers.canopen.sim.Simulation`'s nodes."""

    def __init__(self, devices: Sequence[Device], simulation: Any) -> None:
        super().__init__(devices)
        self.simulation = simulation
        self.nodes = {node.node_id: node for node in simulation.nodes}

    def _node(self, device: Device) -> Any:
        return self.nodes[device.detail["node_id"]]

    def _apply(self, device: Device, kind: str, arguments: Mapping[str, Any]) -> None:
        node = self._node(device)
        if kind == "heartbeat_stop":
            node.stop_heartbeat()
        elif kind == "heartbeat_resume":
            node.resume_heartbeat()
        elif kind == "emcy":
            node.send_emergency(arguments["code"], arguments["register"])
        elif kind == "nmt_stop":
            node.leave_operational(arguments["state"].upper())
        elif kind == "reboot":
            node.power_on()
        elif kind == "silence":
            node.go_silent()
        elif kind == "resume":
            node.resume(reboot=True)
        elif kind == "cable_cut":
            node.cut_cable()
        elif kind == "cable_restore":
            node.restore_cable()
        elif kind == "sto":
            node.open_sto()
        elif kind == "sto_release":
            node.close_sto()
        elif kind == "fault":
            node.inject_fault(arguments["code"])
        elif kind == "follow_error":
            if arguments["offset_rpm"] is None:
                node.stop_following()
            else:
                node.follow_with_offset(arguments["offset_rpm"] * device.detail["velocity_units_per_rpm"])
        elif kind == "follow_resume":
            node.follow()
        elif kind == "state_of_charge":
            node.set_state_of_charge(arguments["percent"])
        elif kind == "voltage_sag":
            node.voltage_sag_v = arguments["volts"]
        elif kind == "voltage_restore":
            node.voltage_sag_v = 0.0

    def _observe(self, device: Device) -> dict[str, Any]:
        node = self._node(device)
        node.advance(time.monotonic())
        common = {
            "powered": not node.silent,  # the silence fault is a node's power going
            "nmt_state": "POWER_OFF" if node.silent else node.nmt_state,
            "heartbeat": not (node.off_the_bus or node.heartbeat_suppressed),
            "silent": node.silent,
            "cable_cut": node.cable_cut,
        }
        if device.kind == "canopen bms":
            return {"state_of_charge": round(node.state_of_charge, 3), "voltage": round(node.voltage, 3), **common}
        units = device.detail["velocity_units_per_rpm"]
        return {
            "enabled": node.powered and node.cia402_state.name == "OPERATION_ENABLED",
            "cia402_state": node.cia402_state.name if node.powered else "POWER_OFF",
            "controlword": int(node.controlword),
            "commanded_velocity": float(node.target_velocity) / units,
            "actual_velocity": round(node.velocity / units, 3),
            "fault_code": int(node.fault_code or 0),
            "following": node.following,
            "sto": node.sto_open,
            **common,
        }


class ModbusControl(SimulatorControl):
    """A :class:`~drivers.modbus.sim.SimulatedModbusServer` and its peers; ``server_up`` serves
    the same peers again at the same address (the new server replaces ``server``)."""

    def __init__(self, devices: Sequence[Device], server: Any, peers: Mapping[str, Any], make_server: Any) -> None:
        super().__init__(devices)
        self.server = server
        self.up = True
        self._make_server = make_server  # () -> a started server for the same peers and address
        self.peers = dict(peers)  # device name ("drive", "bms") -> its simulated peer

    def _apply(self, target: Device, kind: str, arguments: Mapping[str, Any]) -> None:
        if target.kind == "modbus server":
            if kind == "server_down":
                if self.up:
                    self.server.stop()
                    self.up = False
            elif kind == "server_up":
                if not self.up:
                    silent, delay = self.server.silent, self.server.delay_s
                    self.server = self._make_server()
                    self.server.silent, self.server.delay_s = silent, delay
                    self.up = True
            elif kind == "slow":
                self.server.delay_s = arguments["ms"] / 1000.0
            elif kind == "slow_end":
                self.server.delay_s = 0.0
            elif kind == "silence":
                self.server.silent = True
            elif kind == "silence_end":
                self.server.silent = False
        elif target.kind == "modbus servo":
            servo = self.peers[target.name]
            if kind == "fault":
                servo.inject_fault(arguments["code"])
            elif kind == "stall":
                servo.stall = True
            elif kind == "stall_end":
                servo.stall = False
            elif kind == "following_error":
                servo.block_load()
            elif kind == "limit":
                servo.close_limit(arguments["side"])
            elif kind == "limit_end":
                servo.open_limit(arguments["side"])
            else:
                self._station_fault(servo, kind, arguments)
        else:
            peer = self.peers[target.name]
            if kind == "fault":
                peer.inject_fault(arguments["code"])
            elif kind == "stall":
                peer.stall = True
            elif kind == "stall_end":
                peer.stall = False
            elif kind == "sto":
                peer.open_sto()
            elif kind == "sto_release":
                peer.close_sto()
            elif kind in ("exception", "exception_end", "silence", "silence_end"):
                self._station_fault(peer, kind, arguments)
            elif kind == "state_of_charge":
                peer.set_state_of_charge(arguments["percent"])
            elif kind == "voltage_sag":
                peer.voltage_sag_v = arguments["volts"]
            elif kind == "voltage_restore":
                peer.voltage_sag_v = 0.0

    @staticmethod
    def _station_fault(peer: Any, kind: str, arguments: Mapping[str, Any]) -> None:
        if kind == "exception":
            peer.raise_exception(arguments["register"], arguments["code"])
        elif kind == "exception_end":
            peer.clear_exception(arguments["register"])
        elif kind == "silence":
            peer.silent = True
        elif kind == "silence_end":
            peer.silent = False

    def _observe(self, device: Device) -> dict[str, Any]:
        if device.kind == "modbus servo":
            servo = self.peers[device.name]
            per_count = device.detail.get("degrees_per_count")
            with servo.lock:
                servo.values()  # the model advanced to now
                return {
                    "enabled": servo.enabled,
                    "target": round(servo.target),
                    "position": round(servo.position),
                    "target_deg": None if per_count is None else round(servo.target * per_count, 3),
                    "position_deg": None if per_count is None else round(servo.position * per_count, 3),
                    "in_position": servo.in_position,
                    "following_error": servo.following_error,
                    "limit_positive": servo.limit_active("positive"),
                    "limit_negative": servo.limit_active("negative"),
                    "controlword": int(servo.control),
                    "fault_code": int(servo.fault_code),
                    "stall": servo.stall,
                    "silent": servo.silent,
                }
        if device.kind == "modbus server":
            return {"up": self.up, "silent": self.server.silent, "delay_ms": self.server.delay_s * 1000.0}
        peer = self.peers[device.name]
        with peer.lock:
            values = peer.values()  # the model advanced to now (a VFD's watchdog runs unpolled too)
            if device.kind == "modbus bms":
                return {"state_of_charge": round(values["state_of_charge"], 3),
                        "voltage": round(values["voltage"], 3), "silent": peer.silent}
            return {
                "enabled": peer.enabled,
                "commanded_velocity": float(peer.setpoint_rpm),
                "actual_velocity": round(peer.actual_rpm, 3),
                "controlword": int(peer.control),
                "fault_code": int(peer.fault_code),
                "stall": peer.stall,
                "silent": peer.silent,
                "sto": peer.sto_open,
            }

    def stop(self) -> None:
        if self.up:
            self.server.stop()
            self.up = False


class SerialControl(SimulatorControl):
    """A :class:`~drivers.serial.sim.SimulatedSerialDrive` on a pty pair."""

    def __init__(self, devices: Sequence[Device], simulator: Any, pair: Any) -> None:
        super().__init__(devices)
        self.simulator = simulator
        self.pair = pair
        self.connected = True

    def _apply(self, target: Device, kind: str, arguments: Mapping[str, Any]) -> None:
        simulator = self.simulator
        if kind == "garbage":
            simulator.garbage = True
        elif kind == "garbage_end":
            simulator.garbage = False
        elif kind == "disconnect":
            if self.connected:
                simulator.stop()
                self.pair.stop()
                self.connected = False
        elif kind == "reconnect":
            if not self.connected:
                self.pair.start()
                simulator.start()
                self.connected = True
        elif kind == "error_reply":
            with simulator.lock:
                simulator.scripted_replies[arguments["to"]] = arguments["reply"]
        elif kind == "error_reply_end":
            with simulator.lock:
                if arguments["to"] is None:
                    simulator.scripted_replies.clear()
                else:
                    simulator.scripted_replies.pop(arguments["to"], None)
        elif kind == "silence":
            simulator.silent = True
        elif kind == "silence_end":
            simulator.silent = False
        elif kind == "axis_error":
            simulator.inject_error(arguments["code"], target.detail["motor"])
        elif kind == "stall":
            simulator.stall(target.detail["motor"])
        elif kind == "stall_end":
            simulator.end_stall(target.detail["motor"])

    def _observe(self, device: Device) -> dict[str, Any]:
        simulator = self.simulator
        with simulator.lock:
            if device.kind == "serial controller":
                return {"connected": self.connected, "garbage": simulator.garbage, "silent": simulator.silent,
                        "requests": simulator.requests, "error_replies": simulator.error_replies}
            simulator._step()
            motor = device.detail["motor"]
            return {
                "enabled": simulator.axis_state[motor] == AXIS_CLOSED_LOOP and not simulator.error[motor],
                "axis_state": simulator.axis_state[motor],
                "commanded_velocity": round(simulator.command_turns_s[motor] * 60.0, 3),
                "actual_velocity": round(simulator.velocity_turns_s[motor] * 60.0, 3),
                "error": simulator.error[motor],
                "stall": simulator.stalled[motor],
            }

    def stop(self) -> None:
        self.simulator.stop()
        self.pair.stop()
        self.connected = False
