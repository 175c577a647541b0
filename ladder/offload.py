"""Work too heavy for a loop's thread, run in a worker process of the host's.

A cart plugin is Python, and every thread of the cart's process shares one interpreter lock: a
planner computing for 200 ms on a thread holds it in long stretches and the loops wait for it.
A worker process has an interpreter of its own. ``LadderLogic.process_fork(function, *args,
on_result=...)`` sends the call to the host's worker; the result comes back as a priority action,
so ``on_result`` runs on the loop's own thread, before a later ``operation()``, never in the middle
of one.

The worker is started with multiprocessing's ``forkserver`` method: it is forked from a small
server process started afresh for it, never from the cart's process with its threads (a fork of
a threaded process may copy a lock some other thread held, and hang on it). So ``function`` is
sent by name: it must be a function at the top level of a module (not a lambda or a nested
function); the worker imports that module, or loads its file when it is a plugin loaded from a
path (``ladder run path/cart.py``). Its arguments and its result must pickle. The loop's thread
only queues the call: pickling, sending and receiving happen on two threads of the worker's own.

Calls run one after another in the one worker, in the order made. A worker that dies (killed, out
of memory) fails the calls it had; the next call starts a new one. At the host's stop the worker
is asked to end, and killed if it has not within the stop's grace.
"""

from __future__ import annotations

import importlib
import importlib.util
import itertools
import logging
import multiprocessing
import pickle
import queue
import signal
import sys
import threading
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any

logger = logging.getLogger("ladder.offload")

#: multiprocessing's start method for the worker: forkserver where the platform has it.
START_METHOD = "forkserver" if "forkserver" in multiprocessing.get_all_start_methods() else "spawn"


class WorkerProcessError(RuntimeError):
    """A call could not be completed in the worker process: it died, or the call could not be
    sent or its result not brought back (something in it does not pickle)."""


@dataclass(frozen=True)
class FunctionReference:
    """A module-level function by name: its module's name, the module's file, its qualified name."""

    module: str
    file: str | None
    qualname: str

    def __str__(self) -> str:
        return f"{self.module}.{self.qualname}"


@dataclass
class _Call:
    number: int
    function: FunctionReference
    args: tuple[Any, ...]
    done: Callable[[bool, Any], None]  # (ok, result or exception), on the receiving thread


def check_importable(function: Callable[..., Any]) -> FunctionReference:
    """How the worker finds ``function``; TypeError unless it is reachable by name in its module."""
    qualname = getattr(function, "__qualname__", None)
    module_name = getattr(function, "__module__", None)
    shown = qualname or repr(function)
    if not callable(function) or qualname is None or module_name is None:
        raise TypeError(f"process_fork needs a function, got {shown}")
    if "<lambda>" in qualname or "<locals>" in qualname:
        raise TypeError(
            f"process_fork needs a function defined at the top level of a module, got {shown}: "
            "the worker process finds it by name"
        )
    module = sys.modules.get(module_name)
    found: Any = module
    for part in qualname.split("."):
        found = getattr(found, part, None)
    if module is None or found is not function:
        raise TypeError(f"process_fork cannot find {shown} by name in module {module_name}")
    return FunctionReference(module_name, getattr(module, "__file__", None), qualname)


def _resolve(reference: FunctionReference) -> Callable[..., Any]:
    """In the worker: the function, its module imported (or loaded from its file) first."""
    module = sys.modules.get(reference.module)
    if module is None:
        try:
            module = importlib.import_module(reference.module)
        except ModuleNotFoundError:
            if reference.file is None:
                raise
            spec = importlib.util.spec_from_file_location(reference.module, reference.file)
            if spec is None or spec.loader is None:
                raise
            module = importlib.util.module_from_spec(spec)
            sys.modules[reference.module] = module
            spec.loader.exec_module(module)
    found: Any = module
    for part in reference.qualname.split("."):
        found = getattr(found, part)
    return found


def _serve(connection: Connection) -> None:
    """The worker process: run each call received, send back (number, ok, result)."""
    # A Ctrl-C reaches the whole process group: the host stops the worker, not the terminal.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    while True:
        try:
            request = connection.recv()
        except (EOFError, OSError):
            return
        if request is None:
            return
        number, reference, pickled_args = request
        try:
            function = _resolve(reference)  # first: the arguments may be of the function's module
            reply = (number, True, function(*pickle.loads(pickled_args)))
        except BaseException as error:  # noqa: BLE001 - every failure goes back to the cart
            reply = (number, False, _portable(error))
        try:
            connection.send(reply)
        except Exception as error:  # noqa: BLE001 - a result that does not pickle
            connection.send((number, False, WorkerProcessError(
                f"the result of {reference} could not be sent back: {error}")))


def _portable(error: BaseException) -> BaseException:
    """``error`` if it pickles, else a WorkerProcessError with its text and traceback."""
    try:
        pickle.dumps(error)
        return error
    except Exception:  # noqa: BLE001
        text = "".join(traceback.format_exception(error))
        return WorkerProcessError(f"{type(error).__name__}: {error}\n{text}")


