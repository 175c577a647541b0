"""A run of a cart: what ``ladder run``, ``ladder bench`` and a scenario are made of.

- :class:`CartRun` resolves the cart and its config (a packaged bench config, loop overrides, the
  cart's own ``check_config``), as the command line and scenarios both name them;
- :func:`start_bench_peers` and :func:`bench_config` start the simulators a bench config names
  and lay their addresses into the config;
- :func:`run_cart` is the command's run between parsing and exit: the host, the bench script,
  the recording and the dashboard, the stop budget and the summary. What it shows a person (the
  live view, the dashboard's token, the closing lines) goes through the callers' hooks: the
  command line prints, this module only logs.

Nothing here parses arguments or chooses an exit code's meaning; :mod:`ladder.cli` does that.
"""

from __future__ import annotations

import collections
import enum
import json
import logging
import re
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from ladder import console
from ladder.configfile import key_text, read_toml
from ladder.errors import CartInitError, FieldValueError, LadderError, StoppedDuringInitError
from ladder.fields import FieldKind, fields_of
from ladder.host import DEFAULT_SHUTDOWN_TIMEOUT_S, DEFAULT_STOP_GRACE_S, CartHost
from ladder.plugins import (
    BENCH_GROUP,
    apply_field_overrides,
    apply_loop_overrides,
    config_search_path,
    load_cart_class,
    load_registered,
    packaged_configs,
)
from ladder.stats import LoopState, LoopStats
from ladder.toasts import Toast

logger = logging.getLogger("ladder.session")

#: Config tables the command consumes itself; the cart never sees them.
COMMAND_TABLES = ("loops", "fields", "bench")
#: Toasts a run keeps for its summary and live view.
TOASTS_KEPT = 200
#: How often a recording samples the bench's simulated devices.
RECORDED_DEVICES_INTERVAL_S = 0.1

#: Exit codes (README "The ladder command"). 0: a clean stop, including a stop asked for while
#: init() still ran. 1: init() failed, every loop ended, or the stop was not clean (a loop stuck
#: past the grace, shutdown() failing or overrunning its budget). 2: a bad plugin or config.
EXIT_OK = 0
EXIT_FAILURE = 1
EXIT_USAGE = 2


def read_config(path: str | None) -> dict[str, Any] | None:
    if path is None:
        return None
    return read_toml(path)


@dataclass(frozen=True)
class DashboardOptions:
    """Where to serve the dashboard, and the extra page origins it accepts (--dashboard-origin)."""

    address: tuple[str, int]
    allowed_origins: tuple[str, ...] = ()


class CartRun:
    """What one ``run`` / ``bench`` invocation (or a scenario's run) is made of: the cart and its config."""

    def __init__(
        self,
        target: str | type,
        config_path: str | None,
        *,
        bench: bool,
        patch: Callable[[dict[str, Any] | None], dict[str, Any] | None] | None = None,
    ) -> None:
        """``target`` names the cart (or is its class); ``patch`` changes the config as read
        (a scenario's ``[scenario.config]``) before anything is taken from it."""
        self.target = target if isinstance(target, str) else f"{target.__module__}:{target.__qualname__}"
        base_class = load_cart_class(target) if isinstance(target, str) else target
        if config_path is None and bench:
            packaged = packaged_configs(base_class).get("bench")
            config_path = str(packaged) if packaged is not None else None
            if packaged is None:
                logger.info("no bench config for %s (looked for %s): running it with no config and "
                            "no simulators; pass --config FILE for one", self.target,
                            config_search_path(base_class, "bench"))
        self.config_path = config_path
        self.source = config_path or "config"
        raw = read_config(config_path)
        if patch is not None:
            raw = patch(raw)
        self.raw_config = raw
        self.bench_table = (raw or {}).get("bench") if bench else None
        self.cart_class = apply_field_overrides(
            apply_loop_overrides(base_class, (raw or {}).get("loops"), self.source),
            (raw or {}).get("fields"), self.source,
        )
        self.config: dict[str, Any] | None = None
        if raw is not None:
            self.config = {key: value for key, value in raw.items() if key not in COMMAND_TABLES}

    def check_config(self, config: dict[str, Any] | None) -> None:
        """Validate the cart's tables with the cart's own ``check_config`` (when it has one)."""
        check = getattr(self.cart_class, "check_config", None)
        if check is None or config is None:
            return
        try:
            check(config, self.source)
        except (ValueError, TypeError, LookupError) as error:
            raise LadderError(str(error)) from None
        except BaseException as error:  # noqa: BLE001 - a plugin's bug, even sys.exit(): exit 2, say so
            raise LadderError(
                f"cart {self.cart_class.__name__}: check_config failed: {type(error).__name__}: {error}"
            ) from None


