"""Plain-text views of a running host for terminals and logs."""

from __future__ import annotations

from typing import Any

from ladder.fields import fields_of
from ladder.stats import LoopStats


def loop_table(stats: dict[str, LoopStats]) -> str:
    """One line per loop: rate, lateness percentiles, overruns, restarts, state."""
    header = (
        f"{'loop':<14}{'every':>8}{'rate Hz':>9}{'ticks':>8}{'late p50':>10}{'p99':>8}"
        f"{'max ms':>8}{'op p99':>8}{'overrun':>8}{'skip':>6}{'restart':>8}  state"
    )
    lines = [header]
    for name, loop in stats.items():
        lines.append(
            f"{name[:13]:<14}{loop.interval_ms:>6g}ms{loop.tick_rate_hz:>9.1f}{loop.ticks:>8}"
            f"{loop.lateness.p50_ms:>10.2f}{loop.lateness.p99_ms:>8.2f}{loop.lateness.max_ms:>8.2f}"
            f"{loop.duration.p99_ms:>8.2f}{loop.overruns:>8}{loop.skipped:>6}{loop.restarts:>8}"
            f"  {loop.state.value}"
        )
    return "\n".join(lines)


def format_value(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.3f}"
    return str(value)


def field_lines(cart: Any) -> str:
    """The cart's IO fields as ``kind name = value`` lines."""
    if cart is None:
        return ""
    parts = []
    for field in fields_of(type(cart)):
        unit = f" {field.unit}" if field.unit else ""
        parts.append(f"{field.kind.value:<9}{field.name} = {format_value(getattr(cart, field.name))}{unit}")
    return "\n".join(parts)


def summary(stats: dict[str, LoopStats]) -> str:
    """A closing summary: per loop, ticks, lateness and errors over the whole run."""
    lines = []
    for name, loop in stats.items():
        lines.append(
            f"{name}: {loop.ticks} ticks every {loop.interval_ms:g} ms, lateness p50 "
            f"{loop.lateness.p50_ms:.3f} p99 {loop.lateness.p99_ms:.3f} max {loop.lateness.max_ms:.3f} ms, "
            f"overruns {loop.overruns}, skipped {loop.skipped}, restarts {loop.restarts}, "
            f"errors {loop.errors}, state {loop.state.value}"
        )
    return "\n".join(lines)
