"""The link to one Modbus device (TCP or RTU) and the background thread that talks over it.

Why a background thread: one exchange with a drive is several Modbus transactions (write the
commands, read the feedback). Over TCP on loopback that is ~0.2 ms each, but over RTU at 115200
baud it is ~2.7 ms each, and a silent device costs a whole timeout. Done inside ``read()`` /
``write()`` that would eat most of a 20 ms tick, and a dead server would stall the loop for
the timeout on every tick. So each ``write()`` only hands the latest commands over and wakes
the worker, which runs one exchange and publishes the results; ``read()`` picks up the latest
published results. The tick never waits on the bus; the worker is paced by the host's ticks
(one exchange per wake, none while nobody ticks) and reconnects with backoff on its own.

Trouble is logged by episode (:class:`drivers.base.FaultEpisode`), never per failed request: an
outage is one WARNING when the first request fails and one INFO with the counts when the device
answers again; exception responses repeated on every exchange are one episode too. pymodbus
logs each failed request of ours at ERROR as well; while the driver makes a request, those
records are demoted to DEBUG (the driver reports the same failure, typed and counted).
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

from pymodbus.client import ModbusSerialClient, ModbusTcpClient
from pymodbus.exceptions import ModbusException, ModbusIOException
from pymodbus.framer import FramerType

from drivers.base import FaultEpisode
from drivers.config import ConfigError, Range, setting
from drivers.modbus.registers import (
    EXCEPTION_MEANINGS,
    ExceptionCode,
    ModbusError,
    ModbusExceptionError,
    ModbusLinkError,
    ModbusNoAnswerError,
    ReadSpan,
    RegisterSpec,
)

logger = logging.getLogger("ladder.drivers.modbus")

#: pymodbus's retries per transaction: none, the next exchange is the retry.
RETRIES = 0

#: Exception codes by which a gateway says no device answered at the unit asked for.
NO_ANSWER_CODES = (ExceptionCode.GATEWAY_PATH_UNAVAILABLE, ExceptionCode.GATEWAY_TARGET_FAILED_TO_RESPOND)

_requests = threading.local()  # .active: this thread is inside a request of ours


class _ReportedByTheDriver(logging.Filter):
    """Demotes to DEBUG what pymodbus logs while this thread makes a request of the driver's."""

    def filter(self, record: logging.LogRecord) -> bool:
        if getattr(_requests, "active", False) and record.levelno > logging.DEBUG:
            record.levelno, record.levelname = logging.DEBUG, "DEBUG"
        return True


_PYMODBUS_LOGGER = logging.getLogger("pymodbus.logging")
if not any(isinstance(existing, _ReportedByTheDriver) for existing in _PYMODBUS_LOGGER.filters):
    _PYMODBUS_LOGGER.addFilter(_ReportedByTheDriver())


@contextlib.contextmanager
def _driver_request() -> Iterator[None]:
    previous = getattr(_requests, "active", False)
    _requests.active = True
    try:
        yield
    finally:
        _requests.active = previous