def bench_module(run: CartRun, where: str | None = None) -> Any:
    """The bench plugin (the ``ladder.bench`` entry point ``peers``) that serves a bench config."""
    return load_registered(BENCH_GROUP, "peers", f"{where or run.source}: [bench]")


def start_bench_peers(run: CartRun) -> tuple[Any, Any]:
    """Start the simulators a bench config names: (peers, bench settings), or (None, None)
    for a run with no ``[bench]`` table. A bad ``[bench]`` table is a :class:`LadderError`;
    a bus or pty that cannot be had raises what opening it raised."""
    if run.bench_table is None:
        return None, None
    try:
        return bench_module(run).start_bench(run.bench_table, run.config or {}, run.source)
    except ValueError as error:
        raise LadderError(str(error)) from None


_PLACEHOLDER = re.compile(r"\$\{[^}]*\}")


def check_no_placeholders(config: Any, source: str, where: str = "") -> None:
    """Refuse a ``${NAME.KEY}`` left in a config with no bench to fill it (a real config that
    was copied from a bench one): a LadderError naming the table and key."""
    if isinstance(config, dict):
        for key, value in config.items():
            check_no_placeholders(value, source, f"{where}.{key}" if where else str(key))
    elif isinstance(config, list):
        for index, value in enumerate(config):
            check_no_placeholders(value, source, f"{where}[{index}]")
    elif isinstance(config, str) and _PLACEHOLDER.search(config):
        raise LadderError(f"{source}: {where}: {config!r} is a bench placeholder, and this config has no [bench] "
                          "table to fill it: give the real value")


def bench_config(run: CartRun, peers: Any) -> dict[str, Any] | None:
    """The cart's config with the running simulators' addresses laid in (``${NAME.KEY}``),
    checked by the cart's ``check_config``."""
    try:
        config = peers.substitute(run.config or {}) if peers is not None else run.config
    except ValueError as error:  # a ${NAME.KEY} no simulator reported
        raise LadderError(str(error)) from None
    if peers is None:
        check_no_placeholders(config, run.source)
    run.check_config(config)
    return config


def check_bench(run: CartRun, where: str | None = None) -> Any:
    """Check a bench config without starting anything: its ``[bench]`` table, the cart's tables
    with stand-ins for the simulators' addresses, and the bench script; the bench settings."""
    bench = bench_module(run, where)
    try:
        settings = bench.read_bench_settings(run.bench_table, run.source, run.config or {})
        config = bench.substitute(run.config or {}, bench.expected_values(settings), run.source)
    except ValueError as error:
        raise LadderError(str(error)) from None
    run.check_config(config)
    check_script(run.cart_class, settings.script, run.source)
    return settings


def toast_simulator_death(peers: Any, host: CartHost) -> None:
    """Toast (at ERROR) if the bench's simulators die during the run: their devices are gone, so
    the run did not do what it was asked (:func:`run_cart` then ends with exit code 1)."""
    if peers is not None:
        peers.on_death(lambda text: host.toasts.post(text, None, level="error"))


def check_script(cart_class: type, script: Sequence[Any], source: str) -> None:
    """Refuse a bench script that writes a field that is not upper IO, or a value the field's
    own rules (:meth:`IOField.coerce`, as for a TOML value: no text for numbers) refuse."""
    upper = {field.name: field for field in fields_of(cart_class) if field.kind is FieldKind.UPPER_IO}
    for index, step in enumerate(script):
        for name, value in step.set.items():
            where = f"{source}: bench.script[{index}].set: {key_text(name)}"
            if name not in upper:
                raise LadderError(f"{where}: not an upper_io field of {cart_class.__name__} "
                                  f"(upper_io: {', '.join(upper) or 'none'})")
            try:
                upper[name].coerce(value, parse_text=False)
            except FieldValueError as error:
                raise LadderError(f"{where}: {error.problem}") from None


def run_script(host: CartHost, script: Sequence[Any], started: float, stop: threading.Event,
               recording: Any = None) -> None:
    """Write a bench script's values into the cart at their times (until ``stop`` is set)."""
    for index, step in enumerate(script):
        if stop.wait(max(0.0, started + step.at_s - time.monotonic())):
            return
        # Checked by check_script before the host started.
        values = {name: host.write_field(name, value, source="script").value for name, value in step.set.items()}
        text = ", ".join(f"{name} = {value!r}" for name, value in values.items())
        logger.info("bench script at %.1f s: %s", step.at_s, text)
        if recording is not None:
            recording.add_event("set", text, step=index, detail={"values": values})