class ProcessWorker:
    """One worker process (started at the first call) and the two threads that talk to it."""

    def __init__(self, name: str = "ladder-worker") -> None:
        self.name = name
        self._lock = threading.Lock()
        self._numbers = itertools.count(1)
        self._outbox: queue.SimpleQueue[_Call | None] = queue.SimpleQueue()
        self._pending: dict[int, _Call] = {}
        self._process: multiprocessing.process.BaseProcess | None = None
        self._connection: Connection | None = None
        self._sender: threading.Thread | None = None
        self._stopped = False
        #: Calls completed (a result or an exception from the function), for diagnostics.
        self.completed = 0

    def submit(self, function: FunctionReference, args: tuple[Any, ...],
               done: Callable[[bool, Any], None]) -> None:
        """Queue ``function(*args)``; ``done(ok, value)`` is called from the receiving thread."""
        with self._lock:
            if self._stopped:
                raise WorkerProcessError(f"{self.name}: stopped")
            self._ensure_started()
            self._outbox.put(_Call(next(self._numbers), function, args, done))

    def _ensure_started(self) -> None:
        if self._process is not None and self._process.is_alive():
            return
        if self._sender is not None:
            self._outbox.put(None)  # the dead worker's sender ends
        context = multiprocessing.get_context(START_METHOD)
        ours, theirs = context.Pipe()
        process = context.Process(target=_serve, args=(theirs,), name=self.name, daemon=True)
        process.start()
        theirs.close()
        self._process, self._connection = process, ours
        self._outbox = queue.SimpleQueue()
        self._sender = threading.Thread(target=self._send_calls, args=(ours, self._outbox, process),
                                        name=f"{self.name}-send", daemon=True)
        receiver = threading.Thread(target=self._receive_results, args=(ours, process),
                                    name=f"{self.name}-receive", daemon=True)
        self._sender.start()
        receiver.start()
        logger.debug("%s: worker process %s started (%s)", self.name, process.pid, START_METHOD)

    def _send_calls(self, connection: Connection, outbox: queue.SimpleQueue[_Call | None],
                    process: multiprocessing.process.BaseProcess) -> None:
        while True:
            call = outbox.get()
            if call is None:
                try:
                    connection.send(None)
                except (OSError, ValueError):
                    pass
                return
            with self._lock:
                self._pending[call.number] = call
            try:
                pickled_args = pickle.dumps(call.args)
            except Exception as error:  # noqa: BLE001 - arguments that do not pickle
                self._fail(call.number, WorkerProcessError(
                    f"the arguments of {call.function} could not be sent to the worker process: {error}"))
                continue
            try:
                connection.send((call.number, call.function, pickled_args))
            except (OSError, ValueError) as error:  # the worker is gone
                process.join(1.0)  # so the call says how it ended, as the receiver's sweep does
                reason = (f"died (exit code {process.exitcode})" if process.exitcode is not None
                          else f"is gone ({error})")
                self._fail(call.number, WorkerProcessError(
                    f"{self.name}: the worker process {reason} before the call ended"))
                return

    def _receive_results(self, connection: Connection, process: multiprocessing.process.BaseProcess) -> None:
        while True:
            try:
                number, ok, value = connection.recv()
            except (EOFError, OSError):
                break
            except Exception as error:  # noqa: BLE001 - a result that does not unpickle here
                logger.error("%s: a result could not be read: %s", self.name, error)
                continue
            self.completed += 1
            call = self._take(number)
            if call is not None:
                call.done(ok, value)
        process.join(1.0)
        with self._lock:
            failed = list(self._pending)
            stopped = self._stopped
        reason = "stopped" if stopped else f"died (exit code {process.exitcode})"
        if failed and not stopped:
            logger.warning("%s: the worker process %s %s with %d call(s) unfinished", self.name, process.pid,
                           reason, len(failed))
        for number in failed:
            self._fail(number, WorkerProcessError(f"{self.name}: the worker process {reason} before the call ended"))

    def _take(self, number: int) -> _Call | None:
        with self._lock:
            return self._pending.pop(number, None)

    def _fail(self, number: int, error: Exception) -> None:
        call = self._take(number)
        if call is not None:
            call.done(False, error)

    @property
    def pid(self) -> int | None:
        """The worker process's id while it runs, else None."""
        process = self._process
        return process.pid if process is not None and process.is_alive() else None

    def stop(self, timeout_s: float) -> None:
        """Ask the worker to end after its current call; kill it if it has not within ``timeout_s``."""
        with self._lock:
            self._stopped = True
            process, sender = self._process, self._sender
        if process is None or sender is None:
            return
        self._outbox.put(None)
        sender.join(timeout_s)
        process.join(timeout_s)
        if process.is_alive():
            logger.warning("%s: the worker process %s still runs a call at stop: killed", self.name, process.pid)
            process.kill()
            process.join(1.0)
        if self._connection is not None:
            self._connection.close()
