"""``host.write_field``: the one way a value gets into a cart from outside the loops (dashboard,
bench script, scenario, replay). It applies the field's rules, sets the value, and tells every write
listener who wrote what when; a refused write changes nothing and tells no one."""

from __future__ import annotations

import logging
import time

import pytest

from ladder import CartDefinition, LadderLogic, lower_io, upper_io, use_ladder_logic
from ladder.errors import FieldValueError, HostStateError
from ladder.host import CartHost, FieldWrite
from ladder.testing import SteppedHost

pytestmark = pytest.mark.timeout(30)


class WrittenCart(CartDefinition):
    speed_cmd = upper_io(0.0, minimum=-2.0, maximum=2.0)
    enabled = upper_io(False)
    speed = lower_io(0.0)

    @use_ladder_logic(interval_ms=10)
    class Control(LadderLogic["WrittenCart"]):
        def operation(self, iteration: int) -> None:
            self.cart.speed = self.cart.speed_cmd if self.cart.enabled else 0.0


def test_a_write_sets_the_value_and_tells_each_listener_who_wrote_it_and_when() -> None:
    seen: list[FieldWrite] = []
    with SteppedHost(WrittenCart) as host:
        host.add_write_listener(seen.append)
        host.advance(25)
        first = host.write_field("speed_cmd", 1.5, source="scenario")
        host.advance(10)
        second = host.write_field("enabled", "true", source="dashboard", parse_text=True)
        host.advance(10)
        assert host.cart.speed == 1.5
    assert first == FieldWrite("speed_cmd", 1.5, 0.0, "scenario", 25_000_000)
    assert second == FieldWrite("enabled", True, False, "dashboard", 35_000_000)
    assert seen == [first, second]


def test_the_same_value_written_again_is_a_write_of_its_own() -> None:
    seen: list[FieldWrite] = []
    with SteppedHost(WrittenCart) as host:
        host.add_write_listener(seen.append)
        for _ in range(3):
            host.write_field("speed_cmd", 0.5, source="api")
            host.advance(100)
    assert [(write.value, write.time_ns) for write in seen] == [
        (0.5, 0), (0.5, 100_000_000), (0.5, 200_000_000)]


@pytest.mark.parametrize(
    ("name", "value", "message"),
    [
        ("speed_cmd", 2.5, "field 'speed_cmd': 2.5 is above maximum 2.0"),
        ("speed_cmd", "1.0", "field 'speed_cmd': expected float, got '1.0'"),  # text only with parse_text
        ("speed", 1.0, "field 'speed': not an upper_io field of WrittenCart (upper_io: speed_cmd, enabled)"),
        ("nothing", 1.0, "field 'nothing': not an upper_io field of WrittenCart"),
    ],
)
def test_a_refused_write_changes_nothing_and_tells_no_one(name: str, value: object, message: str) -> None:
    seen: list[FieldWrite] = []
    with SteppedHost(WrittenCart) as host:
        host.add_write_listener(seen.append)
        host.write_field("speed_cmd", 1.0, source="test")
        with pytest.raises(FieldValueError) as caught:
            host.write_field(name, value, source="test")
        assert str(caught.value).startswith(message), str(caught.value)
        assert (host.cart.speed_cmd, host.cart.speed) == (1.0, 0.0)
    assert len(seen) == 1


def test_a_write_before_start_is_refused() -> None:
    host = SteppedHost(WrittenCart)
    with pytest.raises(HostStateError, match="not started yet; field 'speed_cmd' is unchanged"):
        host.write_field("speed_cmd", 1.0, source="test")


def test_a_failing_listener_is_logged_and_the_write_stands(caplog: pytest.LogCaptureFixture) -> None:
    def broken(_write: FieldWrite) -> None:
        raise RuntimeError("listener broke")

    seen: list[FieldWrite] = []
    with SteppedHost(WrittenCart) as host:
        host.add_write_listener(broken)
        remove = host.add_write_listener(seen.append)
        with caplog.at_level(logging.ERROR, logger="ladder.host"):
            host.write_field("speed_cmd", 1.0, source="test")
        assert host.cart.speed_cmd == 1.0
        assert "a write listener failed on speed_cmd" in caplog.text
        remove()
        host.write_field("speed_cmd", 0.5, source="test")
    assert [write.value for write in seen] == [1.0]


def test_the_threaded_host_stamps_writes_with_its_monotonic_clock() -> None:
    seen: list[FieldWrite] = []
    host = CartHost(WrittenCart)
    host.add_write_listener(seen.append)  # called on the writer's thread, before write_field returns
    with host:
        before = time.monotonic_ns()
        host.write_field("speed_cmd", -1.0, source="script")
        after = time.monotonic_ns()
    assert before <= seen[0].time_ns <= after
    assert seen[0].source == "script"
