"""What the dashboard reads from a host: the cart's shape once, then cheap samples of its state.

Everything here runs on the dashboard's own thread; it only reads the host and the cart.

**Plots.** The page plots every ``float`` upper_io and lower_io field, one plot per unit (a field
without a unit gets a plot of its own). Integer, bool and string fields and monitors (counters,
reasons) are shown as values only. A cart that wants another choice names the fields to plot,
in order, in a class attribute ``dashboard_plots = ("speed_cmd", "speed", "errors")``; those
must be int or float fields. :class:`History` keeps the plotted fields' last minutes so a page
opens with its plots already drawn.

**Device diagnostics.** A cart's ``diagnostics()`` maps device name -> values. The page shows
each device as a card: its ``state`` as a badge, a few values that matter, and the rest folded
behind a "details" toggle. Values may be:

- a plain ``str``, ``int``, ``float``, ``bool`` or ``None``, or a list of them (shown one per line);
- a nested mapping, spread out as ``outer.inner`` keys;
- a *described value* ``{"value": 0x0637, "text": "operation enabled (remote, target reached)"}``:
  the page shows the text, and the raw value on hover and on a click. ``{"value": 31.5, "unit":
  "°C"}`` gives a number its unit (``text`` and ``unit`` may come together). /metrics exports
  the raw ``value`` when it is a number; a described ``state`` is labelled with its ``text``.
- A number whose key ends in a unit suffix is shown with that unit (``feedback_age_ms`` in ms,
  see ``UNIT_SUFFIXES``), as are the battery names ``voltage``, ``current``, ``temperature`` and
  ``state_of_charge`` (``UNIT_NAMES``).

Which values matter: a device's ``"summary"`` (a list of its keys, flattened names such as
``"bus.receiving"``) names them, in order. Without one, the page shows those of
``DEFAULT_SUMMARY_KEYS`` the device has and that are not empty (None, "" or []); a device with
none of them but ``state`` shows its first ``FALLBACK_SUMMARY_LENGTH`` keys. The key ``summary``
is reserved for this.
"""

from __future__ import annotations

import logging
import math
import time
from collections import deque
from collections.abc import Mapping
from typing import Any

from ladder.fields import FieldKind, IOField, fields_of
from ladder.runner import error_message
from ladder.stats import HISTOGRAM_BOUNDS_S, LoopStats
from ladder.toasts import Toast

logger = logging.getLogger("ladder.dashboard")

#: The key of a device's diagnostics that lists the keys shown first.
SUMMARY_KEY = "summary"
#: Keys shown first, when present and not empty, for a device that gives no ``summary``.
DEFAULT_SUMMARY_KEYS = (
    "state", "fault", "offline_reason", "last_error", "error", "online", "cia402_state",
    "nmt_state", "recent_emcy", "state_of_charge", "voltage", "current", "temperature",
)
#: Without a summary and with none of the default keys but ``state``, the first this many keys.
FALLBACK_SUMMARY_LENGTH = 4
#: A numeric diagnostic whose key ends in one of these is shown with the unit (longest first).
UNIT_SUFFIXES = (
    ("_rad_s", "rad/s"), ("_m_s", "m/s"), ("_percent", "%"), ("_rpm", "rpm"), ("_pct", "%"),
    ("_ms", "ms"), ("_hz", "Hz"), ("_s", "s"), ("_v", "V"), ("_a", "A"), ("_w", "W"),
    ("_c", "°C"),
)
#: Units of the measurements a battery's diagnostics carry under these names.
UNIT_NAMES = {"voltage": "V", "current": "A", "temperature": "°C", "state_of_charge": "%"}
#: Longest list of a diagnostic the page receives; the rest is counted.
MAX_LIST_ITEMS = 20
_DESCRIBED_KEYS = frozenset({"value", "text", "unit"})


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


def is_described(value: Any) -> bool:
    """Whether a diagnostic is a described value: ``{"value": ..., "text": ...}`` and/or ``"unit"``."""
    return (
        isinstance(value, Mapping)
        and "value" in value
        and ("text" in value or "unit" in value)
        and all(key in _DESCRIBED_KEYS for key in value)
    )


def raw_reading(value: Any) -> Any:
    """A diagnostic's raw value: the ``value`` of a described value, else itself."""
    return value["value"] if is_described(value) else value


def reading_text(value: Any) -> str:
    """A diagnostic as a label: the ``text`` of a described value, else its raw value as text."""
    if is_described(value) and value.get("text") is not None:
        return str(value["text"])
    return str(raw_reading(value))


def device_value(key: str, value: Any) -> Any:
    """One diagnostic as the page receives it: plain data, numbers with a known unit described."""
    if is_described(value):
        described = {"value": plain_value(value["value"])}
        for part in ("text", "unit"):
            if value.get(part) is not None:
                described[part] = str(value[part])
        return described
    if isinstance(value, (list, tuple)):
        items = [plain_value(item) for item in value[:MAX_LIST_ITEMS]]
        if len(value) > MAX_LIST_ITEMS:
            items.append(f"... {len(value) - MAX_LIST_ITEMS} more")
        return items
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        unit = unit_of(key)
        if unit:
            return {"value": plain_value(value), "unit": unit}
    return plain_value(value)


