"""Skips for the `vcan` and `multicast` markers, the `timing` marker for tests that use a timing
fixture, the shared CAN / namespace fixtures, and the ``require_tool`` fixture for tests that run
an independent program as a peer."""

from __future__ import annotations

import glob
import logging
import os
import shutil
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import pytest

from drivers.canbus import kernel_has_socketcan, network_interface_is_up
from ladder.cli import NOISY_LIBRARIES
from tests.support import (
    NamespaceUnavailable,
    NetworkNamespace,
    ReadyProcess,
    network_namespace_problem,
    private_network_namespace,
    start_ready_process,
)

VCAN_CHANNEL = os.environ.get("LADDER_VCAN_CHANNEL", "vcan0")
HOW_TO_RUN_VCAN = (
    f"run `sudo ./vcan_setup.sh {VCAN_CHANNEL}` on a kernel with CAN, "
    "or `tools/vcan-vm` to run them in a VM"
)


def vcan_skip_reason() -> str | None:
    """Why the `vcan` tests cannot run here (None when the channel is up)."""
    if not kernel_has_socketcan():
        return f"needs SocketCAN {VCAN_CHANNEL}, and this kernel has no CAN: {HOW_TO_RUN_VCAN}"
    up = network_interface_is_up(VCAN_CHANNEL)
    if up is None:
        return f"needs SocketCAN {VCAN_CHANNEL}, which does not exist: {HOW_TO_RUN_VCAN}"
    if not up:
        return f"needs SocketCAN {VCAN_CHANNEL}, which is down: {HOW_TO_RUN_VCAN}"
    return None


PEERS_CACHE = Path(os.environ.get("LADDER_PEERS_CACHE", Path.home() / ".cache" / "ladder-peers"))


def find_tool(name: str) -> str | None:
    """The path of program ``name``: on PATH, else unpacked by ``tools/peer-tools``."""
    found = shutil.which(name)
    if found:
        return found
    for folder in sorted(glob.glob(str(PEERS_CACHE / "*" / "usr" / "bin")), reverse=True):
        candidate = os.path.join(folder, name)
        if os.access(candidate, os.X_OK):
            return candidate
    return None


def required_tool(name: str, how_to_get: str) -> str:
    """The path of program ``name``, an independent peer a test runs against.

    Missing, the test is skipped saying ``how_to_get`` it; with ``LADDER_REQUIRE_PEERS=1`` (CI)
    it fails instead, so a peer that stopped being installed cannot pass as a skip.
    """
    path = find_tool(name)
    if path is None:
        reason = f"needs {name}, which is not installed: {how_to_get}"
        if os.environ.get("LADDER_REQUIRE_PEERS") == "1":
            pytest.fail(f"LADDER_REQUIRE_PEERS=1 but {reason}", pytrace=False)
        pytest.skip(reason)
    return path


@pytest.fixture(autouse=True)
def _logging_as_it_was() -> Iterator[None]:
    """Each test leaves the logging set-up as it found it: an in-process ``ladder.cli.main()``
    points the root logger at the test's captured stderr, which is closed once the test ends (the
    next tests' records then failed with "I/O operation on closed file")."""
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    libraries = {name: logging.getLogger(name).level for name in NOISY_LIBRARIES}
    yield
    root.handlers[:] = handlers
    root.setLevel(level)
    for name, library_level in libraries.items():
        logging.getLogger(name).setLevel(library_level)


#: Fixtures whose tests judge real-time figures: such a test is a `timing` test (tools/test runs
#: those one at a time, apart from the rest).
TIMING_FIXTURES = frozenset({"ticks_never_wait"})
#: The reference scenarios run a cart and its simulators in real time against their own deadlines
#: (a 400 ms heartbeat, a 500 ms follow timeout): `timing` tests too. Three of them at once beside a
#: busy core once starved a simulator's heartbeat past its consumer time (a drive lost before the
#: scenario's fault).
REFERENCE_SCENARIOS = Path(__file__).resolve().parents[1] / "carts" / "scenarios"


@pytest.hookimpl(tryfirst=True)  # before `-m` deselects by the markers added here
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    reasons: dict[str, str | None] = {}
    for item in items:
        if TIMING_FIXTURES.intersection(getattr(item, "fixturenames", ())) or item.path.parent == REFERENCE_SCENARIOS:
            item.add_marker(pytest.mark.timing)
        if "vcan" in item.keywords:
            if "vcan" not in reasons:
                reasons["vcan"] = vcan_skip_reason()
                if reasons["vcan"] and os.environ.get("LADDER_REQUIRE_VCAN") == "1":
                    # The VM stage: a skipped vcan test there would hide a broken stage.
                    raise pytest.UsageError(f"LADDER_REQUIRE_VCAN=1 but {reasons['vcan']}")
            if reasons["vcan"]:
                item.add_marker(pytest.mark.skip(reason=reasons["vcan"]))
        if "multicast" in item.keywords:
            if "multicast" not in reasons:
                problem = network_namespace_problem()
                reasons["multicast"] = problem and f"needs a private network namespace: {problem}"
            if reasons["multicast"]:
                item.add_marker(pytest.mark.skip(reason=reasons["multicast"]))


@pytest.fixture
def require_tool() -> Callable[[str, str], str]:
    """``require_tool(name, how_to_get)``: :func:`required_tool` (conftest is not importable)."""
    return required_tool


@pytest.fixture
def vcan_channel() -> str:
    """The SocketCAN channel the `vcan` tests use (skips when it is not up)."""
    reason = vcan_skip_reason()
    if reason:
        pytest.skip(reason)
    return VCAN_CHANNEL


@pytest.fixture
def network_namespace() -> Iterator[NetworkNamespace]:
    """A private network namespace with multicast on loopback, for `udp_multicast` buses."""
    try:
        namespace = private_network_namespace()
    except NamespaceUnavailable as error:
        pytest.skip(f"needs a private network namespace: {error}")
    with namespace:
        yield namespace


@pytest.fixture
def start_peer() -> Iterator[Callable[..., ReadyProcess]]:
    """``start_peer(argv, **options)``: :func:`start_ready_process`, stopped after the test."""
    started: list[ReadyProcess] = []

    def start(argv: Sequence[str], **options: Any) -> ReadyProcess:
        process = start_ready_process(argv, **options)
        started.append(process)
        return process

    yield start
    for process in reversed(started):
        process.stop()
