"""Shared pieces for the runtime's tests: a cart whose single loop runs a test-supplied body."""

from __future__ import annotations

from typing import Any, Callable

import pytest

from ladder import CartDefinition, LadderLogic, use_ladder_logic
from ladder.testing import SteppedHost

Body = Callable[[LadderLogic[Any], int], Any]


class ScriptedCart(CartDefinition):
    """One 10 ms loop calling ``config["body"](loop, iteration)`` and recording the results."""

    def init(self) -> None:
        self.results: list[tuple[float, int, Any]] = []

    @use_ladder_logic(interval_ms=10, resume_retry_delay=100)
    class Loop(LadderLogic["ScriptedCart"]):
        def operation(self, iteration: int) -> None:
            result = self.cart.config["body"](self, iteration)
            self.cart.results.append((self.now_ms, iteration, result))

    def by_time(self) -> dict[float, Any]:
        """Each tick's body result keyed by the tick's time in ms."""
        return {time: result for time, _iteration, result in self.results}


@pytest.fixture
def scripted() -> Callable[[Body], SteppedHost]:
    """Start a SteppedHost on ScriptedCart running the given body; stopped after the test."""
    hosts: list[SteppedHost] = []

    def make(body: Body) -> SteppedHost:
        host = SteppedHost(ScriptedCart, config={"body": body})
        host.start()
        hosts.append(host)
        return host

    yield make
    for host in hosts:
        host.stop()

