"""The page in headless Chromium against a real ``ladder bench`` process.

It loads, shows the loops with live tick rates, hides the set controls without the token (and
with a wrong one), changes the commanded speed with it, shows the toast of an injected fault,
and shows the devices' decoded diagnostics with their raw values a click away. Another test
loads the page with its live stream blocked: the first paint already has the loops, the
fields, the devices and the plots' history, at 1400 and 800 px wide without horizontal
scrolling. Screenshots go to test-results/. A third test has Chromium attack it: a page of
another origin opens the live stream (refused), and a name rebound to the dashboard's address
reads /api/state (refused).

Waits are on the page's own state (its text, ``body[data-sample-time]`` of the last sample it
drew, ``body[data-access]``), never on time.
"""

from __future__ import annotations

import http.server
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from playwright.sync_api import Page, expect, sync_playwright

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
CHROMIUM = "/usr/bin/chromium"
RESULTS = REPO / "test-results"
SCREENSHOT = RESULTS / "dashboard.png"
CHROMIUM_ARGS = [
    "--no-sandbox",  # the tests run as root
    "--headless",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--disable-quic",
]
DASHBOARD_LINE = re.compile(r"^dashboard: (?P<url>http://\S+) \(token for writes: (?P<token>\S+)\)$")

pytestmark = pytest.mark.skipif(
    not os.access(CHROMIUM, os.X_OK) and shutil.which("chromium") is None,
    reason="Debian's chromium is not installed (apt-get install -y chromium)",
)


@dataclass
class Bench:
    process: subprocess.Popen[str]
    url: str = ""
    token: str = ""
    output: list[str] = field(default_factory=list)
    ready: threading.Event = field(default_factory=threading.Event)

    def drain(self) -> None:
        """Keep reading the live view so the pipe never fills; note the dashboard line."""
        assert self.process.stdout is not None
        for line in self.process.stdout:
            self.output.append(line.rstrip("\n"))
            found = DASHBOARD_LINE.match(line.strip())
            if found and not self.ready.is_set():
                self.url, self.token = found["url"], found["token"]
                self.ready.set()
        self.ready.set()


@pytest.fixture
def bench() -> Iterator[Bench]:
    yield from run_bench()


@pytest.fixture
def stale_bench(tmp_path: Path) -> Iterator[Bench]:
    """The bench with ``v_cmd`` going stale 700 ms after its last write (a ``[fields]`` table)."""
    config = tmp_path / "stale.toml"
    config.write_text("[fields.v_cmd]\nstale_after_ms = 700\n", encoding="utf-8")
    yield from run_bench("--config", str(config))


def run_bench(*extra_args: str) -> Iterator[Bench]:
    process = subprocess.Popen(
        [sys.executable, "-m", "ladder", "bench", f"{HERE / 'dashboard_cart.py'}:DashboardCart",
         "--dashboard", "127.0.0.1:0", "--duration", "150", *extra_args],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1,
    )
    running = Bench(process)
    threading.Thread(target=running.drain, daemon=True).start()
    try:
        assert running.ready.wait(30), "ladder bench printed no dashboard line"
        assert running.url, "ladder bench ended early:\n" + "\n".join(running.output[-30:])
        yield running
    finally:
        process.send_signal(signal.SIGTERM)
        try:
            process.wait(15)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(5)


def cart_state(page: Page, url: str) -> dict:
    reply = page.request.get(url + "api/state")
    assert reply.ok
    return reply.json()["sample"]


def number_in(page: Page, selector: str) -> float:
    return float(page.locator(selector).inner_text().split()[0])


