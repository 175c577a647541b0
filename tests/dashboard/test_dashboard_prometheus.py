"""/metrics judged by Prometheus itself: promtool's linter, and a real server scraping a cart.

Both programs come from Debian's ``prometheus`` package, unpacked (not installed) by
``tools/peer-tools prometheus``; without them these tests skip, and fail under
``LADDER_REQUIRE_PEERS=1`` (CI).
"""

from __future__ import annotations

import json
import socket
import subprocess
import time
import urllib.parse
import urllib.request
from pathlib import Path

import pytest
from prometheus_client.openmetrics.parser import text_string_to_metric_families

from tests.support import time_factor

HOW_TO_GET_PROMETHEUS = (
    "run `tools/peer-tools prometheus` (Debian's prometheus package, unpacked into "
    "~/.cache/ladder-peers, no service installed)"
)
OPENMETRICS = "application/openmetrics-text;version=1.0.0,text/plain;version=0.0.4;q=0.5"


def test_promtool_accepts_the_exposition_of_a_running_cart(running, http, require_tool) -> None:
    promtool = require_tool("promtool", HOW_TO_GET_PROMETHEUS)
    host, server = running
    deadline = time.monotonic() + 10 * time_factor()
    while host.stats()["Control"].ticks < 25 and time.monotonic() < deadline:
        host.wait(0.05)
    host.cart.inject_fault = True  # a restart and an error toast: every family has samples
    while host.stats()["Control"].restarts < 1 and time.monotonic() < deadline:
        host.wait(0.05)
    status, text, kind = http(server.url + "metrics")
    assert status == 200 and kind.startswith("text/plain; version=")
    assert 'ladder_toasts_total{level="error"} 1.0' in text

    checked = subprocess.run([promtool, "check", "metrics"], input=text, capture_output=True,
                             text=True, timeout=30)
    assert (checked.returncode, checked.stdout + checked.stderr) == (0, ""), (
        "promtool check metrics found problems"
    )


def test_metrics_in_openmetrics_when_asked(stepped) -> None:
    _host, server = stepped
    request = urllib.request.Request(server.url + "metrics", headers={"Accept": OPENMETRICS})
    with urllib.request.urlopen(request, timeout=10) as reply:
        kind, text = reply.headers["Content-Type"], reply.read().decode()
    assert kind.startswith("application/openmetrics-text; version=1.0.0")
    families = {family.name: family for family in text_string_to_metric_families(text)}
    recent = families["ladder_loop_lateness_recent_seconds"]
    assert recent.type == "summary" and recent.unit == "seconds"
    quantiles = {s.labels["quantile"] for s in recent.samples if s.labels.get("loop") == "Control"
                 and s.name == recent.name}
    assert quantiles == {"0.5", "0.95", "0.99"}
    assert families["ladder_loop_ticks"].type == "counter"
    assert families["ladder_loop_lateness_seconds"].type == "histogram"


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def query(api: str, expression: str) -> list[dict]:
    url = f"{api}/api/v1/query?" + urllib.parse.urlencode({"query": expression})
    with urllib.request.urlopen(url, timeout=10) as reply:
        answer = json.load(reply)
    assert answer["status"] == "success", answer
    return answer["data"]["result"]


def query_until_answered(api: str, expression: str, timeout: float) -> list[dict]:
    """The query's result once Prometheus has the samples to answer it (it scrapes each 1 s)."""
    deadline = time.monotonic() + timeout * time_factor()
    while True:
        result = query(api, expression)
        if result:
            return result
        assert time.monotonic() < deadline, f"Prometheus had no answer to {expression} in time"
        time.sleep(0.5)  # polling an outside server: nothing to wait on but its next scrape


@pytest.mark.timeout(120)
def test_a_prometheus_server_scrapes_the_cart_and_answers_lateness_queries(
    running, require_tool, start_peer, tmp_path: Path
) -> None:
    prometheus = require_tool("prometheus", HOW_TO_GET_PROMETHEUS)
    host, server = running
    target = f"127.0.0.1:{server.port}"
    config = tmp_path / "prometheus.yml"
    config.write_text(
        "global:\n  scrape_interval: 1s\n  scrape_timeout: 1s\n  evaluation_interval: 1s\n"
        "scrape_configs:\n  - job_name: cart\n"
        f"    static_configs:\n      - targets: ['{target}']\n"
    )
    port = free_port()
    start_peer(
        [prometheus, f"--config.file={config}", f"--storage.tsdb.path={tmp_path / 'data'}",
         f"--web.listen-address=127.0.0.1:{port}", "--log.level=info"],
        ready=lambda line: "Server is ready to receive web requests" in line, timeout=60,
    )
    api = f"http://127.0.0.1:{port}"

    up = query_until_answered(api, 'up{job="cart"} == 1', 30)
    assert up[0]["metric"]["instance"] == target

    p99 = query_until_answered(api, 'ladder_loop_lateness_recent_seconds{loop="Control",quantile="0.99"}', 30)
    assert len(p99) == 1
    assert p99[0]["metric"] == {
        "__name__": "ladder_loop_lateness_recent_seconds", "job": "cart", "instance": target,
        "loop": "Control", "quantile": "0.99",
    }
    assert 0.0 <= float(p99[0]["value"][1]) < 0.5, "a 50 Hz loop is not late by half a second"

    with urllib.request.urlopen(f"{api}/api/v1/metadata?metric=ladder_loop_lateness_recent_seconds",
                                timeout=10) as reply:
        metadata = json.load(reply)["data"]["ladder_loop_lateness_recent_seconds"]
    assert [entry["type"] for entry in metadata] == ["summary"], "Prometheus reads the quantiles as a summary"

    from_buckets = query_until_answered(
        api, 'histogram_quantile(0.99, rate(ladder_loop_lateness_seconds_bucket{loop="Control"}[10s]))', 30
    )
    assert from_buckets[0]["metric"] == {"job": "cart", "instance": target, "loop": "Control"}
    assert 0.0 <= float(from_buckets[0]["value"][1]) < 0.5

    # rate() divides by the whole range: ask once the range is full of samples
    query_until_answered(api, 'count_over_time(ladder_loop_ticks_total{loop="Control"}[30s]) >= 8', 45)
    rate = query_until_answered(api, 'rate(ladder_loop_ticks_total{loop="Control"}[5s])', 30)
    assert 30.0 < float(rate[0]["value"][1]) < 60.0, "the Control loop ticks at 50 Hz"
    assert host.running
