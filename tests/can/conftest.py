"""Fixtures for the CAN tests: the slave peer script and a bus shared by two processes."""

from __future__ import annotations

import importlib.util
import json
import subprocess
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

import can
import pytest

from drivers.canbus import CanBusSettings, open_can_bus
from tests.support import (
    PYTHON,
    NamespaceUnavailable,
    ReadyProcess,
    multicast_bus_settings,
    start_ready_process,
)

HERE = Path(__file__).parent
REPO = HERE.parent.parent
SLAVE_PEER_SCRIPT = HERE / "canopen_slave_peer.py"
FRAME_ECHO_PEER_SCRIPT = HERE / "frame_echo_peer.py"


@pytest.fixture(scope="session")
def slave_peer_module() -> ModuleType:
    """canopen_slave_peer.py loaded as a module (its object dictionary, its constants)."""
    spec = importlib.util.spec_from_file_location("canopen_slave_peer", SLAVE_PEER_SCRIPT)
    assert spec and spec.loader
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@dataclass
class SharedBus:
    """A CAN bus two processes share: open the test's side, start peers on the same bus."""

    settings: CanBusSettings
    open_here: Callable[[], can.BusABC]
    start_process: Callable[..., ReadyProcess]

    def settings_json(self) -> str:
        """The settings as the JSON argument the peer scripts take."""
        return json.dumps(self.settings.to_mapping())

    def start_python(self, script: Path, *args: str, **options: Any) -> ReadyProcess:
        """Run ``script`` with the bus settings as its first argument, waiting for ``ready``."""
        options.setdefault("name", script.stem)
        options.setdefault("cwd", REPO)
        return self.start_process([PYTHON, str(script), self.settings_json(), *args], **options)


@pytest.fixture(
    params=[
        pytest.param("udp_multicast", marks=pytest.mark.multicast),
        pytest.param("socketcan", marks=pytest.mark.vcan),
    ]
)
def shared_bus(request: pytest.FixtureRequest) -> Iterator[SharedBus]:
    """The same test on udp_multicast (private namespace) and on SocketCAN vcan0."""
    started: list[ReadyProcess] = []

    def remember(process: ReadyProcess) -> ReadyProcess:
        started.append(process)
        return process

    if request.param == "socketcan":
        channel = request.getfixturevalue("vcan_channel")
        settings = CanBusSettings(interface="socketcan", channel=channel)
        yield SharedBus(
            settings,
            lambda: open_can_bus(settings),
            lambda argv, **options: remember(start_ready_process(argv, **options)),
        )
    else:
        namespace = request.getfixturevalue("network_namespace")
        settings = multicast_bus_settings()

        def open_inside() -> can.BusABC:
            try:
                return namespace.call_inside(open_can_bus, settings)
            except NamespaceUnavailable as error:
                pytest.skip(str(error))

        yield SharedBus(
            settings,
            open_inside,
            lambda argv, **options: remember(namespace.start_ready_process(argv, **options)),
        )
    for process in reversed(started):
        if process.popen.stdin is not None and process.popen.poll() is None:
            process.popen.stdin.close()  # the peers end when their stdin closes
            try:
                process.popen.wait(5)
            except subprocess.TimeoutExpired:
                pass
        process.stop()
