"""A stale field on the dashboard: its declaration carries ``stale_after_ms``, and each sample says
whether it is stale and what was last written to it (which a stale field no longer reads)."""

from __future__ import annotations

import pytest

from ladder import CartDefinition, LadderLogic, lower_io, upper_io, use_ladder_logic
from ladder.dashboard import TOKEN_HEADER, start_dashboard
from ladder.testing import SteppedHost

pytestmark = pytest.mark.timeout(30)

TOKEN = "stale-test-token"


class RemoteCart(CartDefinition):
    speed_cmd = upper_io(0.0, minimum=-2.0, maximum=2.0, unit="m/s", stale_after_ms=500)
    gear = upper_io(1)
    speed = lower_io(0.0, unit="m/s")

    @use_ladder_logic(interval_ms=20)
    class Control(LadderLogic["RemoteCart"]):
        def operation(self, iteration: int) -> None:
            self.cart.speed = self.cart.speed_cmd


def test_the_state_shows_a_stale_field_with_its_last_written_value_and_stale_after_ms(http) -> None:
    host = SteppedHost(RemoteCart)
    host.start()
    server = start_dashboard(host, ("127.0.0.1", 0), token=TOKEN)
    try:
        def state() -> dict:
            status, reply, _ = http(f"{server.url}api/state")
            assert status == 200
            return reply

        declared = {field["name"]: field["stale_after_ms"] for field in state()["fields"]}
        assert declared == {"speed_cmd": 500.0, "gear": None, "speed": None}
        sample = state()["sample"]
        assert sample["freshness"] == {"speed_cmd": {"stale": False, "last_written": None}}

        status, _, _ = http(f"{server.url}api/fields/speed_cmd", method="POST", body={"value": "1.25"},
                            headers={TOKEN_HEADER: TOKEN})
        assert status == 200
        host.advance(480)
        sample = state()["sample"]
        assert sample["fields"]["speed_cmd"] == 1.25
        assert sample["freshness"]["speed_cmd"] == {"stale": False, "last_written": 1.25}

        host.advance(20)  # the tick at 500 ms finds no write for 500 ms
        reply = state()
        sample = reply["sample"]
        assert sample["fields"]["speed_cmd"] == 0.0  # what the cart reads
        assert sample["freshness"]["speed_cmd"] == {"stale": True, "last_written": 1.25}
        assert reply["toasts"][-1]["text"] == "speed_cmd stale: no write for 500 ms; reads its default 0.0"
        assert reply["toasts"][-1]["level"] == "warning"

        status, _, _ = http(f"{server.url}api/fields/speed_cmd", method="POST", body={"value": -0.5},
                            headers={TOKEN_HEADER: TOKEN})
        assert status == 200
        sample = state()["sample"]
        assert sample["fields"]["speed_cmd"] == -0.5
        assert sample["freshness"]["speed_cmd"] == {"stale": False, "last_written": -0.5}
    finally:
        server.stop()
        host.stop()
