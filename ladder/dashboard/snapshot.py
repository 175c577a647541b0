"""What the dashboard reads from a host: the cart's shape once, then cheap samples of its state.

Everything here runs on the dashboard's own thread; it only reads the host and the cart.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Mapping
from typing import Any

from ladder.fields import FieldKind, IOField, fields_of
from ladder.runner import error_message
from ladder.stats import HISTOGRAM_BOUNDS_S, LoopStats
from ladder.toasts import Toast

logger = logging.getLogger("ladder.dashboard")


def plain_value(value: Any) -> Any:
    """``value`` as something JSON (and JavaScript) can carry without surprise."""
    if value is None or isinstance(value, (bool, int, str)):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else str(value)
    return str(value)


def numeric_value(value: Any) -> float | None:
    """``value`` as a Prometheus sample (bools as 0/1), or None when it is not a number."""
    if isinstance(value, bool):
        return 1.0 if value else 0.0
    if isinstance(value, (int, float)):
        return float(value)
    return None


def describe_field(field: IOField[Any]) -> dict[str, Any]:
    """A field's declaration as the page shows it."""
    return {
        "name": field.name,
        "kind": field.kind.value,
        "type": type(field.default).__name__,
        "unit": field.unit,
        "minimum": field.minimum,
        "maximum": field.maximum,
        "description": field.description,
        "writable": field.kind is FieldKind.UPPER_IO,
    }


def describe_toast(toast: Toast) -> dict[str, Any]:
    return {
        "text": toast.text,
        "loop": toast.loop,
        "level": toast.level,
        "time": toast.time,
        "count": toast.count,
    }


def describe_host(host: Any) -> dict[str, Any]:
    """The parts of a host that do not change while it runs: cart name, loops, fields."""
    return {
        "cart": host.cart_class.__name__,
        "loops": [
            {"name": name, "interval_ms": loop.interval_ms} for name, loop in host.stats().items()
        ],
        "fields": [describe_field(field) for field in fields_of(host.cart_class)],
        "histogram_bounds_ms": [bound * 1000.0 for bound in HISTOGRAM_BOUNDS_S],
    }


def sample_loop(loop: LoopStats) -> dict[str, Any]:
    """One loop's live figures, compact: the page receives this several times a second."""
    lateness = loop.lateness
    last_error = loop.last_error
    return {
        "name": loop.name,
        "state": loop.state.value,
        "rate_hz": loop.tick_rate_hz,
        "ticks": loop.ticks,
        "lateness_ms": [lateness.p50_ms, lateness.p99_ms, lateness.max_ms],
        "duration_p99_ms": loop.duration.p99_ms,
        "histogram": lateness.histogram,
        "overruns": loop.overruns,
        "skipped": loop.skipped,
        "restarts": loop.restarts,
        "errors": loop.errors,
        "stalls": loop.stalls,
        "last_error": None if last_error is None else last_error.message,
    }


class DiagnosticsReader:
    """Calls the cart's ``diagnostics()``; a failure is logged once per distinct message."""

    def __init__(self) -> None:
        self.last_failure: str | None = None

    def read(self, cart: Any) -> dict[str, dict[str, Any]]:
        if cart is None:
            return {}
        try:
            devices = cart.diagnostics()
            result = {
                str(device): flatten(values) for device, values in (devices or {}).items()
            }
        except Exception as error:
            message = f"diagnostics() failed: {error_message(error)}"
            if message != self.last_failure:
                logger.warning("cart %s: %s", type(cart).__name__, message, exc_info=error)
            self.last_failure = message
            return {}
        self.last_failure = None
        return result


def flatten(values: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """A device's values with nested mappings spread out as ``outer.inner`` keys."""
    flat: dict[str, Any] = {}
    for key, value in values.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            flat.update(flatten(value, f"{name}."))
        else:
            flat[name] = value
    return flat


def field_values(host: Any, fields: list[IOField[Any]]) -> dict[str, Any]:
    """Current values of the cart's fields (their defaults before the cart exists)."""
    cart = host.cart
    if cart is None:
        return {field.name: field.default for field in fields}
    return {field.name: getattr(cart, field.name) for field in fields}


def sample_host(
    host: Any, fields: list[IOField[Any]], diagnostics: DiagnosticsReader
) -> dict[str, Any]:
    """The live state the page shows, as plain data."""
    devices = diagnostics.read(host.cart)
    return {
        "type": "sample",
        "time": time.time(),
        "running": bool(host.running),
        "loops": [sample_loop(loop) for loop in host.stats().values()],
        "fields": {name: plain_value(value) for name, value in field_values(host, fields).items()},
        "devices": {
            device: {key: plain_value(value) for key, value in values.items()}
            for device, values in devices.items()
        },
        "diagnostics_error": diagnostics.last_failure,
    }
