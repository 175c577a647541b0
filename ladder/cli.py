"""The ``ladder`` command: run, bench, check and replay cart plugins."""

from __future__ import annotations

import argparse
import contextlib
import inspect
import logging
import os
import signal
import sys
import threading
from pathlib import Path
from collections.abc import Callable, Iterator
from typing import Any, Sequence

from ladder import console
from ladder.cart import discover_loops
from ladder.errors import CartInitError, LadderError
from ladder.fields import fields_of
from ladder.host import DEFAULT_SHUTDOWN_TIMEOUT_S, DEFAULT_STOP_GRACE_S, CartHost
from ladder.plugins import (
    SIMULATOR_GROUP,
    apply_field_overrides,
    apply_loop_overrides,
    config_search_path,
    load_cart_class,
    load_registered,
    packaged_configs,
    registered,
)
from ladder.recording.options import add_record_options, recording_settings
from ladder.recording.plot import add_plot_command
from ladder.replay.command import add_replay_command
from ladder.session import (
    EXIT_FAILURE,
    EXIT_OK,
    EXIT_USAGE,
    CartRun,
    DashboardOptions,
    RunHooks,
    StopBudget,
    bench_config,
    check_bench,
    check_no_placeholders,
    check_script,
    read_config,
    run_cart,
    start_bench_peers,
    view_title,
)

logger = logging.getLogger("ladder.cli")

#: What ``ladder bench`` runs with no arguments: the differential-drive cart on its bench config.
DEFAULT_BENCH_CART = "diff_drive"
#: Libraries whose INFO records are kept out of the cart's log unless --log-level debug.
NOISY_LIBRARIES = ("canopen", "can", "pymodbus")

DASHBOARD_ORIGIN_HELP = (
    "another address pages may reach the dashboard by, e.g. https://cart.example behind a proxy "
    "(repeatable; its own address, IP addresses and this machine's name need none)"
)


_SYSLOG_PRIORITY = {
    logging.CRITICAL: 2,
    logging.ERROR: 3,
    logging.WARNING: 4,
    logging.INFO: 6,
    logging.DEBUG: 7,
}


class JournaldFormatter(logging.Formatter):
    """``<priority>logger: message``: journald reads the prefix as the syslog level."""

    def format(self, record: logging.LogRecord) -> str:
        priority = _SYSLOG_PRIORITY.get(record.levelno, 6)
        text = f"{record.name}: {record.getMessage()}"
        if record.exc_info:
            text += "\n" + self.formatException(record.exc_info)
        return "\n".join(f"<{priority}>{line}" for line in text.splitlines())


#: The prefix of the command's own error lines (``ladder: ...``): journald's ERR priority when
#: the log format is journald, so the journal files them as errors.
_error_prefix = ""


def error_line(text: str) -> None:
    """Print one of the command's own errors on stderr: ``ladder: <text>``."""
    print(f"{_error_prefix}ladder: {text}", file=sys.stderr, flush=True)


def configure_logging(level: str, log_format: str) -> None:
    global _error_prefix
    handler = logging.StreamHandler(sys.stderr)
    if log_format == "auto":
        log_format = "journald" if os.environ.get("JOURNAL_STREAM") else "plain"
    _error_prefix = f"<{_SYSLOG_PRIORITY[logging.ERROR]}>" if log_format == "journald" else ""
    if log_format == "journald":
        handler.setFormatter(JournaldFormatter())
    else:
        handler.setFormatter(
            logging.Formatter("%(asctime)s %(levelname)-7s %(name)s: %(message)s")
        )
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level.upper())
    if level.upper() != "DEBUG":
        # The bus libraries narrate every NMT command at INFO; their warnings still show.
        for library in NOISY_LIBRARIES:
            logging.getLogger(library).setLevel(logging.WARNING)


