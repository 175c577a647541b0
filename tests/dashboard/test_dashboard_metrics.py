"""/metrics: Prometheus text read back with prometheus_client's own parser, against host.stats()."""

from __future__ import annotations

import logging
import time

import pytest
from prometheus_client.parser import text_string_to_metric_families

from ladder import CartHost
from ladder.dashboard import start_dashboard
from ladder.dashboard.metrics import ToastCounter
from ladder.stats import HISTOGRAM_BOUNDS_S, LoopState
from ladder.testing import SteppedHost
from ladder.toasts import Toasts


def scrape(http, url: str) -> dict[str, dict]:
    """Families by name; each: type and {(sample name, sorted labels): value}."""
    status, text, kind = http(url + "metrics")
    assert status == 200
    assert kind.startswith("text/plain; version=")
    families = {}
    for family in text_string_to_metric_families(text):
        samples = {
            (sample.name, tuple(sorted(sample.labels.items()))): sample.value
            for sample in family.samples
        }
        families[family.name] = {"type": family.type, "samples": samples}
    return families


def value(families: dict, family: str, sample: str, **labels: str) -> float:
    return families[family]["samples"][(sample, tuple(sorted(labels.items())))]


def check_against_stats(families: dict, host) -> None:
    stats = host.stats()
    assert stats, "the cart has loops"
    for name, loop in stats.items():
        for family, attribute in [
            ("ladder_loop_ticks", "ticks"), ("ladder_loop_overruns", "overruns"),
            ("ladder_loop_skipped_ticks", "skipped"), ("ladder_loop_restarts", "restarts"),
            ("ladder_loop_errors", "errors"), ("ladder_loop_stalls", "stalls"),
        ]:
            assert families[family]["type"] == "counter"
            assert value(families, family, family + "_total", loop=name) == getattr(loop, attribute)
        for family, distribution in [
            ("ladder_loop_lateness_seconds", loop.lateness),
            ("ladder_loop_duration_seconds", loop.duration),
        ]:
            assert families[family]["type"] == "histogram"
            buckets = {
                float(dict(labels)["le"]): count
                for (sample, labels), count in families[family]["samples"].items()
                if sample == family + "_bucket" and dict(labels)["loop"] == name
            }
            assert sorted(buckets) == [*HISTOGRAM_BOUNDS_S, float("inf")]
            cumulative = 0
            for bound, count in zip([*HISTOGRAM_BOUNDS_S, float("inf")], distribution.histogram):
                cumulative += count
                assert buckets[bound] == cumulative, (family, name, bound)
            assert buckets[float("inf")] == distribution.count
            assert value(families, family, family + "_count", loop=name) == distribution.count
            assert value(families, family, family + "_sum", loop=name) == pytest.approx(distribution.sum_s)
        assert value(families, "ladder_loop_interval_seconds", "ladder_loop_interval_seconds", loop=name) == (
            pytest.approx(loop.interval_ms / 1000.0)
        )
        assert value(families, "ladder_loop_lateness_max_seconds", "ladder_loop_lateness_max_seconds",
                     loop=name) == pytest.approx(loop.lateness.max_ms / 1000.0)
        recent = "ladder_loop_lateness_recent_seconds"
        assert families[recent]["type"] == "summary"
        for quantile, percentile_ms in [("0.5", loop.lateness.p50_ms), ("0.95", loop.lateness.p95_ms),
                                        ("0.99", loop.lateness.p99_ms)]:
            assert value(families, recent, recent, loop=name, quantile=quantile) == (
                pytest.approx(percentile_ms / 1000.0)
            )
        assert value(families, recent, recent + "_count", loop=name) == loop.lateness.count
        assert value(families, recent, recent + "_sum", loop=name) == pytest.approx(loop.lateness.sum_s)
        for state in LoopState:
            assert value(families, "ladder_loop_state", "ladder_loop_state", loop=name, state=state.value) == (
                1.0 if loop.state is state else 0.0
            )


