"""What ``help(SteppedHost)`` tells a test author: every attribute the examples use, each with a line."""

from __future__ import annotations

import pydoc
import re

import pytest

from ladder import CartDefinition, LadderLogic, use_ladder_logic
from ladder.testing import SteppedHost

pytestmark = pytest.mark.timeout(30)

#: What the README's and the guide's stepped examples use.
PUBLIC_SURFACE = ("cart", "toasts", "now_ms", "advance", "stats", "runners", "start", "stop", "ended_loops",
                  "running")


def documented_names(text: str) -> dict[str, str]:
    """Each name pydoc lists (a method, property or data descriptor) with the first line under it."""
    listed: dict[str, str] = {}
    lines = [line.removeprefix(" |  ") for line in text.splitlines()]
    for index, line in enumerate(lines):
        match = re.match(r"^([a-z_][a-z0-9_]*)(\(|$)", line)
        if match:
            following = lines[index + 1] if index + 1 < len(lines) else ""
            listed[match.group(1)] = following.strip() if following.startswith("    ") else ""
    return listed


def test_help_lists_the_public_surface_each_with_a_docstring() -> None:
    text = pydoc.render_doc(SteppedHost, renderer=pydoc.plaintext)
    listed = documented_names(text)
    missing = [name for name in PUBLIC_SURFACE if name not in listed]
    assert not missing, f"help(SteppedHost) does not list {missing}"
    undocumented = [name for name in PUBLIC_SURFACE if not listed[name]]
    assert not undocumented, f"help(SteppedHost) lists {undocumented} without a line saying what they are"
    assert "None before start()" in listed["cart"]
    assert "subscribe" in listed["toasts"]


class OneLoop(CartDefinition):
    def init(self) -> None:
        self.seen: list[float] = []

    @use_ladder_logic(interval_ms=100)
    class Loop(LadderLogic["OneLoop"]):
        def operation(self, iteration: int) -> None:
            self.cart.seen.append(self.now_ms)


def test_the_documented_attributes_behave_as_plain_attributes() -> None:
    host = SteppedHost(OneLoop)
    assert host.cart is None  # before start()
    delivered: list[str] = []
    host.toasts.subscribe(lambda toast: delivered.append(toast.text))  # there before start() too
    host.start()
    assert isinstance(host.cart, OneLoop)
    host.advance(250)
    assert host.cart.seen == [0.0, 100.0, 200.0]
    assert [runner.name for runner in host.runners] == ["Loop"]
    host.toasts.post("hello", None)
    assert delivered == ["hello"]
    replacement = OneLoop.__new__(OneLoop)
    host.cart = replacement  # assignable, as an instance attribute is
    assert host.cart is replacement
    host.cart = host.runners[0].logic.cart
    host.stop()
