"""Hosts: build a cart, run ``init()``, run its loops, stop them, run ``shutdown()`` once.

:class:`CartHost` runs each loop on its own thread against the monotonic clock.
``ladder.testing.SteppedHost`` runs the same loops on a fake clock with no threads.

Stopping is bounded in time (README "Stopping"): :meth:`CartHost.stop` waits at most
``stop_grace_s`` for running ticks, then calls ``shutdown()`` whatever a stuck loop is doing, and
gives ``shutdown()`` at most ``shutdown_timeout_s``. A stop asked for while ``init()`` still runs
(``init()`` runs on a thread of its own) gives ``init()`` the same grace, then calls ``shutdown()``
for what it opened. Python cannot end a thread: a stuck tick, ``init()`` or ``shutdown()`` is
left running on its daemon thread, logged with where it is stuck, and listed in
``abandoned_threads``; ``stop_faults`` says what went wrong.
"""

from __future__ import annotations

import copy
import ctypes
import ctypes.util
import logging
import signal
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Callable

from ladder.cart import build_cart, discover_loops
from ladder.errors import (
    CartInitError, FieldValueError, HostStateError, StoppedDuringInitError, is_expected_failure,
)
from ladder.fields import FieldKind, IOField, fields_of
from ladder.offload import ProcessWorker
from ladder.runner import LoopRunner, error_message, loop_phases_ns, thread_stack
from ladder.stats import LoopState, LoopStats
from ladder.toasts import Toasts

logger = logging.getLogger("ladder.host")

# Sleeps longer than this wait on the stop event (so stop() is prompt); shorter ones use
# time.sleep, whose clock_nanosleep wakes closest to the deadline.
_PRECISE_SLEEP_S = 0.1
_PR_SET_TIMERSLACK = 29

#: How long a stop waits for running ticks (or a running init()) before it calls shutdown().
DEFAULT_STOP_GRACE_S = 0.5
#: How long shutdown() may run before the host gives up on it.
DEFAULT_SHUTDOWN_TIMEOUT_S = 5.0
#: How long a stop waits for the toasts posted during it to reach their subscribers.
TOAST_FLUSH_S = 1.0
#: How long a stop waits for the worker process's running call before it kills it.
PROCESS_WORKER_STOP_S = 1.0
#: How long :meth:`CartHost.stop` gives its ``before_shutdown`` callable (a look at the devices).
BEFORE_SHUTDOWN_TIMEOUT_S = 0.5
#: How long after every loop thread is waiting the schedule begins (the fastest loop's first tick).
FIRST_TICK_LEAD_NS = 5_000_000
#: How long the host waits for the loop threads to be set up before it begins their schedule anyway.
THREADS_READY_TIMEOUT_S = 2.0


def _set_thread_timer_slack(nanoseconds: int) -> bool:
    """Shrink the calling thread's timer slack (Linux default 50 us) so sleeps end on time."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        return libc.prctl(_PR_SET_TIMERSLACK, ctypes.c_ulong(nanoseconds), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


#: Where a write from outside the loops came from (:attr:`FieldWrite.source`); others are allowed.
WRITE_SOURCES = ("dashboard", "script", "scenario", "api", "fleet", "replay", "test")


@dataclass(frozen=True)
class FieldWrite:
    """One write of an upper IO field from outside the loops, as the host applied it."""

    name: str
    value: Any  # as the field's type, after its rules (IOField.coerce)
    previous: Any
    source: str  # who wrote it: one of WRITE_SOURCES, or a name of the caller's own
    time_ns: int  # the host's clock when the value was set (monotonic; the stepped host's fake clock)


@dataclass(frozen=True)
class FieldStale:
    """An upper IO field gone stale: no write for ``stale_after_ms``, so the host set its default."""

    name: str
    last_value: Any  # the last value written, which the field no longer reads
    default: Any  # what it reads now
    stale_after_ms: float
    last_write_ns: int  # the host's clock at the last write
    time_ns: int  # the host's clock when it set the default (before a loop's tick)

    @property
    def text(self) -> str:
        """The toast: ``speed_cmd stale: no write for 500 ms; reads its default 0.0``."""
        return f"{self.name} stale: no write for {self.stale_after_ms:g} ms; reads its default {self.default!r}"


@dataclass(frozen=True)
class Freshness:
    """Where an upper IO field with ``stale_after_ms`` stands: written when, stale or not."""

    name: str
    stale_after_ms: float
    stale: bool
    written: bool  # False before the first write: the field reads its default and is not stale
    last_value: Any  # the last value written (None before the first write)
    last_write_ns: int | None


#: The host's clock never reaches this: no field is due to go stale.
_NEVER_NS = 1 << 62


class _FieldWatch:
    """The mutable freshness of one field; changed under the host's write lock only."""

    __slots__ = ("field", "stale_after_ns", "last_write_ns", "last_value", "stale")

    def __init__(self, field: IOField[Any]) -> None:
        assert field.stale_after_ms is not None
        self.field = field
        self.stale_after_ns = round(field.stale_after_ms * 1_000_000)
        self.last_write_ns: int | None = None
        self.last_value: Any = None
        self.stale = False

    def freshness(self) -> Freshness:
        assert self.field.stale_after_ms is not None
        return Freshness(self.field.name, self.field.stale_after_ms, self.stale, self.last_write_ns is not None,
                         self.last_value, self.last_write_ns)