@dataclass(frozen=True)
class ModbusLinkSettings:
    """How to reach a Modbus device.

    ``transport`` "tcp" uses ``host``/``port``; "rtu" uses ``serial_port``/``baudrate``.
    ``timeout_s`` bounds each transaction (no retries: the next exchange is the retry). It may
    exceed the loop interval because no tick waits on it (the exchange runs in the background);
    keep it under the drive's ``stale_after_s``, or one lost answer reads as an outage.
    """

    RANGES: ClassVar[dict[str, Range]] = {
        "port": Range(1, 0xFFFF), "baudrate": Range(0, minimum_exclusive=True), "device_id": Range(0, 247),
        "timeout_s": Range(0, minimum_exclusive=True), "reconnect_min_s": Range(0, minimum_exclusive=True),
        "reconnect_max_s": Range(0, minimum_exclusive=True),
    }

    transport: Literal["tcp", "rtu"] = setting("tcp", doc="`tcp`: Modbus TCP to `host`:`port`; `rtu`: Modbus RTU on `serial_port` at `baudrate`")
    host: str = setting("127.0.0.1", doc="the TCP server's (or gateway's) address; `tcp` only")
    port: int = setting(502, doc="the TCP port; `tcp` only")
    serial_port: str = setting("", doc="the serial device, e.g. `/dev/ttyUSB0`; required with `rtu`")
    baudrate: int = setting(115200, unit="bit/s", doc="the RTU line speed (8 data bits, no parity, 1 stop bit); `rtu` only")
    device_id: int = setting(1, doc="the unit id the requests are addressed to; 0 (the broadcast address) over TCP only")
    timeout_s: float = setting(0.1, unit="s", doc="how long a connect or a request waits for its answer; no retries (the next exchange is the retry); keep it under the device's `stale_after_s`")
    reconnect_min_s: float = setting(0.05, unit="s", doc="after a failed connect the next try waits this long, doubling after each failure up to `reconnect_max_s`; at most `reconnect_max_s`")
    reconnect_max_s: float = setting(2.0, unit="s", doc="the longest wait between connect tries")

    def validate(self) -> None:
        if self.transport == "rtu" and not self.serial_port:
            raise ValueError("serial_port: required when transport is 'rtu'")
        if self.transport == "rtu" and self.device_id == 0:
            raise ValueError("device_id: 0 is the serial line's broadcast address, which no station answers")
        if self.reconnect_min_s > self.reconnect_max_s:
            raise ValueError(
                f"reconnect_min_s: must be at most reconnect_max_s, got "
                f"{self.reconnect_min_s} and {self.reconnect_max_s}"
            )

    def describe(self) -> str:
        """Where the device is, for messages."""
        return f"{self.endpoint()}/{self.device_id}"

    def endpoint(self) -> str:
        """The TCP server or serial port, without the unit id."""
        if self.transport == "tcp":
            return f"tcp://{self.host}:{self.port}"
        return f"rtu:{self.serial_port}@{self.baudrate}"


class ModbusLink:
    """A Modbus client for one device whose calls raise this driver's typed errors.

    Thread safe: one transaction at a time.
    """

    def __init__(self, device: str, settings: ModbusLinkSettings) -> None:
        self.device = device
        self.settings = settings
        self._lock = threading.Lock()
        self._client: ModbusTcpClient | ModbusSerialClient | None = None

    def _make_client(self) -> ModbusTcpClient | ModbusSerialClient:
        settings = self.settings
        if settings.transport == "tcp":
            return ModbusTcpClient(
                settings.host, port=settings.port, timeout=settings.timeout_s, retries=RETRIES
            )
        return ModbusSerialClient(
            settings.serial_port,
            framer=FramerType.RTU,
            baudrate=settings.baudrate,
            timeout=settings.timeout_s,
            retries=RETRIES,
        )

    @property
    def connected(self) -> bool:
        """True while a client is open (it may still fail on the next request)."""
        return self._client is not None

    def connect(self) -> None:
        """Open the connection; raises :class:`ModbusLinkError` when it cannot."""
        with self._lock:
            self._close_locked()
            client = self._make_client()
            try:
                with _driver_request():
                    ok = client.connect()
            except (ModbusException, OSError) as error:
                client.close()
                raise ModbusLinkError(
                    f"{self.device}: cannot connect to {self.settings.describe()}: {error}"
                ) from error
            if not ok:
                client.close()
                raise ModbusLinkError(
                    f"{self.device}: cannot connect to {self.settings.describe()}"
                )
            self._client = client

    def close(self) -> None:
        """Close the connection; idempotent."""
        with self._lock:
            self._close_locked()

    def _close_locked(self) -> None:
        if self._client is not None:
            try:
                self._client.close()
            except Exception:  # closing a broken client must not raise
                logger.debug("%s: error closing client", self.device, exc_info=True)
            self._client = None

    def _call(self, what: str, register: str, address: int, function: Callable[..., Any]) -> Any:
        with self._lock:
            if self._client is None:
                raise ModbusLinkError(f"{self.device}: not connected")
            try:
                with _driver_request():
                    response = function(self._client)
            except ModbusIOException as error:
                self._close_locked()
                if "No response" in str(error):  # pymodbus's words for a request that timed out
                    tries = RETRIES + 1
                    raise self._no_answer(
                        f"{what} of {register!r} at {address}: timeout {self.settings.timeout_s:g} s, "
                        f"{tries} {'try' if tries == 1 else 'tries'}"
                    ) from error
                raise ModbusLinkError(
                    f"{self.device}: {what} of {register!r} at {address} failed: {error}"
                ) from error
            except (ModbusException, OSError, ValueError) as error:
                self._close_locked()
                raise ModbusLinkError(
                    f"{self.device}: {what} of {register!r} at {address} failed: {error}"
                ) from error
        if response.isError():
            code = getattr(response, "exception_code", None)
            if code is None:
                raise ModbusLinkError(f"{self.device}: {what} of {register!r}: {response}")
            if code in NO_ANSWER_CODES:
                raise self._no_answer(
                    f"{what} of {register!r} at {address}: the gateway answered exception "
                    f"{code:#04x}, {EXCEPTION_MEANINGS[code]}",
                    code,
                )
            raise ModbusExceptionError(self.device, register, address, code, what)
        return response

    def _no_answer(self, detail: str, code: int | None = None) -> ModbusNoAnswerError:
        unit, endpoint = self.settings.device_id, self.settings.endpoint()
        return ModbusNoAnswerError(
            f"{self.device}: no device answered at unit {unit} on {endpoint} ({detail})",
            unit, endpoint, code,
        )

    def read_span(self, span: ReadSpan) -> list[int]:
        """Read the registers of ``span``; names its members in errors."""
        register = "+".join(span.names)
        device_id = self.settings.device_id
        if span.table == "holding":
            response = self._call(
                "read", register, span.address,
                lambda client: client.read_holding_registers(
                    span.address, count=span.count, device_id=device_id
                ),
            )
        else:
            response = self._call(
                "read", register, span.address,
                lambda client: client.read_input_registers(
                    span.address, count=span.count, device_id=device_id
                ),
            )
        words = list(response.registers)
        if len(words) != span.count:
            raise ModbusLinkError(
                f"{self.device}: read of {register!r} returned {len(words)} words, "
                f"expected {span.count}"
            )
        return words

    def read(self, name: str, spec: RegisterSpec) -> float:
        """Read one register and return its engineering value."""
        span = ReadSpan(spec.table, spec.address, spec.count, (name,))
        return spec.decode(self.read_span(span))

    def write_words(self, name: str, address: int, words: list[int]) -> None:
        """Write holding registers starting at ``address`` (FC 6 for one word, FC 16 otherwise)."""
        device_id = self.settings.device_id
        if len(words) == 1:
            self._call(
                "write", name, address,
                lambda client: client.write_register(address, words[0], device_id=device_id),
            )
        else:
            self._call(
                "write", name, address,
                lambda client: client.write_registers(address, words, device_id=device_id),
            )


