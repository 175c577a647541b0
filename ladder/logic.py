"""``LadderLogic``: the base of a cart's timed loop, and the seed's state-machine helpers.

Each helper keeps its state per call site: the helper, the line of code that calls it, and an
optional ``key``. All helper state is cleared on the tick with ``iteration == 0``. Helper time is
the time the tick started (on a stepped clock, its due time), so loop logic can be tested in fake
time. "For N ms" is inclusive: a condition that began on the tick at t0 has held for N ms on the
first tick whose time is >= t0 + N.
"""

from __future__ import annotations

import heapq
import itertools
import logging
import sys
import threading
from dataclasses import dataclass
from typing import Any, Callable, Generic, Hashable, Protocol, Sequence, TypeVar

from ladder.offload import ProcessWorker, check_importable

CartT = TypeVar("CartT")
ValueT = TypeVar("ValueT")

logger = logging.getLogger("ladder.loop")


class PriorityActions:
    """Actions posted from any thread, run on the loop's own thread before its next operation().

    Highest priority first; first come, first served within a priority. Pending actions survive
    a loop restart.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._heap: list[tuple[int, int, Callable[[], Any]]] = []
        self._order = itertools.count()

    def post(self, action: Callable[[], Any], priority: int = 0) -> None:
        """Queue ``action`` to run before the loop's next operation()."""
        if not callable(action):
            raise TypeError(f"priority_actions.post needs a callable, got {action!r}")
        with self._lock:
            heapq.heappush(self._heap, (-priority, next(self._order), action))

    def __len__(self) -> int:
        with self._lock:
            return len(self._heap)

    def run_pending(self) -> int:
        """Run every action pending now (not those posted meanwhile); returns how many ran.

        An action that raises stops the run there; the rest stay pending.
        """
        if not self._heap:
            return 0
        with self._lock:
            limit = next(self._order)
        ran = 0
        while True:
            with self._lock:
                if not self._heap or self._heap[0][1] > limit:
                    return ran
                _, _, action = heapq.heappop(self._heap)
            action()
            ran += 1


@dataclass
class _TriggerOnceState:
    since: float | None = None
    fired: bool = False


@dataclass
class _WaitState:
    began: float | None = None
    previous: bool | None = None


@dataclass
class _ChangeState:
    value: Any = None


@dataclass
class _ModSignalState:
    output: bool = False
    true_since: float | None = None
    false_since: float | None = None


@dataclass
class _DaemonState:
    disagree_since: float | None = None
    tripped: bool = False


class LoopBinding(Protocol):
    """What a loop object needs of the runner that ticks it (``ladder.runner.LoopRunner``)."""

    def report_fork_failure(self, error: Exception) -> None:
        """An ``isochronous_fork`` action raised ``error`` on its worker thread."""

    @property
    def process_worker(self) -> ProcessWorker | None:
        """The host's worker process for ``process_fork`` (None: the runner has no host)."""