class HostCore:
    """What both hosts share: the cart's lifecycle, writes from outside, toasts and statistics."""

    def __init__(
        self,
        cart_class: type,
        config: Mapping[str, Any] | None,
        toasts: Toasts,
        clock_ns: Callable[[], int],
        shutdown_timeout_s: float | None = None,
    ) -> None:
        loops = discover_loops(cart_class)
        if config is not None and not isinstance(config, Mapping):
            raise TypeError(
                f"cart {cart_class.__name__}: config must be a mapping or None, got {type(config).__name__}"
            )
        self.cart_class = cart_class
        self.config = config
        self._toasts = toasts
        self._cart: Any = None
        self._clock_ns = clock_ns
        self._runners = [
            LoopRunner(loop_class, parameters, cart_class.__name__, toasts, clock_ns)
            for loop_class, parameters in loops
        ]
        #: Where the loops' ``process_fork`` calls run: a worker process started at the first call.
        self.process_worker = ProcessWorker(f"ladder-worker-{cart_class.__name__}")
        for runner in self._runners:
            runner.process_worker = self.process_worker
        self._started = False
        self._loops_started = False
        self._stopped = False
        self._shutdown_done = False
        self._lifecycle_lock = threading.RLock()
        #: None: shutdown() runs on the caller's thread, unbounded (the stepped host).
        self.shutdown_timeout_s = shutdown_timeout_s
        #: What went wrong while stopping: a loop stuck past the grace, shutdown() failing or
        #: overrunning its budget. Empty after a clean stop.
        self.stop_faults: list[str] = []
        #: Threads the host gave up waiting for (a stuck tick, init() or shutdown()); they run on.
        self.abandoned_threads: list[threading.Thread] = []
        self._upper_fields = {
            field.name: field for field in fields_of(cart_class) if field.kind is FieldKind.UPPER_IO
        }
        self._write_lock = threading.Lock()
        self._write_listeners: list[Callable[[FieldWrite], Any]] = []
        self._watches = {
            name: _FieldWatch(field) for name, field in self._upper_fields.items() if field.stale_after_ms is not None
        }
        # The earliest time a written field may go stale; read without the lock by check_stale().
        self._next_stale_ns = _NEVER_NS
        self._stale_listeners: list[Callable[[FieldStale], Any]] = []

    @property
    def cart(self) -> Any:
        """The cart instance the loops run on, None before start(); its IO fields are attributes.

        Write its upper IO fields from outside the loops with :meth:`write_field`."""
        return self._cart

    @cart.setter
    def cart(self, cart: Any) -> None:
        self._cart = cart

    @property
    def toasts(self) -> Toasts:
        """The host's toasts: ``subscribe(callback)`` for each one, ``recent()`` for the latest."""
        return self._toasts

    @property
    def runners(self) -> list[LoopRunner]:
        """Each loop's runner, in declaration order (its ``name``, ``state`` and ``logic``: the loop object)."""
        return list(self._runners)

    def _claim_start(self) -> None:
        with self._lifecycle_lock:
            if self._started:
                raise HostStateError(f"cart {self.cart_class.__name__}: the host was already started")
            self._started = True

    def _build_and_init(
        self, failures: tuple[type[BaseException], ...] = (Exception, SystemExit)
    ) -> None:
        """Build the cart and call ``init()``; an error among ``failures`` is an init failure:
        logged, ``shutdown()`` called, raised as :class:`CartInitError`."""
        name = self.cart_class.__name__
        try:
            self.cart = build_cart(self.cart_class, self.config, self.toasts)
            logger.info("cart %s: init()", name)
            self.cart.init()
            for runner in self._runners:
                runner.bind(self.cart)
        except failures as error:
            if is_expected_failure(error):  # hardware absent or silent: its message says it all
                logger.debug("cart %s: init() failed: %s", name, error_message(error), exc_info=error)
            else:
                logger.error("cart %s: init() failed: %s", name, error_message(error), exc_info=error)
            self.toasts.post(f"init() failed: {error_message(error)}", None, level="error")
            self._stopped = True
            self._call_shutdown()
            raise CartInitError(f"cart {name}: init() failed: {error_message(error)}") from error

    def _call_shutdown(self) -> None:
        """Call the cart's ``shutdown()`` once; bounded by ``shutdown_timeout_s`` when set."""
        with self._lifecycle_lock:
            if self._shutdown_done or self.cart is None:
                return
            self._shutdown_done = True
        name = self.cart_class.__name__
        logger.info("cart %s: shutdown()", name)
        budget = self.shutdown_timeout_s
        if budget is None:
            self._run_shutdown((Exception, SystemExit))
            return
        thread = threading.Thread(
            target=self._run_shutdown, args=((BaseException,),), name="ladder-shutdown", daemon=True
        )
        thread.start()
        thread.join(budget)
        if thread.is_alive():
            self.abandoned_threads.append(thread)
            self.stop_faults.append(f"shutdown() did not return within {budget:g} s")
            logger.error(
                "cart %s: shutdown() did not return within %.1f s: giving up on it; the drives it "
                "had not stopped yet may still be enabled. It is at:\n%s",
                name, budget, thread_stack(thread.ident),
            )
            self.toasts.post(f"shutdown() did not return within {budget:g} s", None, level="error")

    def _run_shutdown(self, failures: tuple[type[BaseException], ...]) -> None:
        name = self.cart_class.__name__
        try:
            self.cart.shutdown()
        except failures as error:
            self.stop_faults.append(f"shutdown() failed: {error_message(error)}")
            logger.error("cart %s: shutdown() failed: %s", name, error_message(error), exc_info=error)
            self.toasts.post(f"shutdown() failed: {error_message(error)}", None, level="error")

    def inject_loop_fault(
        self, loop: str, *, count: int | None = None, for_s: float | None = None,
        message: str = "injected loop fault",
    ) -> None:
        """Make loop ``loop``'s ticks raise in place of calling ``operation()``: the next ``count``
        ticks, or every tick for ``for_s`` seconds from now (give one). The loop fails as on its
        own exception (toasted ``"Ladder broken: <message>"``, counted, restarted or ended as
        its parameters say), but is logged as a WARNING without a traceback (it is the test's,
        not a bug); the cart is not touched. A later call replaces an earlier one.
        """
        runner = next((runner for runner in self._runners if runner.name == loop), None)
        if runner is None:
            raise ValueError(f"cart {self.cart_class.__name__} has no loop {loop!r} "
                             f"(loops: {', '.join(r.name for r in self._runners) or 'none'})")
        if (count is None) == (for_s is None):
            raise ValueError(f"inject_loop_fault({loop!r}): give count or for_s (one of them)")
        if count is not None and (isinstance(count, bool) or not isinstance(count, int) or count < 1):
            raise ValueError(f"inject_loop_fault({loop!r}): count must be an integer >= 1, got {count!r}")
        if for_s is not None and not (isinstance(for_s, (int, float)) and not isinstance(for_s, bool)
                                      and 0 < for_s < float("inf")):
            raise ValueError(f"inject_loop_fault({loop!r}): for_s must be a number of seconds > 0, got {for_s!r}")
        runner.inject_fault(message, count=count,
                            for_ns=None if for_s is None else round(for_s * 1e9))
        logger.info("cart %s: loop %s: fault injected (%s)", self.cart_class.__name__, loop,
                    f"{count} tick(s)" if count is not None else f"for {for_s:g} s")

    def write_field(self, name: str, value: Any, *, source: str, parse_text: bool = False) -> FieldWrite:
        """Write an upper IO field from outside the loops (dashboard, script, scenario, fleet link).

        The value is checked with the field's rules (:meth:`IOField.coerce`; ``parse_text`` reads
        a string as the field's type, for text sources) and set on the cart; every write listener
        is told. For a field with ``stale_after_ms`` the write (of any value, the same or not)
        starts its time anew and lifts a stale state (see :meth:`check_stale`). Raises
        :class:`FieldValueError` for a field that is not upper IO or a value its rules refuse, and
        :class:`HostStateError` before ``start()`` built the cart; either way nothing changes.
        """
        field = self._upper_fields.get(name)
        if field is None:
            raise FieldValueError(name, value, f"not an upper_io field of {self.cart_class.__name__} "
                                               f"(upper_io: {', '.join(self._upper_fields) or 'none'})")
        checked = field.coerce(value, parse_text=parse_text)
        cart = self.cart
        if cart is None:
            raise HostStateError(f"cart {self.cart_class.__name__} is not started yet; field {name!r} is unchanged")
        with self._write_lock:
            previous = getattr(cart, name)
            setattr(cart, name, checked)
            write = FieldWrite(name, checked, previous, source, self._clock_ns())
            watch = self._watches.get(name)
            if watch is not None:
                watch.last_write_ns = write.time_ns
                watch.last_value = checked
                watch.stale = False
                self._next_stale_ns = min(self._next_stale_ns, write.time_ns + watch.stale_after_ns)
            listeners = list(self._write_listeners)
        for listener in listeners:
            try:
                listener(write)
            except Exception:  # noqa: BLE001 - a listener's failure is its own; the write stands
                logger.exception("cart %s: a write listener failed on %s", self.cart_class.__name__, name)
        return write

    def add_write_listener(self, listener: Callable[[FieldWrite], Any]) -> Callable[[], None]:
        """Call ``listener(write)`` after every :meth:`write_field`, on the writer's thread (keep it
        short); returns a function that removes it."""
        with self._write_lock:
            self._write_listeners.append(listener)

        def remove() -> None:
            with self._write_lock:
                if listener in self._write_listeners:
                    self._write_listeners.remove(listener)

        return remove

    def check_stale(self, now_ns: int) -> list[FieldStale]:
        """Set to its default every written field with ``stale_after_ms`` whose last write is at
        least that old at ``now_ns`` (the host's clock); each going stale is toasted (a warning),
        told to the stale listeners and to the cart's ``on_stale``, once. Returns them.

        Both hosts call it before each tick of any loop, so a loop reads no command older than
        ``stale_after_ms`` (and a tick). A write and this check take one lock: a write that
        comes first keeps its field fresh, one that comes after lifts the stale state.
        """
        if now_ns < self._next_stale_ns:
            return []
        gone: list[FieldStale] = []
        with self._write_lock:
            cart = self.cart
            next_ns = _NEVER_NS
            for watch in self._watches.values():
                if watch.stale or watch.last_write_ns is None:
                    continue
                deadline = watch.last_write_ns + watch.stale_after_ns
                if now_ns < deadline:
                    next_ns = min(next_ns, deadline)
                    continue
                field = watch.field
                assert field.stale_after_ms is not None
                default = copy.copy(field.default)
                setattr(cart, field.name, default)
                watch.stale = True
                gone.append(FieldStale(field.name, watch.last_value, default, field.stale_after_ms,
                                       watch.last_write_ns, now_ns))
            self._next_stale_ns = next_ns
            listeners = list(self._stale_listeners)
        for event in gone:
            self._tell_stale(event, listeners)
        return gone

    def _tell_stale(self, event: FieldStale, listeners: list[Callable[[FieldStale], Any]]) -> None:
        name = self.cart_class.__name__
        logger.warning("cart %s: %s", name, event.text)
        self.toasts.post(event.text, None, level="warning")
        for listener in listeners:
            try:
                listener(event)
            except Exception:  # noqa: BLE001 - a listener's failure is its own
                logger.exception("cart %s: a stale listener failed on %s", name, event.name)
        try:
            self.cart.on_stale(event.name, event.last_value)
        except Exception as error:  # noqa: BLE001 - the plugin's hook must not stop a loop
            logger.error("cart %s: on_stale(%r) failed: %s", name, event.name, error_message(error), exc_info=error)
            self.toasts.post(f"on_stale({event.name}) failed: {error_message(error)}", None, level="error")

    def add_stale_listener(self, listener: Callable[[FieldStale], Any]) -> Callable[[], None]:
        """Call ``listener(event)`` each time a field goes stale (on the thread of the loop whose
        tick found it; keep it short); returns a function that removes it. The lift is the next
        write, which the write listeners see."""
        with self._write_lock:
            self._stale_listeners.append(listener)

        def remove() -> None:
            with self._write_lock:
                if listener in self._stale_listeners:
                    self._stale_listeners.remove(listener)

        return remove

    @property
    def stale_fields(self) -> list[str]:
        """The fields stale now (no write for their ``stale_after_ms``), in declaration order."""
        with self._write_lock:
            return [name for name, watch in self._watches.items() if watch.stale]

    def freshness(self) -> dict[str, Freshness]:
        """Every upper IO field with ``stale_after_ms``: when it was written and whether it is stale."""
        with self._write_lock:
            return {name: watch.freshness() for name, watch in self._watches.items()}

    def stats(self) -> dict[str, LoopStats]:
        """Per-loop statistics keyed by the loop class's name; readable before, while and after."""
        return {runner.name: runner.snapshot() for runner in self._runners}

    @property
    def ended_loops(self) -> list[str]:
        """Loops that ended on an exception (resume=False or max_restarts used up)."""
        return [runner.name for runner in self._runners if runner.state is LoopState.ENDED]

    @property
    def running(self) -> bool:
        """True while the loops run: after ``init()`` returned, until a stop."""
        return self._loops_started and not self._stopped