def parse_address(text: str) -> tuple[str, int]:
    """``HOST:PORT`` or ``PORT`` (on 127.0.0.1)."""
    host, _, port = text.rpartition(":")
    try:
        number = int(port)
    except ValueError:
        raise LadderError(f"--dashboard {text!r}: expected HOST:PORT or PORT") from None
    if not 0 <= number <= 65535:
        raise LadderError(f"--dashboard {text!r}: port {number} is out of range")
    return (host.strip("[]") or "127.0.0.1", number)


@contextlib.contextmanager
def _stop_on_signals(on_signal: Callable[[signal.Signals], Any]) -> Iterator[None]:
    """Ctrl-C and SIGTERM call ``on_signal`` (instead of ending the process) while in the block:
    a stop goes through the stop budget, shutdown() and the reports."""
    previous = {}
    for signum in (signal.SIGINT, signal.SIGTERM):
        previous[signum] = signal.signal(signum, lambda number, _frame: on_signal(signal.Signals(number)))
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)


def _host_run(
    run: CartRun,
    duration: float | None,
    live: bool,
    dashboard: DashboardOptions | None = None,
    summary_json: str | None = None,
    budget: StopBudget | None = None,
    recording: Any = None,
) -> int:
    """``recording``: the ``--record`` settings (``ladder.recording.RecordingSettings``) or None."""
    stop_requested = threading.Event()
    hosts: list[CartHost] = []  # told of a stop as well, so a running init() gives up
    left_running: list[threading.Thread] = []

    def request_stop(signum: signal.Signals) -> None:  # Ctrl-C and SIGTERM: as stop()
        logger.info("cart %s: %s received, stopping", run.cart_class.__name__, signum.name)
        stop_requested.set()
        for host in hosts:
            host.request_stop()

    with _stop_on_signals(request_stop):
        exit_code = _bench_and_run(run, duration, live, dashboard, summary_json, budget, recording,
                                   stop_requested, hosts)
        for host in hosts:
            left_running += host.abandoned_threads
    if left_running:
        _end_process(exit_code, left_running)
    return exit_code


def _bench_and_run(run: CartRun, duration: float | None, live: bool, dashboard: DashboardOptions | None,
                   summary_json: str | None, budget: StopBudget | None, recording: Any,
                   stop_requested: threading.Event, hosts: list[CartHost]) -> int:
    """Start the bench's simulators, run the cart, print its closing lines; the exit code."""
    peers = None
    try:
        try:
            peers, bench_settings = start_bench_peers(run)
        except LadderError:
            raise
        except Exception as error:  # noqa: BLE001 - a bus or pty that cannot be had: say why, exit 1
            logger.error("bench simulators could not start: %s", error)
            return EXIT_FAILURE
        script = bench_settings.script if bench_settings is not None else ()
        config = bench_config(run, peers)
        check_script(run.cart_class, script, run.source)
        if peers is not None:
            for name, where in peers.where.items():
                logger.info("simulator %s runs in the %s", name, where)
        hooks = RunHooks(view=console.LiveView(view_title(run)) if live else None,
                         on_dashboard=_announce_dashboard, on_init_failure=_report_init_failure)
        outcome = run_cart(run, config, script, duration, dashboard, summary_json, stop_requested, peers,
                           budget or StopBudget(), hosts, recording, hooks)
        exit_code = outcome.exit_code
        closing_summary = console.summary(outcome.stats)
        if closing_summary:
            print(closing_summary, flush=True)
        if outcome.recording is not None:
            print(outcome.recording.describe(), flush=True)
        return exit_code
    finally:
        if peers is not None:
            peers.stop()


def _end_process(exit_code: int, left_running: Sequence[threading.Thread]) -> None:
    """End the process now: the stop gave up on threads still running plugin code.

    Waiting for the interpreter's own exit could hang on a thread such code holds, or crash on
    a daemon thread writing while the interpreter finalises.
    """
    names = ", ".join(sorted({thread.name for thread in left_running if thread.is_alive()})) or "none now"
    logger.warning("exiting with code %d without waiting for %s", exit_code, names)
    for handler in logging.getLogger().handlers:
        handler.flush()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(exit_code)