def _json_value(value: Any) -> Any:
    if isinstance(value, enum.Enum):
        return value.value
    return str(value)


def write_summary(path: str, summary: dict[str, Any]) -> None:
    with open(path, "w", encoding="utf-8") as file:
        json.dump(summary, file, indent=2, default=_json_value)


@dataclass(frozen=True)
class StopBudget:
    """How long a stop may take: ``grace_s`` for running ticks (or a running ``init()``), then
    ``shutdown_timeout_s`` for ``shutdown()``."""

    grace_s: float = DEFAULT_STOP_GRACE_S
    shutdown_timeout_s: float = DEFAULT_SHUTDOWN_TIMEOUT_S


class LiveView(Protocol):
    """What :func:`run_cart` shows a run on (``ladder.console.LiveView``)."""

    dashboard_url: str | None
    interactive: bool

    def start(self) -> None: ...
    def stop(self) -> None: ...
    def update(self, snapshot: console.Snapshot) -> None: ...
    def on_toast(self, toast: Toast) -> None: ...


@dataclass
class RunHooks:
    """How a run shows itself to a person; each is optional (a scenario or a test needs none)."""

    view: LiveView | None = None
    #: Called with the dashboard server once it serves, before the view starts.
    on_dashboard: Callable[[Any], None] | None = None
    #: Called with the CartInitError of an init() that failed.
    on_init_failure: Callable[[CartInitError], None] | None = None


@dataclass
class RunOutcome:
    """How a :func:`run_cart` ended."""

    exit_code: int
    stats: dict[str, LoopStats] = field(default_factory=dict)
    recording: Any = None  # the recording's report (``ladder.recording.RecordingReport``) or None


def field_values(cart_class: type, cart: Any) -> dict[str, Any]:
    if cart is None:
        return {}
    return {io_field.name: getattr(cart, io_field.name) for io_field in fields_of(cart_class)}


def diagnostics(cart: Any) -> Any:
    if cart is None:
        return {}
    try:
        return dict(cart.diagnostics())
    except Exception as error:  # noqa: BLE001 - a summary must still be written
        return {"error": str(error)}


def view_title(run: CartRun) -> str:
    """The live view's title: the cart, what named it, and its config."""
    title = f"cart {run.cart_class.__name__} ({run.target})"
    if run.config_path:
        path = Path(run.config_path)
        try:
            path = path.resolve().relative_to(Path.cwd())
        except ValueError:
            pass
        title += f" config {path}"
    return title


def start_recording(settings: Any, host: CartHost, run: CartRun, peers: Any) -> Any:
    """Start recording ``host`` (before its ``init()``), with the bench's devices when there are."""
    from ladder.recording import Recording

    device_source = None
    if peers is not None:
        peers.start_sampling(RECORDED_DEVICES_INTERVAL_S)
        device_source = peers.take_samples
    run_info = {"command": "bench" if run.bench_table is not None else "run", "target": run.target,
                "config": run.config_path}
    return Recording(host, settings, run_info=run_info, device_source=device_source).start()


def start_dashboard(host: CartHost, options: DashboardOptions) -> Any:
    """Serve the dashboard for ``host``; the server, or None (said in the log) when it cannot."""
    from ladder.dashboard import start_dashboard as serve

    try:
        return serve(host, options.address, allowed_origins=options.allowed_origins)
    except NotImplementedError:
        logger.warning("the web dashboard is not available in this build; running without it")
    except OSError as error:
        logger.warning("could not serve the dashboard on %s:%d: %s; running without it", *options.address, error)
    return None