class CartHost(HostCore):
    """Runs a cart's loops in real time, each on its own thread.

    The loops' first ticks fall a few milliseconds after ``init()`` returned; the fastest loop's
    ticks keep phase 0 and the others are spread across its interval (a 50/5/1 Hz cart: 0, 6.7
    and 13.3 ms), so no two loops wake at one instant (:func:`ladder.runner.loop_phases_ns`).

    ``stop_grace_s``: how long a stop waits for running ticks (and for a running ``init()``)
    before it calls ``shutdown()`` anyway. ``shutdown_timeout_s``: how long ``shutdown()`` may
    run before the host gives up on it.
    """

    def __init__(
        self,
        cart_class: type,
        config: Mapping[str, Any] | None = None,
        *,
        toasts: Toasts | None = None,
        stop_grace_s: float = DEFAULT_STOP_GRACE_S,
        shutdown_timeout_s: float = DEFAULT_SHUTDOWN_TIMEOUT_S,
    ) -> None:
        if not stop_grace_s >= 0:
            raise ValueError(f"stop_grace_s must be >= 0 s, got {stop_grace_s!r}")
        if not shutdown_timeout_s > 0:
            raise ValueError(f"shutdown_timeout_s must be > 0 s, got {shutdown_timeout_s!r}")
        super().__init__(
            cart_class, config, toasts or Toasts(), time.monotonic_ns, shutdown_timeout_s=shutdown_timeout_s
        )
        self.stop_grace_s = stop_grace_s
        self._stop_event = threading.Event()  # the loops and the watchdog end on it
        self._schedule_begun = threading.Event()  # the loop threads wait for their tick grid
        self._stop_requested = threading.Event()
        self._init_settled = threading.Event()  # init() returned or raised, or a stop was asked for
        self._init_returned = threading.Event()
        self._init_error: CartInitError | None = None
        self._init_abandoned = False
        self._start_finished = threading.Event()
        self._threads: list[threading.Thread] = []
        self._watchdog: threading.Thread | None = None
        self._all_done = threading.Event()
        self._live_threads = 0
        self._live_lock = threading.Lock()

    def request_stop(self) -> None:
        """Ask for a stop without waiting for it; from any thread or a signal handler.

        A ``start()`` still in ``init()`` gives up on it (see :meth:`start`); :meth:`run`
        stops. Call :meth:`stop` to stop a started host and wait for it.
        """
        self._stop_requested.set()
        self._init_settled.set()

    def start(self) -> None:
        """Build the cart, call ``init()``, then start every loop on its own thread.

        Raises :class:`CartInitError` (the original exception chained) when ``init()`` fails;
        then no loop starts and ``shutdown()`` has been called. ``init()`` runs on a thread of
        its own: when a stop is asked for meanwhile (:meth:`request_stop`, :meth:`stop`,
        SIGTERM in :meth:`run`), ``start()`` waits ``stop_grace_s`` more for it, then calls
        ``shutdown()`` for what ``init()`` opened (whether or not it has returned), starts no
        loop, and raises :class:`StoppedDuringInitError`.
        """
        self._claim_start()
        try:
            self._init_on_thread()
            with self._lifecycle_lock:
                if not self._stop_requested.is_set():
                    self._start_loops()
                    return
                self._stopped = True
            logger.info("cart %s: a stop was asked for during init(); no loop started",
                        self.cart_class.__name__)
            self._call_shutdown()
            raise StoppedDuringInitError(
                f"cart {self.cart_class.__name__}: stopped during init(); no loop started"
            )
        finally:
            self._start_finished.set()

    def _init_on_thread(self) -> None:
        """Run ``init()`` on its own thread; return when it returned, unless a stop came first."""
        name = self.cart_class.__name__
        if self._stop_requested.is_set():
            self._stopped = True
            raise StoppedDuringInitError(f"cart {name}: a stop was asked for before init(); nothing started")
        began = time.monotonic()
        thread = threading.Thread(target=self._run_init, name="ladder-init", daemon=True)
        thread.start()
        self._init_settled.wait()
        if not self._init_returned.is_set():
            thread.join(self.stop_grace_s)  # a stop came: init() may be about to return
        if self._init_returned.is_set():
            if self._init_error is not None:
                raise self._init_error
            return
        with self._lifecycle_lock:
            self._stopped = True
            self._init_abandoned = True
        self.abandoned_threads.append(thread)
        logger.warning(
            "cart %s: stopped while init() was still running (%.1f s after it began); calling "
            "shutdown() for what it opened. init() is at:\n%s",
            name, time.monotonic() - began, thread_stack(thread.ident),
        )
        self._call_shutdown()
        raise StoppedDuringInitError(
            f"cart {name}: stopped while init() was still running; no loop started"
        )

    def _run_init(self) -> None:
        began = time.monotonic()
        try:
            # On this thread even SystemExit and KeyboardInterrupt come from the plugin itself.
            self._build_and_init(failures=(BaseException,))
        except CartInitError as error:
            self._init_error = error
        finally:
            self._init_returned.set()
            self._init_settled.set()
            with self._lifecycle_lock:
                abandoned = self._init_abandoned
            if abandoned:
                logger.warning(
                    "cart %s: init() returned %.1f s after it began, after the stop gave up on it; "
                    "no loop starts", self.cart_class.__name__, time.monotonic() - began,
                )

    def _start_loops(self) -> None:
        self._live_threads = len(self._runners)
        if not self._runners:
            self._all_done.set()
        ready = [threading.Event() for _ in self._runners]
        for runner, thread_ready in zip(self._runners, ready):
            thread = threading.Thread(
                target=self._run_loop, args=(runner, thread_ready), name=f"ladder-{runner.name}", daemon=True
            )
            self._threads.append(thread)
        for thread in self._threads:
            thread.start()
        # The schedule begins once every loop thread is set up and waiting, a little ahead, so a
        # first tick's lateness is its wake-up's, not the making of the threads (which, beside a
        # busy thread, waits for the interpreter several times over).
        deadline = time.monotonic() + THREADS_READY_TIMEOUT_S
        for thread_ready in ready:
            thread_ready.wait(max(0.0, deadline - time.monotonic()))
        origin = time.monotonic_ns() + FIRST_TICK_LEAD_NS
        phases = loop_phases_ns([runner.interval_ns for runner in self._runners])
        for runner, phase in zip(self._runners, phases):
            runner.begin(origin, phase)
        self._loops_started = True  # after begin(): what sees the host running reads the origins
        self._schedule_begun.set()
        timeouts = [
            runner.parameters.timeout_interval
            for runner in self._runners
            if runner.parameters.timeout_interval is not None
        ]
        if timeouts:
            period = min(max(min(timeouts) / 4000.0, 0.01), 0.5)
            self._watchdog = threading.Thread(
                target=self._watch, args=(period,), name="ladder-watchdog", daemon=True
            )
            self._watchdog.start()
        logger.info(
            "cart %s: started %d loop(s): %s", self.cart_class.__name__, len(self._runners),
            ", ".join(f"{r.name} every {r.parameters.interval_ms:g} ms" for r in self._runners),
        )

    def _run_loop(self, runner: LoopRunner, ready: threading.Event) -> None:
        runner.thread_ident = threading.get_ident()
        _set_thread_timer_slack(1)
        runner.apply_realtime()
        ready.set()
        self._schedule_begun.wait()
        stop = self._stop_event
        clock = time.monotonic_ns
        try:
            while not stop.is_set():
                event_ns = runner.next_event_ns()
                if event_ns is None:
                    break
                remaining = (event_ns - clock()) / 1e9
                while remaining > 0:
                    if remaining > _PRECISE_SLEEP_S:
                        if stop.wait(remaining - _PRECISE_SLEEP_S / 2):
                            return
                    else:
                        time.sleep(remaining)
                    remaining = (event_ns - clock()) / 1e9
                if stop.is_set():
                    return
                if runner.state is LoopState.RESTARTING:
                    runner.restart(event_ns)
                self.check_stale(clock())
                runner.run_tick(event_ns, clock())
        except BaseException as error:  # the runner catches operation(); this is the runtime's own
            logger.critical("loop %s thread died: %s", runner.name, error_message(error), exc_info=error)
            runner._end(f"runtime error: {error_message(error)}")
        finally:
            with self._live_lock:
                self._live_threads -= 1
                if self._live_threads <= 0:
                    self._all_done.set()

    def _watch(self, period_s: float) -> None:
        while not self._stop_event.wait(period_s):
            now = time.monotonic_ns()
            for runner in self._runners:
                try:
                    runner.check_stall(now)
                except Exception:
                    logger.exception("stall check of loop %s failed", runner.name)

    def stop(
        self, timeout_s: float | None = None, *, before_shutdown: Callable[[], Any] | None = None
    ) -> None:
        """Stop every loop, wait for running ticks, then call ``shutdown()`` once. Idempotent.

        Running ticks get at most ``timeout_s`` (default ``stop_grace_s``): a loop still in its
        tick then is logged with its stack and left running, and ``shutdown()`` is called
        anyway, bounded by ``shutdown_timeout_s``. Called while ``start()`` is still in
        ``init()``, it asks ``start()`` to give up and waits for that. A signal handler calls
        :meth:`request_stop` instead.

        ``before_shutdown`` is called once the loops have stopped and before ``shutdown()``
        (only when the loops ran), so it sees the devices as they were while running, e.g.
        ``cart.diagnostics()`` for a closing summary. It gets at most
        ``BEFORE_SHUTDOWN_TIMEOUT_S``; an exception from it is logged, and neither delays
        ``shutdown()`` further.
        """
        with self._lifecycle_lock:
            if not self._started:
                return
        self.request_stop()
        if not self._start_finished.is_set():
            self._start_finished.wait(self.stop_grace_s + (self.shutdown_timeout_s or 0.0) + 1.0)
        with self._lifecycle_lock:
            if self._stopped:
                self._call_shutdown()
                return
            self._stopped = True
        name = self.cart_class.__name__
        grace_s = self.stop_grace_s if timeout_s is None else timeout_s
        self._stop_event.set()
        deadline = time.monotonic() + grace_s
        current = threading.current_thread()
        for runner, thread in zip(self._runners, self._threads):
            if thread is current:
                continue  # stop() called from inside a loop: that tick ends on its own
            thread.join(max(0.0, deadline - time.monotonic()))
            if thread.is_alive() and runner.tick_started_ns is None:
                thread.join(_PRECISE_SLEEP_S)  # between ticks, in a short sleep: it ends on its own
            if thread.is_alive():
                self.abandoned_threads.append(thread)
                self.stop_faults.append(f"loop {runner.name} still in operation() {grace_s:g} s after stop()")
                logger.error(
                    "cart %s: loop %s is still in operation() %.1f s after stop(); calling shutdown() "
                    "anyway (the tick runs on; a closed driver sends nothing). It is at:\n%s",
                    name, runner.name, grace_s, runner.stack(),
                )
                self.toasts.post(
                    f"still in operation() {grace_s:g} s after stop(): shutdown() called anyway",
                    runner.name, level="error",
                )
        if self._watchdog is not None and self._watchdog is not current:
            self._watchdog.join(max(0.0, deadline - time.monotonic()))
        for runner in self._runners:
            runner.stop()
            if runner.logic is not None:
                for worker in list(runner.logic._ladder_forks.values()):
                    worker.join(max(0.0, deadline - time.monotonic()))
                    if worker.is_alive():
                        self.abandoned_threads.append(worker)
                        logger.warning(
                            "cart %s: a fork of loop %s is still running %.1f s after stop(); "
                            "calling shutdown() anyway. It is at:\n%s",
                            name, runner.name, grace_s, thread_stack(worker.ident),
                        )
            runner.log_folded_errors()
        if before_shutdown is not None:
            self._call_before_shutdown(before_shutdown)
        self._call_shutdown()
        self.process_worker.stop(PROCESS_WORKER_STOP_S)  # after shutdown(): the drives are safe first
        self.toasts.flush(TOAST_FLUSH_S)
        self.toasts.release_dispatcher()
        logger.info("cart %s: stopped", name)

    def _call_before_shutdown(self, action: Callable[[], Any]) -> None:
        """Run ``action`` on a thread of its own for at most ``BEFORE_SHUTDOWN_TIMEOUT_S``."""
        name = self.cart_class.__name__

        def run() -> None:
            try:
                action()
            except Exception as error:  # noqa: BLE001 - shutdown() must still come
                logger.error("cart %s: before shutdown(): %s", name, error_message(error), exc_info=error)

        thread = threading.Thread(target=run, name="ladder-before-shutdown", daemon=True)
        thread.start()
        thread.join(BEFORE_SHUTDOWN_TIMEOUT_S)
        if thread.is_alive():
            self.abandoned_threads.append(thread)
            logger.warning(
                "cart %s: what was to run before shutdown() did not return within %.1f s; calling "
                "shutdown() anyway. It is at:\n%s", name, BEFORE_SHUTDOWN_TIMEOUT_S, thread_stack(thread.ident),
            )

    def wait(self, timeout_s: float | None = None) -> bool:
        """Block until every loop has ended or stopped; True if they have."""
        return self._all_done.wait(timeout_s)

    def run(self, duration_s: float | None = None, *, on_second: Callable[[], Any] | None = None) -> None:
        """Start, run until Ctrl-C, SIGTERM, every loop ending, or ``duration_s``; then stop.

        Signal handlers are installed only when called on the main thread. A stop during
        ``init()`` returns once ``shutdown()`` ran (see :meth:`start`).
        """
        previous: dict[int, Any] = {}
        if threading.current_thread() is threading.main_thread():
            def request_stop(signum: int, _frame: Any) -> None:
                logger.info("cart %s: %s received, stopping", self.cart_class.__name__, signal.Signals(signum).name)
                self.request_stop()

            for signum in (signal.SIGINT, signal.SIGTERM):
                previous[signum] = signal.signal(signum, request_stop)
        try:
            try:
                self.start()
            except StoppedDuringInitError as error:
                logger.warning("%s", error)
                return
            deadline = None if duration_s is None else time.monotonic() + duration_s
            stop_requested = self._stop_requested
            while not stop_requested.is_set() and not self._all_done.is_set():
                wait = 1.0 if deadline is None else min(1.0, deadline - time.monotonic())
                if wait <= 0:
                    break
                stop_requested.wait(wait)
                if on_second is not None and not stop_requested.is_set():
                    on_second()
        finally:
            self.stop()
            for signum, handler in previous.items():
                signal.signal(signum, handler)

    def __enter__(self) -> CartHost:
        self.start()
        return self

    def __exit__(self, *_exc: object) -> None:
        self.stop()