def wait_until(condition, timeout_s: float = 60.0) -> bool:
    """Poll ``condition`` (a question to the server, not the page) until true or timed out."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.1)
    return condition()


def launch(playwright, *extra_args: str):
    return playwright.chromium.launch(
        executable_path=CHROMIUM if os.access(CHROMIUM, os.X_OK) else shutil.which("chromium"),
        args=[*CHROMIUM_ARGS, *extra_args],
    )  # playwright gives each launch a fresh temporary profile (user data dir)


def wait_for_next_sample(page: Page) -> None:
    """Until the page has drawn a sample newer than the one it shows now."""
    page.wait_for_function(
        "(before) => Number(document.body.dataset.sampleTime) > before",
        arg=float(page.evaluate("() => document.body.dataset.sampleTime")),
    )


@pytest.mark.timeout(150)
def test_dashboard_in_chromium_against_a_running_bench(bench: Bench) -> None:
    RESULTS.mkdir(exist_ok=True)
    with sync_playwright() as playwright:
        browser = launch(playwright)
        try:
            page = browser.new_page(viewport={"width": 1400, "height": 1000})
            page_errors: list[str] = []
            page.on("pageerror", lambda error: page_errors.append(str(error)))
            page.set_default_timeout(20_000)
            page.goto(bench.url)
            check_page(page, bench)
            page.screenshot(path=str(SCREENSHOT), full_page=True)
            assert not page_errors, page_errors
        finally:
            browser.close()
    assert SCREENSHOT.stat().st_size > 10_000


EVIL_PAGE = """<!doctype html><title>waiting</title><script>
const socket = new WebSocket("ws://127.0.0.1:%d/ws");
socket.onmessage = (event) => { document.title = "read: " + event.data.slice(0, 40); };
socket.onclose = (event) => { if (!document.title.startsWith("read")) document.title = "closed " + event.code; };
</script>"""


class _EvilPage(http.server.BaseHTTPRequestHandler):
    dashboard_port = 0

    def do_GET(self) -> None:  # noqa: N802 - the http.server API
        body = (EVIL_PAGE % self.dashboard_port).encode()
        self.send_response(200)
        self.send_header("Content-Type", "text/html")
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, *_arguments: object) -> None:
        pass


@pytest.mark.timeout(150)
def test_chromium_cannot_read_the_dashboard_from_another_origin(bench: Bench) -> None:
    port = int(bench.url.rsplit(":", 1)[1].strip("/"))
    _EvilPage.dashboard_port = port
    # the attacker's page, on a name that resolves to this machine (a LAN host, or a rebound name)
    evil = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _EvilPage)
    threading.Thread(target=evil.serve_forever, daemon=True).start()
    try:
        with sync_playwright() as playwright:
            browser = launch(playwright, "--host-resolver-rules=MAP evil.example 127.0.0.1")
            try:
                page = browser.new_page()
                page.set_default_timeout(20_000)
                page.goto(f"http://evil.example:{evil.server_address[1]}/")
                page.wait_for_function("() => document.title !== 'waiting'")
                assert page.title() == "closed 1006", "the stream opened for a foreign page"

                rebound = page.goto(f"http://evil.example:{port}/api/state")
                assert rebound is not None and rebound.status == 403
                assert "Host 'evil.example:" in rebound.json()["error"]
            finally:
                browser.close()
    finally:
        evil.shutdown()
        evil.server_close()
    output = "\n".join(bench.output)
    assert f"GET /ws from 127.0.0.1 refused: Origin 'http://evil.example:{evil.server_address[1]}'" in output, (
        "the dashboard itself refused the stream"
    )
    assert "GET /api/state from 127.0.0.1 refused: Host 'evil.example:" in output


def check_page(page: Page, bench: Bench) -> None:
    expect(page.locator("#cart-name")).to_have_text("DashboardCart")
    expect(page.locator("#connection")).to_have_text("live")
    expect(page.locator("#access")).to_have_text("read-only")

    # the loops, with their tick rates and tick counts updating live, every figure with its unit
    control = 'tr[data-loop="Control"]'
    expect(page.locator(f'{control} td[data-col="state"]')).to_have_text("running")
    expect(page.locator('tr[data-loop="Telemetry"]')).to_be_visible()
    page.wait_for_function(
        """() => parseFloat(document.querySelector('tr[data-loop="Control"] td[data-col="rate"]')
                .textContent) > 35"""
    )
    ticks = number_in(page, f'{control} td[data-col="ticks"]')
    page.wait_for_function(
        """(before) => parseFloat(document.querySelector('tr[data-loop="Control"] td[data-col="ticks"]')
                .textContent) > before + 10""",
        arg=ticks,
    )
    assert 35 < number_in(page, f'{control} td[data-col="rate"]') < 60
    expect(page.locator(f'{control} td[data-col="rate"]')).to_have_text(re.compile(r"^\d+\.\d Hz$"))
    for column in ("p50", "p99", "max", "op99"):
        expect(page.locator(f'{control} td[data-col="{column}"]')).to_have_text(re.compile(r"^\d+\.\d{3} ms$"))
    expect(page.locator(control)).to_contain_text("every 20 ms")
    expect(page.locator('tr[data-field="v_cmd"] .unit')).to_have_text("m/s")
    expect(page.locator('tr[data-field="battery_v"] .unit')).to_have_text("V")

    check_devices(page)

    v_cmd = page.locator('form[data-write="v_cmd"]')
    message = page.locator("#write-message")
    hint = page.locator("#access-hint")

    # without the token the set controls are hidden, with a hint how to get write access;
    # the server refuses a write all the same
    expect(v_cmd).to_be_hidden()
    expect(page.locator('input[data-write="inject_fault"]')).to_be_hidden()
    expect(hint).to_contain_text("paste the write token the ladder command printed at start")
    refused = page.request.post(bench.url + "api/fields/v_cmd", data={"value": 1.2})
    assert refused.status == 401 and "read-only" in refused.json()["error"]
    assert cart_state(page, bench.url)["fields"]["v_cmd"] == 0.0

    # a wrong token is found out at once: still read-only
    page.locator("#token").fill(bench.token + "x")
    page.locator("#token-form button").click()
    expect(page.locator("#access")).to_have_text("wrong token: read-only")
    expect(hint).to_contain_text("not this dashboard's token")
    expect(v_cmd).to_be_hidden()

    # with the token the controls appear, the commanded speed changes, and the wheel follows
    page.locator("#token").fill(bench.token)
    page.locator("#token-form button").click()
    expect(page.locator("#access")).to_have_text("token set: writes enabled")
    expect(hint).to_be_hidden()
    v_cmd.locator("input").fill("1.2")
    v_cmd.locator("button").click()
    expect(message).to_have_text("v_cmd set to 1.200 (was 0.000)")
    expect(page.locator('tr[data-field="v_cmd"] .value')).to_have_text("1.200")
    assert cart_state(page, bench.url)["fields"]["v_cmd"] == 1.2
    page.wait_for_function(
        """() => parseFloat(document.querySelector('tr[data-field="v_est"] .value').textContent) > 1.1"""
    )

    # a bad value is refused with the field's message and changes nothing
    v_cmd.locator("input").fill("fast")
    v_cmd.locator("button").click()
    expect(message).to_have_text("refused: field 'v_cmd': expected float, got 'fast'")
    v_cmd.locator("input").fill("4")
    v_cmd.locator("button").click()
    expect(message).to_have_text("refused: field 'v_cmd': 4.0 is above maximum 1.5")
    assert cart_state(page, bench.url)["fields"]["v_cmd"] == 1.2

    # a fault injected from the page: its toast arrives and the loop restarts. The loop resets
    # inject_fault within a tick, so the box may be unchecked again by the time anyone looks:
    # click it (not check(), which asserts the box stayed checked) and wait for the reply.
    page.locator('input[data-write="inject_fault"]').click()
    expect(message).to_have_text("inject_fault set to true (was false)")
    toast = page.locator("#toasts li", has_text="Ladder broken: injected fault")
    expect(toast).to_be_visible()
    expect(toast.locator(".source")).to_have_text("[Control]")
    expect(page.locator(f'{control} td[data-col="restarts"]')).to_have_text("1")
    expect(page.locator(f'{control} td[data-col="state"]')).to_have_text("running")
    expect(page.locator("#loop-errors")).to_contain_text("Control: last error: injected fault")
    expect(page.locator('input[data-write="inject_fault"]')).not_to_be_checked()  # the loop reset it

    # the plots: one per unit (m/s: v_cmd and v_est; V: battery_v), none for ints or monitors
    assert page.eval_on_selector_all(".plot", "plots => plots.map((plot) => plot.dataset.plot)") == ["m/s", "V"]
    page.locator('#plot-windows button[data-seconds="300"]').click()
    expect(page.locator("#plots-window")).to_have_text("last 5 min")
    check_autoscale(page)


def check_autoscale(page: Page) -> None:
    """The plots' value axis: the data's range, widened to a minimum span, on round steps."""
    steady, resting, zero, wide = page.evaluate("""() => [
        valueRange({span: 0}, 1.0, 1.0016),   // a steady 1 rad/s with a little noise
        valueRange({span: 3}, 0, 0),          // a field declared -1.5 ... 1.5, at rest
        valueRange({span: 0}, 0, 0),
        valueRange({span: 0}, -2.3, 7.9),
    ]""")
    assert steady["low"] < 0.951 and steady["high"] > 1.049, f"not 1.0000-1.0016: {steady}"
    assert steady["high"] - steady["low"] <= 0.2, steady
    assert resting["low"] < -0.149 and resting["high"] > 0.149 and resting["high"] - resting["low"] <= 0.5, resting
    assert zero["low"] < -0.49 and zero["high"] > 0.49, zero
    assert wide["low"] <= -2.3 and wide["high"] >= 7.9 and wide["step"] in (2, 2.5, 5), wide


def check_devices(page: Page) -> None:
    """Diagnostics decoded for people: a summary first, the rest folded, raw values a click away."""
    drive = page.locator('[data-device="wheel_drive"]')
    expect(drive.locator(".device-head .badge")).to_have_text("operation_enabled")
    assert drive.locator("dl.summary dt").all_inner_texts() == [
        "statusword", "nmt_state", "speed_m_s", "last_emcy", "heartbeat_age_ms",
    ]
    statusword = drive.locator('dl.summary dd[data-key="statusword"]')
    expect(statusword).to_have_text("operation enabled (voltage enabled, remote, target reached)")
    expect(statusword).to_have_attribute("title", re.compile(r"^raw 1591 = 0x0637"))
    expect(drive.locator('dd[data-key="heartbeat_age_ms"]')).to_have_text("12.500 ms")
    expect(drive.locator('dd[data-key="nmt_state"]')).to_have_text("operational")

    statusword.click()  # the raw value, and it stays shown while samples arrive
    expect(statusword).to_have_text("1591 = 0x0637")
    wait_for_next_sample(page)
    expect(statusword).to_have_text("1591 = 0x0637")
    statusword.click()
    expect(statusword).to_have_text("operation enabled (voltage enabled, remote, target reached)")

    folded = drive.locator('details dd[data-key="tpdo_received"]')
    expect(folded).to_be_hidden()
    expect(drive.locator("details summary")).to_have_text("details (18)")
    drive.locator("details summary").click()
    expect(folded).to_be_visible()
    wait_for_next_sample(page)
    expect(folded).to_be_visible()  # an open details stays open
    drive.locator("details summary").click()
    expect(folded).to_be_hidden()

    pack = page.locator('[data-device="pack"]')  # no summary of its own: the well-known keys
    assert pack.locator("dl.summary dt").all_inner_texts() == [
        "online", "state_of_charge", "voltage", "current", "temperature",
    ]
    expect(pack.locator('dd[data-key="state_of_charge"]')).to_have_text("82 %")
    expect(pack.locator('dd[data-key="temperature"]')).to_have_text("24 °C")


BLOCK_THE_STREAM = """
window.WebSocket = class {  // the live stream never opens: all the page has is what it came with
  constructor() { window.streamsBlocked = (window.streamsBlocked || 0) + 1; }
  close() {}
};
"""


@pytest.mark.timeout(150)
def test_first_paint_has_the_state_before_the_stream_opens(bench: Bench) -> None:
    RESULTS.mkdir(exist_ok=True)
    with sync_playwright() as playwright:
        browser = launch(playwright)
        try:
            context = browser.new_context()
            context.add_init_script(BLOCK_THE_STREAM)
            page = context.new_page()
            page.set_default_timeout(20_000)
            page_errors: list[str] = []
            page.on("pageerror", lambda error: page_errors.append(str(error)))
            # the host has run a few seconds: its history holds points from before the page opened
            assert wait_until(
                lambda: len(page.request.get(bench.url + "api/state").json()["history"]["points"]) >= 4
            ), "the dashboard kept no history while no page was open"
            for width in (1400, 800):
                page.set_viewport_size({"width": width, "height": 1000})
                page.goto(bench.url, wait_until="load")
                shown = page.evaluate(FIRST_PAINT)  # at once: nothing waited for after load
                page.screenshot(path=str(RESULTS / f"dashboard-first-paint-{width}.png"))
                assert shown["streams"] == 1, "the page tried its live stream"
                assert shown["cart"] == "DashboardCart"
                assert shown["connection"] == "snapshot" and shown["badge"].startswith("as of "), shown
                assert shown["loops"] == ["Control", "Telemetry"]
                assert shown["ticks"] > 0 and shown["rate"].endswith(" Hz")
                assert shown["v_cmd"] == "0.000" and shown["battery_v"] == "48.200"
                assert shown["devices"] == ["wheel_drive", "pack"]
                assert shown["plots"] == {"m/s": shown["plots"]["m/s"], "V": shown["plots"]["V"]}
                assert min(shown["plots"].values()) >= 4, f"plots drawn from the server's history: {shown}"
                assert shown["scroll_width"] <= width, f"no horizontal scroll at {width} px: {shown}"
                assert not shown["overflowing"], f"no section scrolls sideways at {width} px: {shown}"
            assert not page_errors, page_errors
        finally:
            browser.close()


FIRST_PAINT = """() => ({
    streams: window.streamsBlocked,
    cart: document.querySelector('#cart-name').textContent,
    connection: document.body.dataset.connection,
    badge: document.querySelector('#connection').textContent,
    loops: [...document.querySelectorAll('#loops tbody tr')].map((row) => row.dataset.loop),
    ticks: parseInt(document.querySelector('tr[data-loop="Control"] td[data-col="ticks"]').textContent),
    rate: document.querySelector('tr[data-loop="Control"] td[data-col="rate"]').textContent,
    v_cmd: document.querySelector('tr[data-field="v_cmd"] .value').textContent,
    battery_v: document.querySelector('tr[data-field="battery_v"] .value').textContent,
    devices: [...document.querySelectorAll('[data-device]')].map((card) => card.dataset.device),
    plots: Object.fromEntries([...document.querySelectorAll('.plot')].map(
        (plot) => [plot.dataset.plot, Number(plot.dataset.points)])),
    scroll_width: document.documentElement.scrollWidth,
    overflowing: [...document.querySelectorAll('section')]
        .filter((section) => section.scrollWidth > section.clientWidth + 1).map((section) => section.id),
})"""


@pytest.mark.timeout(150)
def test_a_stale_command_shows_its_last_value_greyed_beside_what_the_cart_reads(stale_bench: Bench) -> None:
    with sync_playwright() as playwright:
        browser = launch(playwright)
        try:
            page = browser.new_page(viewport={"width": 1400, "height": 1000})
            page.set_default_timeout(20_000)
            page.goto(stale_bench.url)
            row = page.locator('tr[data-field="v_cmd"]')
            expect(row).to_contain_text("stale after 700 ms")
            page.locator("#token").fill(stale_bench.token)
            page.locator("#token-form button").click()
            expect(page.locator("#access")).to_have_text("token set: writes enabled")
            form = page.locator('form[data-write="v_cmd"]')
            form.locator("input").fill("0.8")
            form.locator("button").click()
            expect(page.locator("#write-message")).to_contain_text("v_cmd set to 0.800")
            # no further write: 700 ms on, the cart reads the default and the page says so
            expect(row).to_have_attribute("data-stale", "true", timeout=10_000)
            last = row.locator(".last-written")
            expect(last).to_have_text("stale; last written 0.800")
            assert cart_state(page, stale_bench.url)["fields"]["v_cmd"] == 0.0
            greyed = last.evaluate("(node) => getComputedStyle(node).color")
            value_color = row.locator(".value").evaluate("(node) => getComputedStyle(node).color")
            assert greyed != value_color, (greyed, value_color)
            # the next write lifts it
            form.locator("button").click()
            expect(row).to_have_attribute("data-stale", "false")
            expect(last).to_have_text("")
        finally:
            browser.close()
