"""The bench's child process (``python -m bench peers``): its simulators, the trace of drive changes,
the JSON-lines control channel on stdin/stdout, and the ``keys`` command."""


from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import tempfile
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict
from typing import Any

from bench.config import SimulatorSettings, bench_keys_markdown, read_bench_settings, settings_type_of
from bench.peers import StartedSimulator, start_simulators
from drivers.base import DriverError
from drivers.config import (
    ConfigError,
    settings_from_mapping,
)
from ladder.configfile import read_toml
from ladder.errors import LadderError

logger = logging.getLogger("ladder.bench")


# --- the child process ---------------------------------------------------------------------------


class _Tracer:
    """Prints ``event <monotonic s> <drive> enabled=<0|1> command=<rpm>`` once per change."""

    def __init__(self, started: Sequence[StartedSimulator]) -> None:
        self.started = started
        self.last: dict[str, tuple[bool, float]] = {}
        self.lock = threading.Lock()
        for running in started:
            running.on_change = self.report

    def report(self, values: Mapping[str, tuple[bool, float]]) -> None:
        now = time.monotonic()
        with self.lock:
            for name, value in values.items():
                if self.last.get(name) != value:
                    self.last[name] = value
                    print(f"event {now:.6f} {name} enabled={int(value[0])} command={value[1]:g}", flush=True)

    def run(self, stop: threading.Event) -> None:
        while not stop.wait(0.002):
            for running in self.started:
                if running.watch is not None:
                    self.report(running.watch())


class _ControlChannel:
    """The child's side of the control channel: JSON commands on stdin, replies and device
    samples as JSON lines on stdout (``time.monotonic()`` is system-wide, so the parent compares
    the times with its own)."""

    def __init__(self, started: Sequence[StartedSimulator], done: threading.Event) -> None:
        self.controls = {running.name: running.control for running in started if running.control is not None}
        self.done = done
        self.output_lock = threading.Lock()
        self.interval_s = 0.0
        self.interval_changed = threading.Event()

    def send(self, message: Mapping[str, Any]) -> None:
        text = json.dumps(message, default=str)
        with self.output_lock:
            print(text, flush=True)

    def observe(self) -> dict[str, dict[str, Any]]:
        devices: dict[str, dict[str, Any]] = {}
        for control in self.controls.values():
            devices.update(control.observe())
        return devices

    def answer(self, command: Mapping[str, Any]) -> dict[str, Any]:
        verb = command.get("command")
        if verb == "inject":
            control = self.controls.get(command.get("simulator"))
            if control is None:
                raise ValueError(f"no simulator {command.get('simulator')!r} in this process "
                                 f"(simulators: {', '.join(self.controls)})")
            control.inject(command["device"], command["kind"], command.get("arguments") or {})
            return {"time": time.monotonic()}
        if verb == "sample":
            self.interval_s = float(command.get("interval_s") or 0.0)
            self.interval_changed.set()
            return {}
        if verb == "observe":
            return {"time": time.monotonic(), "devices": self.observe()}
        raise ValueError(f"unknown command {verb!r} (commands: inject, sample, observe)")

    def read_commands(self) -> None:
        for line in sys.stdin:
            if not line.strip():
                continue
            request = None
            try:
                command = json.loads(line)
                request = command.get("id")
                reply = self.answer(command)
                self.send({"id": request, "ok": True, **reply})
            except Exception as error:  # noqa: BLE001 - told to the parent, the simulators run on
                self.send({"id": request, "error": f"{type(error).__name__}: {error}"})
        self.done.set()  # end of stdin: the parent closed it or died

    def run_sampler(self) -> None:
        while not self.done.is_set():
            interval = self.interval_s
            if interval <= 0:
                self.interval_changed.wait(0.5)
                self.interval_changed.clear()
                continue
            next_at = time.monotonic()
            while not self.done.is_set() and self.interval_s == interval:
                now = time.monotonic()
                try:
                    self.send({"sample": now, "devices": self.observe()})
                except Exception:  # noqa: BLE001 - keep sampling
                    logger.exception("sampling the simulators")
                next_at += interval
                if self.done.wait(max(0.0, next_at - time.monotonic())):
                    return
                if next_at < time.monotonic() - interval:
                    next_at = time.monotonic()  # fell behind (a loaded machine): no burst to catch up