def run_cart(
    run: CartRun,
    config: dict[str, Any] | None,
    script: Sequence[Any],
    duration: float | None,
    dashboard: DashboardOptions | None,
    summary_json: str | None,
    stop_requested: threading.Event,
    peers: Any,
    budget: StopBudget,
    hosts: list[CartHost],
    record: Any = None,
    hooks: RunHooks | None = None,
) -> RunOutcome:
    """Run the cart until ``duration`` (None: until ``stop_requested``), then stop it within the budget.

    ``hosts`` receives the host as soon as it exists (so a signal handler can stop a running
    ``init()``); ``record`` is the ``--record`` settings or None; ``summary_json`` a path for the
    run's summary, taken between the loops' stop and ``shutdown()``.
    """
    hooks = hooks or RunHooks()
    cart_class = run.cart_class
    host = CartHost(cart_class, config, stop_grace_s=budget.grace_s,
                    shutdown_timeout_s=budget.shutdown_timeout_s)
    hosts.append(host)
    if stop_requested.is_set():
        host.request_stop()
    toast_simulator_death(peers, host)
    toasts: collections.deque[Toast] = collections.deque(maxlen=TOASTS_KEPT)
    toasts_lock = threading.Lock()  # delivered on the toasts' thread, read on this one
    view = hooks.view

    def keep_toast(toast: Toast) -> None:
        with toasts_lock:
            toasts.append(toast)
        if view is not None:
            view.on_toast(toast)

    def kept_toasts() -> list[Toast]:
        with toasts_lock:
            return list(toasts)

    host.toasts.subscribe(keep_toast)
    recording = start_recording(record, host, run, peers) if record is not None else None
    recording_report = None
    server = None
    exit_code = EXIT_OK
    init_error: str | None = None
    script_stop = threading.Event()
    started = time.monotonic()
    stopped = started
    closing: dict[str, Any] = {}  # the fields and devices as the loops left them, before shutdown()

    def snapshot() -> console.Snapshot:
        return console.take_snapshot(cart_class, host.cart, host.stats(), time.monotonic() - started,
                                     kept_toasts())

    def look_before_shutdown() -> None:
        closing["fields"] = field_values(cart_class, host.cart)
        closing["diagnostics"] = None  # a diagnostics() that never returns leaves this
        closing["diagnostics"] = diagnostics(host.cart)

    try:
        try:
            host.start()
        except StoppedDuringInitError as error:
            logger.warning("%s", error)  # the operator's stop: not a failure
            init_error = str(error)
        except CartInitError as error:
            if hooks.on_init_failure is not None:
                hooks.on_init_failure(error)
            init_error = str(error)
            exit_code = EXIT_FAILURE
        else:
            started = time.monotonic()
            if dashboard is not None:
                server = start_dashboard(host, dashboard)
                if server is not None and hooks.on_dashboard is not None:
                    hooks.on_dashboard(server)
            if script:
                threading.Thread(target=run_script, args=(host, script, started, script_stop, recording),
                                 name="bench-script", daemon=True).start()
            if view is not None:
                view.dashboard_url = server.url if server is not None else None
                view.start()
                if view.interactive:  # the frame at once; a status line once there is a rate to show
                    view.update(snapshot())
            deadline = None if duration is None else started + duration
            while not stop_requested.is_set() and not host.wait(0):
                wait = 1.0 if deadline is None else min(1.0, deadline - time.monotonic())
                if wait <= 0:
                    break
                stop_requested.wait(wait)
                if view is not None and not stop_requested.is_set():
                    view.update(snapshot())
    finally:
        script_stop.set()
        if view is not None:
            view.stop()
        stop_started = time.monotonic()
        host.stop(before_shutdown=look_before_shutdown if summary_json is not None else None)
        stopped = time.monotonic()
        if recording is not None:
            recording_report = recording.stop()
        if server is not None:
            server.stop()
    stats = host.stats()
    if stats and init_error is None and all(loop.state is LoopState.ENDED for loop in stats.values()):
        exit_code = EXIT_FAILURE
    if host.stop_faults:
        logger.error("the stop was not clean: %s", "; ".join(host.stop_faults))
        exit_code = EXIT_FAILURE
    if peers is not None and peers.failure is not None:
        logger.error("the bench did not run what it was asked: %s", peers.failure)
        exit_code = EXIT_FAILURE
    if summary_json is not None:
        if "fields" not in closing:  # the loops never ran: what init() left, after shutdown()
            closing = {"fields": field_values(cart_class, host.cart), "diagnostics": diagnostics(host.cart)}
        elif closing.get("diagnostics") is None:
            closing["diagnostics"] = {"error": "diagnostics() did not return before shutdown()"}
        ran_s = max(1e-9, stop_started - started)
        write_summary(summary_json, {
            "cart": cart_class.__name__,
            "target": run.target,
            "config": run.config_path,
            "exit_code": exit_code,
            "init_error": init_error,
            "ran_s": ran_s,
            "stop_s": stopped - stop_started,
            "loops": {
                name: {**loop.as_dict(), "mean_rate_hz": loop.ticks / ran_s}
                for name, loop in stats.items()
            },
            "ended_loops": host.ended_loops,
            "stop_faults": list(host.stop_faults),
            "fields": closing["fields"],  # both taken between the loops' stop and shutdown()
            "toasts": [toast.describe() for toast in kept_toasts()],
            "diagnostics": closing["diagnostics"],
            "simulators": dict(peers.where) if peers is not None else {},
            "simulators_failure": peers.failure if peers is not None else None,
            "recording": recording_report.as_dict() if recording_report is not None else None,
        })
    return RunOutcome(exit_code, stats, recording_report)