class ExchangeWorker:
    """Runs ``exchange()`` on a background thread each time it is woken, reconnecting with backoff.

    ``exchange`` raises :class:`ModbusLinkError` when the link failed (the worker reconnects)
    and :class:`ModbusExceptionError` when the device refused a request (the link stays up).
    Every failure is counted and kept as ``last_error``; none ends the thread. Failures are
    logged by episode: ``link_trouble`` (link down or no answer, from the first failure until
    the device answers again), ``refusals`` (exception responses, until an exchange is answered
    in full) and ``internal_trouble`` (a bug in the exchange, logged with its traceback once).
    """

    def __init__(
        self,
        link: ModbusLink,
        exchange: Callable[[], None],
        on_link_down: Callable[[], None],
        on_reconnected: Callable[[], None] | None = None,
    ) -> None:
        self.link = link
        self._exchange = exchange
        self._on_link_down = on_link_down
        self._on_reconnected = on_reconnected
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self.exchanges = 0
        self.errors = 0
        self.link_errors = 0
        self.device_errors = 0
        self.internal_errors = 0
        self.reconnects = 0
        self.last_error: Exception | None = None
        self.last_error_time: float | None = None  # time.monotonic() of last_error
        self.last_exchange_s = 0.0
        self.max_exchange_s = 0.0
        self._backoff_s = link.settings.reconnect_min_s
        self._busy = threading.Event()
        self.link_trouble = FaultEpisode(logger, link.device, "link down")
        self.refusals = FaultEpisode(logger, link.device, "requests refused")
        self.internal_trouble = FaultEpisode(logger, link.device, "exchange failing")

    def start(self) -> None:
        """Start the thread (the link should already be connected, but need not be)."""
        if self._thread is not None:
            return
        self._stop.clear()
        self._thread = threading.Thread(
            target=self._run, name=f"modbus-{self.link.device}", daemon=True
        )
        self._thread.start()

    def wake(self) -> None:
        """Ask for one exchange (coalesced: waking a busy worker asks for one more)."""
        self._wake.set()

    @property
    def busy(self) -> bool:
        """True while an exchange or reconnect attempt is running."""
        return self._busy.is_set()

    def stop(self, timeout_s: float = 1.0) -> bool:
        """Stop the thread; True when it ended within ``timeout_s``."""
        self._stop.set()
        self._wake.set()
        thread, self._thread = self._thread, None
        if thread is None:
            return True
        thread.join(timeout_s)
        return not thread.is_alive()

    def _record(self, error: Exception, kind: Literal["link", "device", "internal"]) -> None:
        with self._lock:
            self.errors += 1
            if kind == "link":
                self.link_errors += 1
            elif kind == "device":
                self.device_errors += 1
            else:
                self.internal_errors += 1
            self.last_error = error
            self.last_error_time = time.monotonic()

    def _run(self) -> None:
        while not self._stop.is_set():
            self._wake.wait()
            self._wake.clear()
            if self._stop.is_set():
                break
            self._busy.set()
            try:
                if not self.link.connected:
                    if not self._reconnect():
                        continue
                started = time.monotonic()
                try:
                    self._exchange()
                except ModbusLinkError as error:
                    self._record(error, "link")
                    kind = "no answer" if isinstance(error, ModbusNoAnswerError) else "link error"
                    self.link_trouble.occurred(self._reason(error), kind)
                    self.link.close()
                    self._on_link_down()
                    continue
                except ModbusExceptionError as error:
                    self._record(error, "device")
                    self._answered()
                    self.refusals.occurred(self._reason(error), f"{error.register} {error.code:#04x}")
                except Exception as error:  # a bug in decoding must not end the thread
                    wrapped = ModbusError(f"{self.link.device}: exchange failed: {error!r}")
                    wrapped.__cause__ = error
                    self._record(wrapped, "internal")
                    self._answered()
                    if self.internal_trouble.occurred(repr(error), type(error).__name__):
                        logger.error("%s: exchange failed", self.link.device, exc_info=error)
                else:
                    self._answered()
                    self.refusals.ended("ended (every request answered)")
                    self.internal_trouble.ended()
                duration = time.monotonic() - started
                with self._lock:
                    self.exchanges += 1
                    self.last_exchange_s = duration
                    self.max_exchange_s = max(self.max_exchange_s, duration)
            finally:
                self._busy.clear()

    def _reason(self, error: Exception) -> str:
        """The error's text without the device's name in front (the episode's record names it)."""
        return str(error).removeprefix(f"{self.link.device}: ")

    def _answered(self) -> None:
        self.link_trouble.ended("ended (the device answers again)")

    def _reconnect(self) -> bool:
        try:
            self.link.connect()
        except ModbusLinkError as error:
            self._record(error, "link")
            self.link_trouble.occurred(self._reason(error), "connect failed")
            # Back off on the stop event so stop() is never delayed by the backoff.
            self._stop.wait(self._backoff_s)
            self._backoff_s = min(self._backoff_s * 2, self.link.settings.reconnect_max_s)
            return False
        self._backoff_s = self.link.settings.reconnect_min_s
        with self._lock:
            self.reconnects += 1
        # Not the end of the episode: a serial port or a gateway opens with no device behind it.
        logger.debug("%s: reconnected to %s", self.link.device, self.link.settings.describe())
        if self._on_reconnected is not None:
            self._on_reconnected()
        return True

    def snapshot(self) -> dict[str, Any]:
        """Counters for diagnostics()."""
        with self._lock:
            return {
                "exchanges": self.exchanges,
                "errors": self.errors,
                "link_errors": self.link_errors,
                "device_errors": self.device_errors,
                "internal_errors": self.internal_errors,
                "reconnects": self.reconnects,
                "last_error": None if self.last_error is None else str(self.last_error),
                "last_error_age_s": (
                    None if self.last_error_time is None
                    else round(time.monotonic() - self.last_error_time, 1)
                ),
                "last_exchange_ms": round(self.last_exchange_s * 1000, 3),
                "max_exchange_ms": round(self.max_exchange_s * 1000, 3),
            }


def check_unit_ids(links: Mapping[str, ModbusLinkSettings], source: str) -> None:
    """Refuse two devices on one Modbus line or server with one unit id (the answers of one would
    pass for the other's): a ConfigError naming the tables. ``links``: table name -> its link."""
    taken: dict[tuple[str, int], str] = {}
    for table, link in links.items():
        endpoint = link.serial_port if link.transport == "rtu" else link.endpoint()
        key = (endpoint, link.device_id)
        if key in taken:
            raise ConfigError(f"{source}: {table}.link", "device_id",
                              f"{link.device_id} is [{taken[key]}]'s too, on {link.endpoint()}: the devices of one "
                              "Modbus line or server need unit ids of their own")
        taken[key] = table