class LadderLogic(Generic[CartT]):
    """Base class of a timed loop. Subclass it inside a cart and decorate with use_ladder_logic.

    The runtime creates one instance per declared loop; ``self.cart`` is the cart that owns it.
    """

    cart: CartT
    priority_actions: PriorityActions

    def operation(self, iteration: int) -> None:
        """One tick of the loop. ``iteration`` is 0 on the first tick after start or restart."""
        raise NotImplementedError

    # --- runtime wiring -----------------------------------------------------------------------

    def _ladder_bind(self, cart: CartT, runner: LoopBinding) -> None:
        self.cart = cart
        self.priority_actions = PriorityActions()
        self._ladder_runner = runner
        self._ladder_now_ms = 0.0
        self._ladder_state: dict[Hashable, Any] = {}
        self._ladder_codes: dict[int, Any] = {}  # the code objects of the call sites, by id
        self._ladder_forks: dict[Hashable, threading.Thread] = {}
        self._ladder_process_calls: set[Hashable] = set()  # process_fork sites awaiting a result

    def _ladder_reset_helpers(self) -> None:
        self._ladder_state.clear()

    @property
    def name(self) -> str:
        """The loop's name: its class name."""
        return type(self).__name__

    @property
    def now_ms(self) -> float:
        """The time this tick started, in milliseconds on the host's clock."""
        return self._ladder_now_ms

    # A call site is the calling code object and line. It is keyed by the code's id, not the code
    # itself, because hashing a code object hashes its contents (2 us for a loop's operation(), on
    # every helper call); _ladder_codes keeps each code seen alive, so no id is ever reused.
    def _site(self, helper: str, key: Hashable) -> Hashable:
        caller = sys._getframe(2)
        code = caller.f_code
        self._ladder_codes[id(code)] = code
        return (helper, id(code), caller.f_lineno, key)

    def _state(self, helper: str, key: Hashable, factory: Callable[[], Any]) -> Any:
        site = self._site_from_frame(helper, key)
        state = self._ladder_state.get(site)
        if state is None:
            state = self._ladder_state[site] = factory()
        return state

    def _site_from_frame(self, helper: str, key: Hashable) -> Hashable:
        caller = sys._getframe(3)
        code = caller.f_code
        self._ladder_codes[id(code)] = code
        return (helper, id(code), caller.f_lineno, key)

    # --- helpers ------------------------------------------------------------------------------

    def trigger_once(
        self, active: bool, millis: float, action: Callable[[], Any], *, key: Hashable = None
    ) -> bool:
        """Once ``active`` has held for ``millis`` ms, call ``action()`` once (IEC TON).

        Re-arms when ``active`` goes false. Returns True on the tick it fired.
        """
        state: _TriggerOnceState = self._state("trigger_once", key, _TriggerOnceState)
        if not active:
            state.since = None
            state.fired = False
            return False
        now = self._ladder_now_ms
        if state.since is None:
            state.since = now
        if state.fired or now - state.since < millis:
            return False
        state.fired = True
        action()
        return True

    def wait_signal(self, sig: bool, timeout_ms: float, *, key: Hashable = None) -> bool | None:
        """True on the tick ``sig`` rises; False once ``timeout_ms`` passed without a rise; else None.

        A signal already true on the first call counts as a rise. After True or False, the next
        call begins a new wait.
        """
        state: _WaitState = self._state("wait_signal", key, _WaitState)
        now = self._ladder_now_ms
        if state.began is None:
            state.began = now
        rose = bool(sig) and not state.previous
        state.previous = bool(sig)
        if rose:
            state.began = None
            return True
        if now - state.began >= timeout_ms:
            state.began = None
            return False
        return None

    def trigger_if_changed(
        self,
        getter: Callable[[], ValueT],
        handler: Callable[[ValueT], Any],
        *,
        key: Hashable = None,
    ) -> bool:
        """Call ``handler(new)`` on each tick where ``getter()`` differs from the previous tick.

        The first tick only records the value.
        """
        site = self._site("trigger_if_changed", key)
        value = getter()
        state: _ChangeState | None = self._ladder_state.get(site)
        if state is None:
            self._ladder_state[site] = _ChangeState(value)
            return False
        if value == state.value:
            return False
        state.value = value
        handler(value)
        return True

    def flip_flop(self, millis: float, values: Sequence[ValueT], *, key: Hashable = None) -> ValueT:
        """``values[(elapsed // millis) % len(values)]``, elapsed since the first call."""
        if not values:
            raise ValueError("flip_flop needs at least one value")
        if millis <= 0:
            raise ValueError(f"flip_flop millis must be positive, got {millis!r}")
        site = self._site("flip_flop", key)
        started = self._ladder_state.get(site)
        if started is None:
            started = self._ladder_state[site] = self._ladder_now_ms
        return values[int((self._ladder_now_ms - started) // millis) % len(values)]

    def switcher_trigger(
        self,
        signal: bool,
        action: Callable[[], Any],
        rising: bool = True,
        *,
        key: Hashable = None,
    ) -> bool:
        """Call ``action()`` once on each rising edge of ``signal`` (falling when rising=False).

        A signal already true on the first call is a rising edge; the first call is never a
        falling edge (IEC R_TRIG / F_TRIG).
        """
        site = self._site("switcher_trigger", key)
        signal = bool(signal)
        previous = self._ladder_state.get(site)
        self._ladder_state[site] = signal
        if rising:
            edge = signal and not previous
        else:
            edge = previous is True and not signal
        if edge:
            action()
        return edge

    def mod_signal(
        self, predicate: Callable[[], bool], delay: float, span: float, *, key: Hashable = None
    ) -> bool:
        """True once ``predicate()`` has held for ``delay`` ms; stays true until it has been
        false for ``span`` ms (debounce with hold)."""
        state: _ModSignalState = self._state("mod_signal", key, _ModSignalState)
        now = self._ladder_now_ms
        if predicate():
            state.false_since = None
            if state.true_since is None:
                state.true_since = now
            if not state.output and now - state.true_since >= delay:
                state.output = True
        else:
            state.true_since = None
            if state.false_since is None:
                state.false_since = now
            if state.output and now - state.false_since >= span:
                state.output = False
        return state.output

    def isochronous_fork(self, action: Callable[[], Any], *, key: Hashable = None) -> bool:
        """Run ``action`` on a worker thread unless the previous one from this call site still runs.

        Returns True when it started one. A fork outlives a loop restart and still counts as
        running then.
        """
        site = self._site("isochronous_fork", key)
        running = self._ladder_forks.get(site)
        if running is not None and running.is_alive():
            return False
        worker = threading.Thread(
            target=self._run_fork, args=(action,), name=f"ladder-fork-{self.name}", daemon=True
        )
        self._ladder_forks[site] = worker
        worker.start()
        return True

    def process_fork(
        self,
        function: Callable[..., Any],
        *args: Any,
        on_result: Callable[[Any], Any] | None = None,
        key: Hashable = None,
    ) -> bool:
        """Run ``function(*args)`` in the host's worker process unless the previous call from this
        call site has not come back yet: work heavy by nature (a planner) off the interpreter the
        loops share (see :mod:`ladder.offload`).

        Returns True when it sent one. ``on_result(value)`` runs on this loop's own thread, as a
        priority action before a later ``operation()``; until then the call site counts as busy.
        An exception in ``function`` (or a worker that died) is reported as an ``isochronous_fork``
        failure is (logged, toasted "Ladder fork broken"), never raised in the loop. ``function``
        must be a module-level function (TypeError here otherwise); arguments and result must pickle.
        """
        site = self._site("process_fork", key)
        if site in self._ladder_process_calls:
            return False
        reference = check_importable(function)
        worker = self._ladder_runner.process_worker
        if worker is None:
            raise RuntimeError(f"loop {self.name}: process_fork needs a host (CartHost or SteppedHost)")

        def done(ok: bool, value: Any) -> None:  # on the worker's receiving thread
            def deliver() -> None:  # on this loop's thread
                self._ladder_process_calls.discard(site)
                if not ok:
                    self._ladder_runner.report_fork_failure(value)
                elif on_result is not None:
                    on_result(value)

            self.priority_actions.post(deliver)

        self._ladder_process_calls.add(site)
        try:
            worker.submit(reference, args, done)
        except Exception:
            self._ladder_process_calls.discard(site)
            raise
        return True

    def _run_fork(self, action: Callable[[], Any]) -> None:
        try:
            action()
        except Exception as error:  # a fork's failure must be seen, not lost on its thread
            self._ladder_runner.report_fork_failure(error)

    def daemon_val(
        self,
        send: float,
        read: float,
        r: float,
        t: float,
        callback: Callable[[bool], Any],
        *,
        key: Hashable = None,
    ) -> bool:
        """Watch that ``read`` follows ``send`` within ``r``; returns whether they agree now.

        After ``t`` ms of continuous disagreement, ``callback(False)`` once (a trip); on the first
        tick they agree again after a trip, ``callback(True)`` once.
        """
        state: _DaemonState = self._state("daemon_val", key, _DaemonState)
        agree = abs(send - read) <= r
        if agree:
            state.disagree_since = None
            if state.tripped:
                state.tripped = False
                callback(True)
            return True
        now = self._ladder_now_ms
        if state.disagree_since is None:
            state.disagree_since = now
        if not state.tripped and now - state.disagree_since >= t:
            state.tripped = True
            callback(False)
        return False

    def forks_running(self) -> int:
        """How many of this loop's forks are still running."""
        return sum(1 for worker in self._ladder_forks.values() if worker.is_alive())
