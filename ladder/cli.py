"""The ``ladder`` command: run, bench and check cart plugins."""

from __future__ import annotations

import argparse
import logging
import os
import sys
import tomllib
from pathlib import Path
from typing import Any, Sequence

from ladder import console
from ladder.cart import discover_loops
from ladder.errors import CartInitError, LadderError
from ladder.fields import fields_of
from ladder.host import CartHost
from ladder.plugins import PluginError, load_cart_class
from ladder.stats import LoopState

logger = logging.getLogger("ladder.cli")

EXAMPLE_CART = "carts.example:ExampleCart"

EXIT_OK = 0
EXIT_FAILURE = 1
EXIT_USAGE = 2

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


def configure_logging(level: str, log_format: str) -> None:
    handler = logging.StreamHandler(sys.stderr)
    if log_format == "auto":
        log_format = "journald" if os.environ.get("JOURNAL_STREAM") else "plain"
    if log_format == "journald":
        handler.setFormatter(JournaldFormatter())
    else:
        handler.setFormatter(
            logging.Formatter("%(asctime)s %(levelname)-7s %(name)s: %(message)s")
        )
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level.upper())


def read_config(path: str | None) -> dict[str, Any] | None:
    if path is None:
        return None
    try:
        with open(path, "rb") as file:
            return tomllib.load(file)
    except FileNotFoundError:
        raise LadderError(f"config {path!r}: no such file") from None
    except tomllib.TOMLDecodeError as error:
        raise LadderError(f"config {path!r}: not valid TOML: {error}") from None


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


def _host_run(
    target: str,
    config: dict[str, Any] | None,
    duration: float | None,
    live: bool,
    interactive: bool,
    dashboard: tuple[str, int] | None = None,
) -> int:
    cart_class = load_cart_class(target)
    host = CartHost(cart_class, config)
    toasts: list[str] = []
    host.toasts.subscribe(lambda toast: toasts.append(toast.describe()))
    server = None
    if dashboard is not None:
        from ladder.dashboard import start_dashboard

        server = start_dashboard(host, dashboard)
        print(f"dashboard: {server.url} (token for writes: {server.token})", flush=True)

    def show() -> None:
        view = [
            f"cart {cart_class.__name__} ({target})",
            console.loop_table(host.stats()),
            console.field_lines(host.cart),
        ]
        if toasts:
            view.append("toasts:\n  " + "\n  ".join(toasts[-5:]))
        text = "\n".join(part for part in view if part)
        if interactive:
            sys.stdout.write("\x1b[H\x1b[2J" + text + "\n")
        else:
            sys.stdout.write(text + "\n\n")
        sys.stdout.flush()

    try:
        host.run(duration, on_second=show if live else None)
    except CartInitError as error:
        logger.error("%s", error)
        return EXIT_FAILURE
    finally:
        if server is not None:
            server.stop()
    stats = host.stats()
    print(console.summary(stats), flush=True)
    if stats and all(loop.state is LoopState.ENDED for loop in stats.values()):
        return EXIT_FAILURE
    return EXIT_OK


def command_run(arguments: argparse.Namespace) -> int:
    config = read_config(arguments.config)
    dashboard = parse_address(arguments.dashboard) if arguments.dashboard else None
    return _host_run(arguments.cart, config, arguments.duration, arguments.status, False, dashboard)


def command_bench(arguments: argparse.Namespace) -> int:
    config = read_config(arguments.config)
    interactive = sys.stdout.isatty()
    dashboard = None if arguments.no_dashboard else parse_address(arguments.dashboard)
    return _host_run(arguments.cart, config, arguments.duration, True, interactive, dashboard)


def command_check(arguments: argparse.Namespace) -> int:
    cart_class = load_cart_class(arguments.cart)
    read_config(arguments.config)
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
        print(f"  {field.kind.value} {field.name} = {field.default!r}{limits} {field.unit}".rstrip())
    print("ok")
    return EXIT_OK


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ladder", description=__doc__)
    parser.add_argument("--log-level", default="info", choices=["debug", "info", "warning", "error"])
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
    run.add_argument("cart", help="module:Class or path/file.py:Class")
    run.add_argument("--config", help="TOML file handed to the cart as its config")
    run.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    run.add_argument("--status", action="store_true", help="print the loops' status every second")
    run.add_argument("--dashboard", metavar="HOST:PORT", help="serve the web dashboard (off by default)")
    run.set_defaults(handler=command_run)

    bench = commands.add_parser("bench", help="run a cart with a live status view")
    bench.add_argument("cart", nargs="?", default=EXAMPLE_CART)
    bench.add_argument("--config")
    bench.add_argument("--duration", type=float, metavar="S")
    bench.add_argument(
        "--dashboard", metavar="HOST:PORT", default="127.0.0.1:8765",
        help="where to serve the web dashboard (default 127.0.0.1:8765)",
    )
    bench.add_argument("--no-dashboard", action="store_true", help="do not serve the dashboard")
    bench.set_defaults(handler=command_bench)

    check = commands.add_parser("check", help="load a cart and list its loops and fields")
    check.add_argument("cart")
    check.add_argument("--config")
    check.set_defaults(handler=command_check)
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
    except PluginError as error:
        print(f"ladder: {error}", file=sys.stderr)
        return EXIT_USAGE
    except LadderError as error:
        print(f"ladder: {error}", file=sys.stderr)
        return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