def _report_init_failure(error: CartInitError) -> None:
    """One line on stderr: ``ladder: cart X: init() failed: <message>``.

    The host logged the traceback: at DEBUG for an expected failure (hardware absent or silent,
    see :func:`ladder.errors.is_expected_failure`; ``--verbose`` shows it), else at ERROR.
    """
    error_line(str(error))


def _announce_dashboard(server: Any) -> None:
    """Show the dashboard's write token once, before the live view starts and never in it.

    Under systemd (``JOURNAL_STREAM``) stderr is the journal, which others may read: the token
    goes to a file only the service's user can read, and the log names the file.
    """
    if os.environ.get("JOURNAL_STREAM"):
        try:
            path = server.write_token_file()
        except OSError as error:
            logger.warning("dashboard %s: cannot write the token file (%s); the page stays read-only", server.url, error)
        else:
            logger.info("dashboard %s: token for writes in %s (readable by this user only)", server.url, path)
        return
    print(f"dashboard: {server.url} (token for writes: {server.token})", file=sys.stderr, flush=True)


def dashboard_options(address: str, origins: Sequence[str] | None) -> DashboardOptions:
    """--dashboard and --dashboard-origin checked; a malformed one is a usage error."""
    from ladder.dashboard.access import OriginError, normalize_origin

    try:
        allowed = tuple(normalize_origin(origin) for origin in origins or ())
    except OriginError as error:
        raise LadderError(f"--dashboard-origin: {error}") from None
    return DashboardOptions(parse_address(address), allowed)


def _stop_budget(arguments: argparse.Namespace) -> StopBudget:
    return StopBudget(arguments.stop_grace, arguments.shutdown_timeout)


#: What ``ladder run`` says when it is given no config.
RUN_NEEDS_CONFIG = "run needs --config FILE (the deployment config); for simulated drives use ladder bench"


def command_run(arguments: argparse.Namespace) -> int:
    if arguments.config is None:  # exit 2, before anything starts: systemd must not retry this
        raise LadderError(RUN_NEEDS_CONFIG)
    run = CartRun(arguments.cart, arguments.config, bench=False)
    dashboard = dashboard_options(arguments.dashboard, arguments.dashboard_origin) if arguments.dashboard else None
    return _host_run(run, arguments.duration, arguments.status, dashboard, arguments.summary_json,
                     _stop_budget(arguments), recording_settings(arguments))


def command_bench(arguments: argparse.Namespace) -> int:
    if arguments.scenario:
        return command_scenarios(arguments)
    run = CartRun(arguments.cart, arguments.config, bench=True)
    dashboard = None if arguments.no_dashboard else dashboard_options(arguments.dashboard, arguments.dashboard_origin)
    return _host_run(run, arguments.duration, True, dashboard, arguments.summary_json, _stop_budget(arguments),
                     recording_settings(arguments))


def command_scenarios(arguments: argparse.Namespace) -> int:
    """``ladder bench --scenario FILE...``: run each scenario, print its verdict step by step.

    0 when every expectation of every scenario held, 1 when one did not (or a run failed),
    2 when a scenario file is bad (every file is checked before any runs).
    """
    from ladder.scenario import ScenarioError, load_scenarios
    from ladder.scenario.junit import write_junit

    plot_target = Path(arguments.plot) if arguments.plot else None
    if plot_target is not None:
        try:
            import matplotlib  # noqa: F401 - only whether it is there
        except ImportError:
            raise LadderError("--plot needs matplotlib, which is not installed: pip install 'ladder[plot]' "
                              "(or pip install matplotlib)") from None
    scenarios = []
    bad = False
    for path in arguments.scenario:
        try:
            scenarios.extend(load_scenarios(path, seed=arguments.seed))  # a [table]: one per row
        except ScenarioError as error:
            print(f"ladder: {error}", file=sys.stderr)
            bad = True
    if bad:
        return EXIT_USAGE
    records = _scenario_recordings(arguments, scenarios)
    results = []
    stop = threading.Event()
    with _stop_on_signals(lambda signum: (logger.info("%s received: stopping the scenario", signum.name),
                                          stop.set())):
        for scenario in scenarios:
            if stop.is_set():
                print(f"scenario {scenario.name!r}: not run (interrupted)", flush=True)
                continue
            results.append(_run_one_scenario(scenario, scenarios, plot_target, records, stop))
    if stop.is_set():
        print("interrupted: the runs were stopped before their end; an interrupted run did not pass", flush=True)
    if arguments.junit:
        write_junit(results, arguments.junit)
        print(f"JUnit report: {arguments.junit}", flush=True)
    failed = [result.scenario.name for result in results if not result.passed]
    if len(results) > 1:
        print(f"{len(results) - len(failed)} of {len(results)} scenarios passed"
              + (f"; failed: {', '.join(failed)}" if failed else ""), flush=True)
    return EXIT_FAILURE if failed or stop.is_set() else EXIT_OK


