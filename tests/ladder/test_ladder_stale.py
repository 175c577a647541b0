"""Commands that go stale: an upper IO field declared with ``stale_after_ms`` reads its default
once that long has passed with no write through ``host.write_field``; the cart is told once (a
warning toast, ``on_stale``) and the next write lifts it. The check runs before each tick, on the
host's clock, so on the stepped host the times are exact."""

from __future__ import annotations

import logging
import math
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from ladder import CartDefinition, LadderLogic, lower_io, monitor, upper_io, use_ladder_logic
from ladder.fields import FieldKind, IOField
from ladder.host import CartHost, FieldStale
from ladder.plugins import PluginError
from ladder.session import CartRun
from ladder.stats import LoopState
from ladder.testing import SteppedHost

pytestmark = pytest.mark.timeout(30)


class RemoteCart(CartDefinition):
    """A remote sets ``speed_cmd`` at 10 Hz; the 10 ms loop drives with what it reads."""

    speed_cmd = upper_io(0.0, minimum=-2.0, maximum=2.0, unit="m/s", stale_after_ms=500)
    enabled = upper_io(False)
    speed = lower_io(0.0)

    def init(self) -> None:
        self.seen: list[tuple[float, float]] = []  # (tick time in ms, speed_cmd as the tick read it)
        self.stale_calls: list[tuple[str, Any]] = []

    def on_stale(self, field_name: str, last_value: Any) -> None:
        self.stale_calls.append((field_name, last_value))

    def read_at(self, ms: float) -> float:
        return dict(self.seen)[ms]

    @use_ladder_logic(interval_ms=10)
    class Control(LadderLogic["RemoteCart"]):
        def operation(self, iteration: int) -> None:
            self.cart.seen.append((self.now_ms, self.cart.speed_cmd))
            self.cart.speed = self.cart.speed_cmd


@dataclass(frozen=True)
class SeenToast:
    ms: float  # the fake clock when it was delivered (the stepped host delivers at once)
    text: str
    level: str


def started(cart_class: type = RemoteCart) -> tuple[SteppedHost, list[SeenToast]]:
    host = SteppedHost(cart_class)
    toasts: list[SeenToast] = []
    host.toasts.subscribe(lambda toast: toasts.append(SeenToast(host.now_ms, toast.text, toast.level)))
    host.start()
    return host, toasts


# --- declaration ------------------------------------------------------------------------------


def test_stale_after_ms_is_declared_on_upper_io_and_shown_in_field_info() -> None:
    info = RemoteCart.speed_cmd.info
    assert (info.name, info.kind, info.stale_after_ms) == ("speed_cmd", FieldKind.UPPER_IO, 500.0)
    assert RemoteCart.enabled.info.stale_after_ms is None


@pytest.mark.parametrize("value", [0, -1, -0.5, math.nan, math.inf, True, "500", [500]])
def test_a_stale_after_ms_that_is_no_positive_finite_number_is_refused(value: Any) -> None:
    with pytest.raises(ValueError, match=r"stale_after_ms: expected a positive finite number of ms, got"):
        upper_io(0.0, stale_after_ms=value)


def test_stale_after_ms_is_for_upper_io_only() -> None:
    with pytest.raises(TypeError, match="stale_after_ms"):
        lower_io(0.0, stale_after_ms=100)  # type: ignore[call-arg]
    with pytest.raises(TypeError, match="stale_after_ms"):
        monitor(0, stale_after_ms=100)  # type: ignore[call-arg]
    with pytest.raises(ValueError, match="stale_after_ms applies to only upper_io fields .*not lower_io"):
        IOField(FieldKind.LOWER_IO, 0.0, stale_after_ms=100)


# --- on the stepped host: exact times ---------------------------------------------------------


@pytest.mark.parametrize(("stale_after_ms", "first_default_ms"), [(500, 520), (505, 530), (15, 40)])
def test_a_field_reads_its_default_from_the_first_tick_stale_after_ms_past_the_last_write(
    stale_after_ms: float, first_default_ms: float
) -> None:
    class Cart(RemoteCart):
        speed_cmd = upper_io(0.0, stale_after_ms=stale_after_ms)

    host, toasts = started(Cart)
    host.advance(20)  # ticks at 0, 10, 20
    host.write_field("speed_cmd", 1.0, source="test")  # at 20 ms, after its tick
    host.advance(first_default_ms - 10 - 20)
    assert host.cart.read_at(first_default_ms - 10) == 1.0  # one tick before: still the command
    assert host.stale_fields == []
    assert toasts == []
    host.advance(10)
    assert host.cart.read_at(first_default_ms) == 0.0
    assert host.cart.speed_cmd == 0.0
    assert host.stale_fields == ["speed_cmd"]
    assert toasts == [SeenToast(
        first_default_ms, f"speed_cmd stale: no write for {stale_after_ms:g} ms; reads its default 0.0", "warning")]
    host.stop()


