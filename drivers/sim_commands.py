"""What the simulators' command lines share: arguments checked as the bench checks its settings,
and the loop that takes one fault-injection command a line and answers it.

A bad argument is exit 2 with one line (argparse's usage error) and nothing starts; a bad command
on standard input is an ``error ...`` line and the simulator goes on taking commands.
"""

from __future__ import annotations

import argparse
import logging
import math
from collections.abc import Callable, Iterable
from typing import NoReturn, TextIO

logger = logging.getLogger("ladder.drivers.sim")


class ArgumentParser(argparse.ArgumentParser):
    """argparse's parser, whose usage errors are one line (``PROG: error: ...``) and exit 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message}\n")


def number_in(low: float, high: float, *, integer: bool = False, above_low: bool = False,
              what: str = "a number") -> Callable[[str], float]:
    """An argparse type: a finite number from ``low`` to ``high`` (above ``low`` when ``above_low``)."""

    def parse(text: str) -> float:
        try:
            value: float = int(text, 0) if integer else float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if not math.isfinite(value) or value > high or value < low or (above_low and value == low):
            bound = f"above {low:g}" if above_low else f"at least {low:g}"
            raise argparse.ArgumentTypeError(f"expected {what} {bound} and at most {high:g}, got {text!r}")
        return value

    return parse


def command_number(text: str, low: float, high: float, what: str, integer: bool = False) -> float:
    """One number of a stdin command, checked; ValueError naming it otherwise."""
    try:
        return number_in(low, high, integer=integer, what=what)(text)
    except argparse.ArgumentTypeError as error:
        raise ValueError(f"{what}: {error}") from None


def serve_commands(lines: Iterable[str], apply: Callable[[str], str], out: TextIO) -> None:
    """Answer each command line with what ``apply`` returns; a command that raises is an
    ``error ...`` line, never the end of the command interface."""
    for line in lines:
        line = line.strip()
        if not line:
            continue
        try:
            answer = apply(line)
        except Exception as error:  # noqa: BLE001 - one bad command must not end the interface
            logger.debug("command %r failed", line, exc_info=error)
            answer = f"error {type(error).__name__} in {line!r}: {error}"
        if answer:
            print(answer, file=out, flush=True)


__all__ = ["ArgumentParser", "command_number", "number_in", "serve_commands"]