def unit_of(key: str) -> str:
    """The unit a diagnostic's key names (``UNIT_NAMES``, ``UNIT_SUFFIXES``), or ""."""
    name = key.rsplit(".", 1)[-1].lower()
    if name in UNIT_NAMES:
        return UNIT_NAMES[name]
    for suffix, unit in UNIT_SUFFIXES:
        if name.endswith(suffix) and len(name) > len(suffix):
            return unit
    return ""


def summary_keys(values: Mapping[str, Any]) -> list[str]:
    """The keys of one device (flattened) that the page shows first, in order."""
    given = values.get(SUMMARY_KEY)
    if isinstance(given, (list, tuple)):
        return [str(key) for key in given if str(key) in values and str(key) != SUMMARY_KEY]
    known = [
        key for key in DEFAULT_SUMMARY_KEYS
        if key in values and raw_reading(values[key]) not in (None, "", [], ())
    ]
    if any(key != "state" for key in known):
        return known
    others = [key for key in values if key not in (SUMMARY_KEY, "state")]
    return known + others[:FALLBACK_SUMMARY_LENGTH]


def describe_device(values: Mapping[str, Any]) -> dict[str, Any]:
    """One device's flattened diagnostics as the page receives them, with its ``summary``."""
    described = {
        key: device_value(key, value) for key, value in values.items() if key != SUMMARY_KEY
    }
    described[SUMMARY_KEY] = summary_keys(values)
    return described


def plotted_fields(cart_class: type) -> list[IOField[Any]]:
    """The fields the page plots: ``cart_class.dashboard_plots``, else its float IO fields.

    Raises ``ValueError`` naming the cart and the entry when ``dashboard_plots`` names something
    that is not an int or float field.
    """
    fields = fields_of(cart_class)
    chosen = getattr(cart_class, "dashboard_plots", None)
    if chosen is None:
        return [
            field for field in fields
            if type(field.default) is float and field.kind in (FieldKind.UPPER_IO, FieldKind.LOWER_IO)
        ]
    if isinstance(chosen, str):
        chosen = (chosen,)
    by_name = {field.name: field for field in fields}
    plotted = []
    for name in chosen:
        field = by_name.get(name) if isinstance(name, str) else None
        if field is None:
            raise ValueError(f"cart {cart_class.__name__}: dashboard_plots names {name!r}, which is not a field")
        if type(field.default) not in (int, float):
            raise ValueError(
                f"cart {cart_class.__name__}: dashboard_plots names {name!r}, a "
                f"{type(field.default).__name__} field; only int and float fields can be plotted"
            )
        plotted.append(field)
    return plotted


class History:
    """The plotted fields' values over the last ``seconds``, in memory bounded by ``capacity`` points.

    The dashboard records into it whether or not a page is open; a page receives it on opening.
    Used from the dashboard's thread only.
    """

    def __init__(self, names: list[str], seconds: float, capacity: int) -> None:
        self.names = list(names)
        self.seconds = seconds
        self._points: deque[list[float | None]] = deque(maxlen=max(1, capacity))

    def __len__(self) -> int:
        return len(self._points)

    def record(self, time_s: float, values: Mapping[str, Any]) -> None:
        """Add one point: ``values`` by field name (a missing or non-numeric value is a gap)."""
        if not self.names:
            return
        point: list[float | None] = [round(time_s, 3)]
        for name in self.names:
            number = numeric_value(values.get(name))
            point.append(float(f"{number:.6g}") if number is not None and math.isfinite(number) else None)
        self._points.append(point)
        oldest = time_s - self.seconds
        while self._points and self._points[0][0] < oldest:  # type: ignore[operator]
            self._points.popleft()

    def message(self) -> dict[str, Any]:
        """As the page receives it: field names, then ``[time, value per field]`` points."""
        return {"seconds": self.seconds, "fields": self.names, "points": list(self._points)}


def describe_field(field: IOField[Any], plotted: bool = False) -> dict[str, Any]:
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
        "plotted": plotted,
        "stale_after_ms": field.stale_after_ms,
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
    plotted = {field.name for field in plotted_fields(host.cart_class)}
    return {
        "cart": host.cart_class.__name__,
        "loops": [
            {"name": name, "interval_ms": loop.interval_ms} for name, loop in host.stats().items()
        ],
        "fields": [describe_field(field, field.name in plotted) for field in fields_of(host.cart_class)],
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
    """A device's values with nested mappings spread out as ``outer.inner`` keys.

    A described value (``{"value": ..., "text": ...}``) stays whole.
    """
    flat: dict[str, Any] = {}
    for key, value in values.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping) and not is_described(value):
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


def sample_freshness(host: Any) -> dict[str, dict[str, Any]]:
    """Each field with ``stale_after_ms``: whether it is stale, and the last value written to it
    (null before the first write), which a stale field no longer reads."""
    return {
        name: {"stale": state.stale, "last_written": plain_value(state.last_value) if state.written else None}
        for name, state in host.freshness().items()
    }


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
        "freshness": sample_freshness(host),
        "devices": {device: describe_device(values) for device, values in devices.items()},
        "diagnostics_error": diagnostics.last_failure,
    }