def _parse_spec_simulator(entry: Mapping[str, Any]) -> SimulatorSettings:
    settings_type = settings_type_of(entry["kind"])
    if settings_type is None:
        raise ConfigError("simulator spec", "kind", f"no simulator kind {entry['kind']!r} in this process "
                                                    "(a plugin kind must be in the ladder.bench_simulators entry points)")
    return settings_from_mapping(settings_type, entry, "simulator spec")


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m bench peers (--spec JSON | --config FILE) [--trace] [--control]``: run
    simulators until SIGTERM or the end of stdin. ``python -m bench keys``: print the
    table of ``[bench]`` keys."""
    parser = argparse.ArgumentParser(prog="python -m bench", description="bench simulators in a process")
    commands = parser.add_subparsers(dest="command", required=True)
    peers = commands.add_parser("peers", help="run simulators from a JSON spec (made by BenchPeers)")
    given = peers.add_mutually_exclusive_group(required=True)
    given.add_argument("--spec", help="JSON: simulators, workdir, cart_config (made by BenchPeers)")
    given.add_argument("--config", help="a bench config: start every simulator its [bench] names")
    peers.add_argument("--trace", action="store_true", help="print an event line per drive change")
    peers.add_argument("--until-stdin-closes", action="store_true",
                       help="also stop when stdin reaches its end (the parent closed it or died)")
    peers.add_argument("--control", action="store_true",
                       help="take JSON-line commands on stdin (inject a fault, sample the devices) and "
                            "answer on stdout; stop at the end of stdin")
    commands.add_parser("keys", help="print the table of [bench] keys (Markdown), as the plugin guide has it")
    arguments = parser.parse_args(argv)
    if arguments.command == "keys":
        print(bench_keys_markdown(), end="")
        return 0
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr, format="simulators %(name)s: %(message)s")
    if arguments.config:
        try:
            config = read_toml(arguments.config)
            bench = read_bench_settings(config.get("bench"), arguments.config)
        except (LadderError, ConfigError) as error:
            print(f"simulators: {error}", file=sys.stderr, flush=True)
            return 2
        spec = {"simulators": [asdict(s) for s in bench.simulators], "cart_config": config}
    else:
        spec = json.loads(arguments.spec)
    simulators = [_parse_spec_simulator(entry) for entry in spec["simulators"]]
    done = threading.Event()
    for signal_number in (signal.SIGTERM, signal.SIGINT):
        signal.signal(signal_number, lambda *_: done.set())
    workdir = spec.get("workdir") or tempfile.mkdtemp(prefix="ladder-peers-")
    try:
        started = start_simulators(simulators, workdir, spec.get("cart_config", {}), spec.get("hubs", ()))
    except (DriverError, OSError, RuntimeError, TimeoutError) as error:
        print(f"simulators: could not start: {error}", file=sys.stderr, flush=True)
        return 1
    print("ready " + json.dumps({s.name: s.values for s in started}), flush=True)
    tracer = None
    if arguments.trace:
        tracer = threading.Thread(target=_Tracer(started).run, args=(done,), name="trace", daemon=True)
        tracer.start()

    def parent_gone() -> None:
        sys.stdin.read()  # returns at EOF: the parent closed our stdin or died
        done.set()

    if arguments.control:
        channel = _ControlChannel(started, done)
        threading.Thread(target=channel.read_commands, name="control", daemon=True).start()
        threading.Thread(target=channel.run_sampler, name="sampler", daemon=True).start()
    elif arguments.until_stdin_closes:
        threading.Thread(target=parent_gone, name="stdin-watch", daemon=True).start()
    done.wait()
    if tracer is not None:
        tracer.join(1.0)
    for running in reversed(started):
        running.stop()
    print("stopped", flush=True)
    return 0