def test_before_the_first_write_the_field_is_at_its_default_and_not_stale() -> None:
    host, toasts = started()
    host.advance(10_000)
    assert host.stale_fields == []
    assert toasts == [] and host.cart.stale_calls == []
    assert {value for _, value in host.cart.seen} == {0.0}
    freshness = host.freshness()["speed_cmd"]
    assert (freshness.written, freshness.stale, freshness.last_write_ns) == (False, False, None)
    host.stop()


@pytest.mark.parametrize("source", ["dashboard", "script", "scenario", "api", "fleet", "test"])
def test_a_write_of_the_same_value_from_any_source_starts_the_time_anew(source: str) -> None:
    host, toasts = started()
    host.write_field("speed_cmd", 1.0, source="test")
    host.advance(400)
    host.write_field("speed_cmd", 1.0, source=source)  # at 400 ms
    host.advance(490)
    assert host.cart.read_at(890) == 1.0
    assert host.stale_fields == [] and toasts == []
    host.advance(10)
    assert host.cart.read_at(900) == 0.0
    assert host.stale_fields == ["speed_cmd"]
    host.stop()


def test_a_refused_write_does_not_refresh() -> None:
    host, _ = started()
    host.write_field("speed_cmd", 1.0, source="test")
    host.advance(400)
    with pytest.raises(ValueError):
        host.write_field("speed_cmd", 9.0, source="test")  # above maximum
    host.advance(100)
    assert host.cart.read_at(500) == 0.0
    host.stop()


def test_the_cart_is_told_once_per_going_stale_and_a_write_lifts_it() -> None:
    host, toasts = started()
    host.write_field("speed_cmd", 1.5, source="test")
    host.advance(5_000)
    assert host.cart.stale_calls == [("speed_cmd", 1.5)]
    assert len(toasts) == 1
    host.write_field("speed_cmd", -0.5, source="dashboard")  # at 5000 ms: lifted
    assert host.stale_fields == []
    assert host.freshness()["speed_cmd"].stale is False
    host.advance(10)
    assert host.cart.read_at(5010) == -0.5
    host.advance(490)  # stale again at 5500
    assert host.cart.read_at(5490) == -0.5 and host.cart.read_at(5500) == 0.0
    host.advance(3_000)
    assert host.cart.stale_calls == [("speed_cmd", 1.5), ("speed_cmd", -0.5)]
    assert [toast.ms for toast in toasts] == [500, 5500]
    host.stop()


def test_a_stale_listener_is_told_what_went_stale_and_its_failure_is_logged(
    caplog: pytest.LogCaptureFixture,
) -> None:
    host, _ = started()
    seen: list[FieldStale] = []

    def broken(_event: FieldStale) -> None:
        raise RuntimeError("listener broke")

    host.add_stale_listener(broken)
    remove = host.add_stale_listener(seen.append)
    host.advance(100)
    host.write_field("speed_cmd", 2.0, source="test")
    with caplog.at_level(logging.ERROR, logger="ladder.host"):
        host.advance(1000)
    assert seen == [FieldStale("speed_cmd", 2.0, 0.0, 500.0, 100_000_000, 600_000_000)]
    assert "a stale listener failed on speed_cmd" in caplog.text
    remove()
    host.write_field("speed_cmd", 2.0, source="test")
    host.advance(1000)
    assert len(seen) == 1
    assert host.cart.stale_calls == [("speed_cmd", 2.0)] * 2
    host.stop()


class BrokenHookCart(RemoteCart):
    def on_stale(self, field_name: str, last_value: Any) -> None:
        raise RuntimeError(f"no brakes for {field_name}")


def test_an_on_stale_that_raises_is_logged_and_toasted_and_the_loop_runs_on(
    caplog: pytest.LogCaptureFixture,
) -> None:
    host, toasts = started(BrokenHookCart)
    host.write_field("speed_cmd", 1.0, source="test")
    with caplog.at_level(logging.ERROR, logger="ladder.host"):
        host.advance(1000)
    assert host.cart.read_at(1000) == 0.0
    assert host.stats()["Control"].ticks == 101
    assert host.stats()["Control"].errors == 0
    assert host.stale_fields == ["speed_cmd"]
    assert [(toast.text, toast.level) for toast in toasts] == [
        ("speed_cmd stale: no write for 500 ms; reads its default 0.0", "warning"),
        ("on_stale(speed_cmd) failed: no brakes for speed_cmd", "error"),
    ]
    failures = [record for record in caplog.records if "on_stale('speed_cmd') failed" in record.getMessage()]
    assert len(failures) == 1 and failures[0].exc_info is not None
    host.stop()


# --- a write and the stale mark at one time ---------------------------------------------------