def _run_one_scenario(scenario: Any, scenarios: Sequence[Any], plot_target: Path | None,
                      records: dict[int, Any], stop: threading.Event) -> Any:
    """Run one scenario of ``ladder bench --scenario``, printing its verdict; its result."""
    from ladder.scenario import run_scenario

    plot = None
    if plot_target is not None:
        if len(scenarios) == 1 and plot_target.suffix.lower() == ".png":
            plot = plot_target
        else:
            plot_target.mkdir(parents=True, exist_ok=True)
            plot = plot_target / f"{scenario.stem}.png"
    print(f"scenario {scenario.name!r}: running {scenario.duration_s:g} s (seed {scenario.seed})", flush=True)
    result = run_scenario(scenario, plot=plot, record=records.get(id(scenario)), stop=stop)
    print(result.report(), flush=True)
    if result.plot_path is not None:
        print(f"timeline picture: {result.plot_path}", flush=True)
    if result.recording is not None:
        print(result.recording.describe(), flush=True)
    return result


def _scenario_recordings(arguments: argparse.Namespace, scenarios: Sequence[Any]) -> dict[int, Any]:
    """``--record``'s settings per scenario: FILE.mcap for one scenario, else DIR/<scenario>.mcap."""
    if arguments.record is None:
        return {}
    target = Path(arguments.record)
    if len(scenarios) == 1 and target.suffix.lower() == ".mcap":
        return {id(scenarios[0]): recording_settings(arguments)}
    if target.suffix.lower() == ".mcap":
        raise LadderError(f"--record {arguments.record!r}: {len(scenarios)} scenarios need a folder "
                          "(each is recorded to DIR/<scenario>.mcap)")
    target.mkdir(parents=True, exist_ok=True)
    return {id(scenario): recording_settings(arguments, target / f"{scenario.stem}.mcap") for scenario in scenarios}


def command_sim(arguments: argparse.Namespace) -> int:
    """Run a registered simulator's ``main(argv)``; one that takes ``prog`` is told its name."""
    simulator_main = load_registered(SIMULATOR_GROUP, arguments.kind, f"simulator {arguments.kind!r}")
    rest = list(arguments.arguments)
    if rest[:1] == ["--"]:
        rest = rest[1:]
    try:
        takes_prog = "prog" in inspect.signature(simulator_main).parameters
    except (TypeError, ValueError):  # a callable whose signature cannot be read
        takes_prog = False
    if takes_prog:
        return int(simulator_main(rest, prog=f"ladder sim {arguments.kind}") or 0)
    return int(simulator_main(rest) or 0)


def _check_one_config(cart_class: type, target: str, path: str) -> None:
    run = CartRun(target, path, bench=True)
    if run.bench_table is None:
        check_no_placeholders(run.config, run.source)
        run.check_config(run.config)
        print(f"config {path}: ok")
    else:
        settings = check_bench(run)
        names = ", ".join(f"{s.kind} {s.name}" for s in settings.simulators) or "none"
        print(f"config {path}: ok (bench simulators: {names})")