def test_metrics_of_a_stepped_host_match_its_stats_including_a_fault(stepped, http) -> None:
    host, server = stepped
    host.cart.inject_fault = True
    host.advance(1000)  # the fault, then the restart 200 ms later
    host.cart.v_cmd = 1.25
    host.advance(100)
    families = scrape(http, server.url)

    check_against_stats(families, host)
    assert host.stats()["Control"].restarts == 1
    assert value(families, "ladder_loop_restarts", "ladder_loop_restarts_total", loop="Control") == 1
    assert value(families, "ladder_toasts", "ladder_toasts_total", level="error") == 1
    assert value(families, "ladder_device_state", "ladder_device_state",
                 device="wheel_drive", state="operation_enabled") == 1
    assert value(families, "ladder_device_value", "ladder_device_value",
                 device="wheel_drive", key="temperature_c") == 31.5
    assert value(families, "ladder_device_value", "ladder_device_value",
                 device="wheel_drive", key="faulted") == 0
    assert value(families, "ladder_device_value", "ladder_device_value",
                 device="wheel_drive", key="link.frames_sent") == host.cart.control_ticks, "nested values spread out"
    assert ("ladder_device_value", (("device", "wheel_drive"), ("key", "firmware"))) not in (
        families["ladder_device_value"]["samples"]
    ), "text diagnostics are not numbers"
    assert value(families, "ladder_field_value", "ladder_field_value", field="v_cmd", kind="upper_io") == 1.25
    assert value(families, "ladder_field_value", "ladder_field_value", field="v_est", kind="lower_io") == (
        pytest.approx(host.cart.v_est)
    )
    assert value(families, "ladder_cart_running", "ladder_cart_running") == 1
    assert value(families, "ladder_diagnostics_failing", "ladder_diagnostics_failing") == 0


def test_metrics_of_a_real_time_host_match_its_stats_after_stop(cart_class: type, http) -> None:
    host = CartHost(cart_class)
    server = start_dashboard(host, ("127.0.0.1", 0))
    try:
        host.start()
        deadline = time.monotonic() + 10
        while host.stats()["Control"].ticks < 25 and time.monotonic() < deadline:
            host.wait(0.05)
        host.stop()  # statistics stay readable and no longer change
        families = scrape(http, server.url)
    finally:
        server.stop()
        host.stop()
    check_against_stats(families, host)
    assert host.stats()["Control"].ticks >= 25
    assert value(families, "ladder_loop_state", "ladder_loop_state", loop="Control", state="stopped") == 1
    assert value(families, "ladder_cart_running", "ladder_cart_running") == 0


def test_metrics_still_served_when_diagnostics_raise(cart_class: type, caplog, http) -> None:
    host = SteppedHost(cart_class, config={"diagnostics_fail": True})
    host.start()
    host.advance(100)
    server = start_dashboard(host, ("127.0.0.1", 0))
    try:
        with caplog.at_level(logging.WARNING, logger="ladder.dashboard"):
            first = scrape(http, server.url)
            scrape(http, server.url)
        check_against_stats(first, host)
    finally:
        server.stop()
        host.stop()
    assert value(first, "ladder_diagnostics_failing", "ladder_diagnostics_failing") == 1
    assert not first["ladder_device_state"]["samples"]
    warnings = [record for record in caplog.records if "drive did not answer" in record.getMessage()]
    assert len(warnings) == 1, "a repeated failure is logged once"


def test_toasts_are_counted_with_their_folded_repeats() -> None:
    now = [0.0]
    toasts = Toasts(clock=lambda: now[0], synchronous=True, deliver_first=3, fold_interval_s=10.0)
    counter = ToastCounter()
    delivered = []
    toasts.subscribe(delivered.append)
    toasts.subscribe(counter.add)
    for second in range(10):
        now[0] = float(second)
        toasts.post("Ladder broken: bus off", "Control", level="error")
    assert len(delivered) == 3 and counter.by_level() == {"error": 3}, "repeats 4-10 are folded"
    now[0] = 12.5  # the fold interval since the last delivery (t=2) has passed
    toasts.post("Ladder broken: bus off", "Control", level="error")
    toasts.post("battery low", None, level="warning")
    assert counter.by_level() == {"error": 11, "warning": 1}


def test_error_toasts_of_one_kind_count_once_each_and_memory_stays_bounded() -> None:
    now = [0.0]
    toasts = Toasts(clock=lambda: now[0], synchronous=True, deliver_first=3, fold_interval_s=10.0)
    counter = ToastCounter()
    delivered: list = []
    toasts.subscribe(counter.add)
    toasts.subscribe(delivered.append)
    for index in range(5000):  # a value in every text: one kind, folded by kind
        now[0] = index / 100.0
        toasts.post(f"Ladder broken: bus off at {index}", "Control", level="error", kind="CanError@x.py:1")
    for index in range(3 * ToastCounter.MAX_KINDS):  # many kinds, each once
        toasts.post(f"note {index}", None, level="info")
    counts = counter.by_level()
    # 3 delivered, then one folded delivery per 10 s carrying the running count: every repeat up
    # to the last delivery is counted once, though the texts all differ.
    errors = [toast for toast in delivered if toast.level == "error"]
    assert 3 < len(errors) < 10 and errors[-1].count > 4000
    assert counts["error"] == errors[-1].count
    assert counts["info"] == 3 * ToastCounter.MAX_KINDS
    assert len(counter._seen) <= ToastCounter.MAX_KINDS