class RacingCart(RemoteCart):
    """Runs ``during_set(value)`` inside the host's setting of ``speed_cmd`` (under its lock)."""

    during_set: Any = None

    def __setattr__(self, name: str, value: Any) -> None:
        object.__setattr__(self, name, value)
        hook = type(self).during_set
        if name == "speed_cmd" and hook is not None:
            type(self).during_set = None
            hook(value)


def test_a_write_that_comes_while_the_host_marks_the_field_stale_waits_for_it_then_lifts_it() -> None:
    host, toasts = started(RacingCart)
    host.write_field("speed_cmd", 1.0, source="test")
    host.advance(490)
    written = threading.Event()
    writer = threading.Thread(target=lambda: (host.write_field("speed_cmd", 0.25, source="test"), written.set()))

    def write_meanwhile(value: Any) -> None:
        assert value == 0.0  # the host is setting the default
        writer.start()
        assert not written.wait(0.3), "the write went through while the host was marking the field stale"

    RacingCart.during_set = write_meanwhile
    host.advance(10)  # the tick at 500 finds it stale
    writer.join(5)
    assert written.is_set()
    assert host.cart.read_at(500) in (0.0, 0.25)  # the tick after the mark: the default, or the new write
    assert host.stale_fields == [] and host.cart.speed_cmd == 0.25
    assert host.freshness()["speed_cmd"].last_value == 0.25
    assert host.cart.stale_calls == [("speed_cmd", 1.0)] and len(toasts) == 1
    host.advance(10)
    assert host.cart.read_at(510) == 0.25
    host.stop()


def test_a_check_that_comes_while_a_write_is_being_set_sees_the_write_and_marks_nothing() -> None:
    host, toasts = started(RacingCart)
    host.write_field("speed_cmd", 1.0, source="test")
    host.advance(490)
    advanced = threading.Event()
    ticker = threading.Thread(target=lambda: (host.advance(10), advanced.set()))

    def tick_meanwhile(value: Any) -> None:
        assert value == 0.75  # the write is being set; its field's time is not yet renewed
        ticker.start()
        assert not advanced.wait(0.3), "the tick at 500 ran while a write was being set"

    RacingCart.during_set = tick_meanwhile
    host.write_field("speed_cmd", 0.75, source="test")  # at 490 ms
    ticker.join(5)
    assert advanced.is_set()
    assert host.cart.read_at(500) == 0.75
    assert host.stale_fields == [] and toasts == [] and host.cart.stale_calls == []
    host.stop()


# --- in real time -----------------------------------------------------------------------------


class TimedCart(CartDefinition):
    speed_cmd = upper_io(0.0, stale_after_ms=300)

    def init(self) -> None:
        self.seen: list[tuple[int, float]] = []
        self.told = threading.Event()
        self.ticks_after_hook = threading.Event()
        self.hook_tick: int | None = None

    def on_stale(self, field_name: str, last_value: Any) -> None:
        self.hook_tick = len(self.seen)
        self.told.set()
        raise RuntimeError("the hook failed")

    @use_ladder_logic(interval_ms=5)
    class Control(LadderLogic["TimedCart"]):
        def operation(self, iteration: int) -> None:
            cart = self.cart
            cart.seen.append((time.monotonic_ns(), cart.speed_cmd))
            if cart.hook_tick is not None and len(cart.seen) >= cart.hook_tick + 20:
                cart.ticks_after_hook.set()


@pytest.mark.timeout(60)
def test_on_the_threaded_host_no_tick_reads_a_command_older_than_stale_after_ms() -> None:
    with CartHost(TimedCart) as host:
        write = host.write_field("speed_cmd", 1.0, source="test")
        assert host.cart.told.wait(10)
        assert host.cart.ticks_after_hook.wait(10), "the loop did not run on after on_stale raised"
        assert host.stats()["Control"].state is LoopState.RUNNING
        seen = list(host.cart.seen)
    deadline_ns = write.time_ns + 300_000_000
    assert any(value == 1.0 for began_ns, value in seen if began_ns > write.time_ns)
    # The check reads the clock before a tick: the first tick that began past the deadline may
    # have been checked just before it (a command up to one tick older); none after it.
    late = [value for began_ns, value in seen if began_ns >= deadline_ns]
    assert late and set(late[1:]) == {0.0}, late[:5]


# --- a deployment's [fields] table ------------------------------------------------------------


def run_with(tmp_path: Path, text: str) -> CartRun:
    path = tmp_path / "cart.toml"
    path.write_text(text)
    return CartRun(RemoteCart, str(path), bench=False)