def command_check(arguments: argparse.Namespace) -> int:
    base_class = load_cart_class(arguments.cart)
    raw = read_config(arguments.config)
    source = arguments.config or "config"
    cart_class = apply_field_overrides(
        apply_loop_overrides(base_class, (raw or {}).get("loops"), source), (raw or {}).get("fields"), source
    )
    print(f"cart {cart_class.__module__}.{cart_class.__qualname__}")
    for loop_class, parameters in discover_loops(cart_class):
        print(
            f"  loop {loop_class.__name__}: every {parameters.interval_ms:g} ms, "
            f"resume={parameters.resume} (retry after {parameters.resume_retry_delay:g} ms), "
            f"overrun={parameters.overrun!r}, timeout_interval={parameters.timeout_interval}, "
            f"realtime={parameters.realtime}, max_restarts={parameters.max_restarts}"
        )
    for field in fields_of(cart_class):
        limits = ""
        if field.minimum is not None or field.maximum is not None:
            limits = f" [{field.minimum}, {field.maximum}]"
        stale = f" (stale after {field.stale_after_ms:g} ms)" if field.stale_after_ms is not None else ""
        print(f"  {field.kind.value} {field.name} = {field.default!r}{limits} {field.unit}".rstrip() + stale)
    if arguments.config is not None:
        paths = [arguments.config]
    else:
        paths = [str(path) for path in packaged_configs(base_class).values()]
    for path in paths:
        _check_one_config(cart_class, arguments.cart, path)
    if not paths:
        # The declarations were checked (loading the cart does that), no config was.
        print(f"no config found for {arguments.cart} (looked for {config_search_path(base_class)}); "
              "pass --config FILE to validate one")
        print("ok: the cart loads; no config checked")
        return EXIT_OK
    print("ok")
    return EXIT_OK


def _seconds(minimum: float, inclusive: bool) -> Any:
    """An argparse type: a number of seconds at least (or above) ``minimum``."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number of seconds, got {text!r}") from None
        if not (value >= minimum if inclusive else value > minimum) or value != value:
            bound = f">= {minimum:g}" if inclusive else f"> {minimum:g}"
            raise argparse.ArgumentTypeError(f"must be {bound} s, got {text!r}")
        return value

    return parse


def _add_stop_options(command: argparse.ArgumentParser) -> None:
    command.add_argument(
        "--stop-grace", type=_seconds(0.0, True), default=DEFAULT_STOP_GRACE_S, metavar="S",
        help="on a stop, wait at most S for running ticks (or init()) before shutdown() "
             f"(default {DEFAULT_STOP_GRACE_S:g})",
    )
    command.add_argument(
        "--shutdown-timeout", type=_seconds(0.0, False), default=DEFAULT_SHUTDOWN_TIMEOUT_S, metavar="S",
        help=f"give shutdown() at most S, then exit 1 (default {DEFAULT_SHUTDOWN_TIMEOUT_S:g})",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ladder", description=__doc__)
    parser.add_argument("--log-level", default="info", choices=["debug", "info", "warning", "error"])
    parser.add_argument(
        "-v", "--verbose", action="store_const", const="debug", dest="log_level",
        help="the same as --log-level debug: also the traceback of an expected init() failure",
    )
    parser.add_argument(
        "--log-format", default="auto", choices=["auto", "journald", "plain"],
        help="auto: journald prefixes when started by systemd, else timestamps",
    )
    parser.add_argument(
        "--switch-interval", type=float, default=0.0005, metavar="S",
        help="Python thread switch interval; short keeps loop wake-ups on time (default 0.0005)",
    )
    commands = parser.add_subparsers(dest="command", required=True)

    run = commands.add_parser("run", help="run a cart against its configured hardware")
    run.add_argument("cart", help="short name, module:Class or path/file.py:Class")
    run.add_argument("--config", metavar="FILE", help="the deployment config (TOML) handed to the cart; required")
    run.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    run.add_argument(
        "--status", action="store_true",
        help="show the loops and fields: a live view on a terminal, else a line every second",
    )
    run.add_argument("--dashboard", metavar="HOST:PORT", help="serve the web dashboard (off by default)")
    run.add_argument("--dashboard-origin", action="append", metavar="URL", help=DASHBOARD_ORIGIN_HELP)
    run.add_argument("--summary-json", metavar="FILE", help="write the run's closing summary as JSON")
    _add_stop_options(run)
    add_record_options(run)
    run.set_defaults(handler=command_run)

    bench = commands.add_parser(
        "bench", help="run a cart against the simulated drives its bench config names, with a live view",
    )
    bench.add_argument(
        "cart", nargs="?", default=DEFAULT_BENCH_CART,
        help=f"short name, module:Class or path/file.py:Class (default {DEFAULT_BENCH_CART})",
    )
    bench.add_argument(
        "--config", metavar="FILE", help="bench config (default: configs/<module>.bench.toml beside the cart's module)",
    )
    bench.add_argument("--duration", type=float, metavar="S", help="stop after S seconds with a summary")
    bench.add_argument("--summary-json", metavar="FILE", help="write the closing summary as JSON")
    bench.add_argument(
        "--dashboard", metavar="HOST:PORT", default="127.0.0.1:8765",
        help="where to serve the web dashboard (default 127.0.0.1:8765)",
    )
    bench.add_argument("--no-dashboard", action="store_true", help="do not serve the dashboard")
    bench.add_argument("--dashboard-origin", action="append", metavar="URL", help=DASHBOARD_ORIGIN_HELP)
    _add_stop_options(bench)
    add_record_options(bench, scenarios=True)
    scenarios = bench.add_argument_group(
        "scenarios", "run scenario files instead (each names its cart and config): exit 0 when every "
                     "expectation held, 1 when one failed, 2 on a bad scenario file")
    scenarios.add_argument("--scenario", nargs="+", metavar="FILE", help="scenario files (*.scenario.toml) to run")
    scenarios.add_argument("--junit", metavar="FILE", help="write a JUnit XML report of the scenario runs")
    scenarios.add_argument("--plot", metavar="DIR|FILE",
                           help="write each run's timeline picture (PNG; needs matplotlib) into DIR, or to FILE.png")
    scenarios.add_argument("--seed", type=int, metavar="N", help="draw randomised steps with seed N (replay a run)")
    bench.set_defaults(handler=command_bench)

    check = commands.add_parser(
        "check", help="load a cart, list its loops and fields, validate its config",
    )
    check.add_argument("cart", help="short name, module:Class or path/file.py:Class")
    check.add_argument(
        "--config", metavar="FILE",
        help="config to validate (default: the cart's configs/<module>.*.toml beside its module)",
    )
    check.set_defaults(handler=command_check)

    sim = commands.add_parser(
        "sim", help="run one simulated drive or battery standalone (for HIL against a controller)",
        description="Runs the simulated peer's own command line; `ladder sim KIND --help` lists its options.",
    )
    sim.add_argument("kind", choices=sorted(registered(SIMULATOR_GROUP)))
    sim.add_argument("arguments", nargs=argparse.REMAINDER, help="the simulator's options")
    sim.set_defaults(handler=command_sim)

    add_plot_command(commands)
    add_replay_command(commands)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    arguments = parser.parse_args(argv)
    configure_logging(arguments.log_level, arguments.log_format)
    if arguments.switch_interval > 0:
        sys.setswitchinterval(arguments.switch_interval)
    if Path.cwd().joinpath("carts").is_dir() and str(Path.cwd()) not in sys.path:
        sys.path.insert(0, str(Path.cwd()))
    try:
        return arguments.handler(arguments)
    except LadderError as error:  # PluginError too: a bad plugin, config or option
        error_line(str(error))
        return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