def test_a_config_sets_or_changes_a_fields_stale_after_ms(tmp_path: Path) -> None:
    run = run_with(tmp_path, "[fields.speed_cmd]\nstale_after_ms = 250\n[fields.enabled]\nstale_after_ms = 1000\n")
    assert run.cart_class.speed_cmd.stale_after_ms == 250.0
    assert run.cart_class.enabled.stale_after_ms == 1000.0
    assert RemoteCart.speed_cmd.stale_after_ms == 500.0  # the cart's own declaration is unchanged
    assert "fields" not in (run.config or {})  # the command's table: the cart never sees it
    host, toasts = started(run.cart_class)
    host.write_field("speed_cmd", 1.0, source="test")
    host.write_field("enabled", True, source="test")
    host.advance(240)
    assert host.stale_fields == []
    host.advance(10)
    assert host.stale_fields == ["speed_cmd"]
    host.advance(750)
    assert host.stale_fields == ["speed_cmd", "enabled"] and host.cart.enabled is False
    assert toasts[-1].text == "enabled stale: no write for 1000 ms; reads its default False"
    host.stop()


@pytest.mark.parametrize(
    ("table", "message"),
    [
        ("fields = 5", "cart.toml: fields: expected a table of [fields.<field>] tables, got 5"),
        ("[fields.nope]\nstale_after_ms = 100",
         "cart.toml: fields.nope: cart RemoteCart has no field 'nope' (upper_io: speed_cmd, enabled)"),
        ("[fields.speed]\nstale_after_ms = 100",
         "cart.toml: fields.speed: stale_after_ms: speed is lower_io; only upper_io fields go stale"),
        ("[fields]\nspeed_cmd = 100",
         "cart.toml: fields.speed_cmd: expected a table of field settings, got 100"),
        ("[fields.speed_cmd]\nminimum = -1",
         "cart.toml: fields.speed_cmd: minimum: not a field setting a config may set (settable: stale_after_ms)"),
        ("[fields.speed_cmd]\nstale_after_ms = 0",
         "cart.toml: fields.speed_cmd: stale_after_ms: expected a positive finite number of ms, got 0"),
        ("[fields.speed_cmd]\nstale_after_ms = -20.5",
         "cart.toml: fields.speed_cmd: stale_after_ms: expected a positive finite number of ms, got -20.5"),
        ("[fields.speed_cmd]\nstale_after_ms = inf",
         "cart.toml: fields.speed_cmd: stale_after_ms: expected a positive finite number of ms, got inf"),
        ("[fields.speed_cmd]\nstale_after_ms = nan",
         "cart.toml: fields.speed_cmd: stale_after_ms: expected a positive finite number of ms, got nan"),
        ("[fields.speed_cmd]\nstale_after_ms = \"500\"",
         "cart.toml: fields.speed_cmd: stale_after_ms: expected a positive finite number of ms, got '500'"),
        ("[fields.speed_cmd]\nstale_after_ms = true",
         "cart.toml: fields.speed_cmd: stale_after_ms: expected a positive finite number of ms, got True"),
    ],
)
def test_a_bad_fields_table_is_an_error_naming_the_file_the_field_and_the_key(
    tmp_path: Path, table: str, message: str
) -> None:
    with pytest.raises(PluginError) as caught:
        run_with(tmp_path, table + "\n")
    assert str(caught.value).replace(str(tmp_path) + "/", "").startswith(message), str(caught.value)


CHECKED_PLUGIN = """
from ladder import CartDefinition, LadderLogic, upper_io, use_ladder_logic

class Cart(CartDefinition):
    speed_cmd = upper_io(0.0, unit="m/s", stale_after_ms=500)
    enabled = upper_io(False)

    @use_ladder_logic(interval_ms=20)
    class Control(LadderLogic["Cart"]):
        def operation(self, iteration):
            pass
"""


@pytest.mark.timeout(60)
def test_ladder_check_lists_stale_after_ms_as_the_config_sets_it_and_refuses_a_bad_one(tmp_path: Path) -> None:
    (tmp_path / "checked_cart.py").write_text(CHECKED_PLUGIN)
    good = tmp_path / "good.toml"
    good.write_text("[fields.enabled]\nstale_after_ms = 250\n")
    bad = tmp_path / "bad.toml"
    bad.write_text("[fields.enabled]\nstale_after_ms = -1\n")
    target = f"{tmp_path / 'checked_cart.py'}:Cart"

    def check(config: Path) -> subprocess.CompletedProcess[str]:
        return subprocess.run([sys.executable, "-m", "ladder", "check", target, "--config", str(config)],
                              capture_output=True, text=True, timeout=50)

    ran = check(good)
    assert ran.returncode == 0, ran.stderr
    assert "  upper_io speed_cmd = 0.0 m/s (stale after 500 ms)\n" in ran.stdout
    assert "  upper_io enabled = False (stale after 250 ms)\n" in ran.stdout
    ran = check(bad)
    assert ran.returncode == 2
    assert (f"ladder: {bad}: fields.enabled: stale_after_ms: expected a positive finite number of ms, got -1"
            in ran.stderr), ran.stderr
