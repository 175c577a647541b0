"""The project's own test support: processes that say "ready", network namespaces, the time factor.

Tests import it as ``tests.support`` (pytest puts the repository on ``sys.path``: the
``pythonpath`` setting in pyproject.toml); tests cannot import each other under
``--import-mode=importlib``, so what several need lives here.

- :func:`start_ready_process` starts a command (usually a Python peer: a simulated drive) and
  returns once it has printed its ready line, with its output kept for the failure message.
- :func:`private_network_namespace` makes a network namespace of its own with multicast routed
  on loopback, so ``udp_multicast`` CAN buses in several processes reach each other and nothing
  else. Processes are started inside it; as root a function can also run inside it on a thread
  of this process (:meth:`NetworkNamespace.call_inside`), so the test itself can hold a bus there.
- :func:`multicast_bus_settings` is the ``udp_multicast`` bus that works inside such a namespace.

Deadlines are multiplied by :func:`time_factor` (``LADDER_TEST_TIME_FACTOR``), which the
software-emulated VM stage sets because Python runs ~18x slower there.
"""

from __future__ import annotations

import ctypes
import os
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, TypeVar

from drivers.canbus import CanBusSettings

#: The IPv4 multicast group and port ``udp_multicast`` buses use in tests.
MULTICAST_GROUP = "239.74.163.2"
MULTICAST_PORT = 43113

#: The Python interpreter of this process, for starting peers in the same environment.
PYTHON = sys.executable

ResultT = TypeVar("ResultT")

_CLONE_NEWNET = 0x40000000
_NAMESPACE_SETUP = (
    "ip link set lo up && ip link set lo multicast on && ip route add 224.0.0.0/4 dev lo"
)


class PeerProcessError(RuntimeError):
    """A peer process exited or stayed silent before saying what was awaited."""


class NamespaceUnavailable(RuntimeError):
    """A private network namespace cannot be made here; the message says why."""


def time_factor() -> float:
    """How much longer than on a normal host deadlines should be (``LADDER_TEST_TIME_FACTOR``)."""
    text = os.environ.get("LADDER_TEST_TIME_FACTOR", "1")
    try:
        factor = float(text)
    except ValueError:
        raise ValueError(f"LADDER_TEST_TIME_FACTOR must be a number, got {text!r}") from None
    if factor <= 0:
        raise ValueError(f"LADDER_TEST_TIME_FACTOR must be positive, got {text!r}")
    return factor


def multicast_bus_settings(port: int = MULTICAST_PORT, **settings: Any) -> CanBusSettings:
    """Settings for a ``udp_multicast`` bus on the test group (use inside a private namespace)."""
    options = {"port": port, **settings.pop("options", {})}
    return CanBusSettings(
        interface="udp_multicast", channel=MULTICAST_GROUP, options=options, **settings
    )


class ReadyProcess:
    """A started process whose output (stdout and stderr merged) is read line by line."""

    def __init__(self, argv: Sequence[str], popen: subprocess.Popen[str], name: str) -> None:
        self.argv = list(argv)
        self.name = name
        self.popen = popen
        self._lines: list[str] = []
        self._changed = threading.Condition()
        self._output_ended = False
        self._reader = threading.Thread(
            target=self._read_output, name=f"output of {name}", daemon=True
        )
        self._reader.start()

    def _read_output(self) -> None:
        assert self.popen.stdout is not None
        for line in self.popen.stdout:
            with self._changed:
                self._lines.append(line.rstrip("\n"))
                self._changed.notify_all()
        with self._changed:
            self._output_ended = True
            self._changed.notify_all()

    @property
    def pid(self) -> int:
        """The process id."""
        return self.popen.pid

    @property
    def returncode(self) -> int | None:
        """The exit status, or None while it runs."""
        return self.popen.poll()

    @property
    def lines(self) -> list[str]:
        """Every line printed so far."""
        with self._changed:
            return list(self._lines)

    def output(self) -> str:
        """Everything printed so far, as one text."""
        return "\n".join(self.lines)

    def wait_for_line(
        self, wanted: str | Callable[[str], bool], timeout: float = 30.0, *, start: int = 0
    ) -> str:
        """Return the first line from index ``start`` on that matches ``wanted``.

        ``wanted`` is a predicate, or a text: a line equal to it or starting with it and a space.
        ``timeout`` (seconds) is multiplied by :func:`time_factor`. Raises
        :class:`PeerProcessError` with the output so far when the process ends or time runs out.
        """
        if isinstance(wanted, str):
            text = wanted

            def matches(line: str) -> bool:
                return line.strip() == text or line.startswith(text + " ")

            description = repr(text)
        else:
            matches = wanted
            description = getattr(wanted, "__name__", "a matching line")
        deadline = time.monotonic() + timeout * time_factor()
        with self._changed:
            index = start
            while True:
                for line in self._lines[index:]:
                    if matches(line):
                        return line
                index = len(self._lines)
                if self._output_ended:
                    break
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    break
                self._changed.wait(remaining)
        status = self.popen.poll()
        if status is None and self._output_ended:
            try:  # its output closed: it is exiting, wait for the status
                status = self.popen.wait(5)
            except subprocess.TimeoutExpired:
                pass
        why = "timed out" if status is None else f"exited with status {status}"
        raise PeerProcessError(
            f"{self.name} {why} before printing {description}; its output:\n{self.output()}"
        )

    def stop(self, timeout: float = 5.0) -> int:
        """End the process (SIGTERM, then SIGKILL after ``timeout`` s) and return its status."""
        if self.popen.poll() is None:
            self.popen.terminate()
            try:
                self.popen.wait(timeout * time_factor())
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait()
        self._reader.join(timeout)
        if self.popen.stdin is not None:
            self.popen.stdin.close()
        return self.popen.returncode

    def wait(self, timeout: float = 30.0) -> int:
        """Wait for the process to exit by itself; raises :class:`PeerProcessError` if not."""
        try:
            status = self.popen.wait(timeout * time_factor())
        except subprocess.TimeoutExpired:
            raise PeerProcessError(
                f"{self.name} did not exit within {timeout} s; its output:\n{self.output()}"
            ) from None
        self._reader.join(timeout)
        return status

    def __enter__(self) -> ReadyProcess:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.stop()


def start_ready_process(
    argv: Sequence[str],
    *,
    ready: str | Callable[[str], bool] | None = "ready",
    timeout: float = 30.0,
    env: Mapping[str, str] | None = None,
    cwd: str | os.PathLike[str] | None = None,
    name: str | None = None,
    stdin: int | None = subprocess.DEVNULL,
) -> ReadyProcess:
    """Start ``argv`` and wait until it prints ``ready`` (see :meth:`ReadyProcess.wait_for_line`).

    ``env`` is added to this process's environment (with ``PYTHONUNBUFFERED=1`` so a Python
    peer's lines arrive at once). ``ready=None`` returns without waiting. On a failure to get
    ready the process is stopped and :class:`PeerProcessError` carries its output.
    """
    environment = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
    popen = subprocess.Popen(
        list(argv),
        stdin=stdin,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=environment,
        cwd=cwd,
    )
    process = ReadyProcess(argv, popen, name or os.path.basename(argv[0]))
    if ready is not None:
        try:
            process.wait_for_line(ready, timeout)
        except BaseException:
            process.stop()
            raise
    return process


def python_process(
    code: str, *args: str, **options: Any
) -> ReadyProcess:
    """Run Python ``code`` (``python -c``) with ``args`` in this interpreter; see
    :func:`start_ready_process` for ``options``."""
    options.setdefault("name", "python peer")
    return start_ready_process([PYTHON, "-c", code, *args], **options)


class NetworkNamespace:
    """A private network namespace with loopback up and multicast routed on it.

    It lives as long as a small holder process (and anything started inside). Use
    :func:`private_network_namespace` to make one.
    """

    def __init__(self, holder: ReadyProcess, user_namespace: bool) -> None:
        self._holder = holder
        self._user_namespace = user_namespace
        self.pid = holder.pid

    def command(self, argv: Sequence[str]) -> list[str]:
        """``argv`` wrapped so that it runs inside this namespace."""
        enter = ["nsenter", f"--target={self.pid}", "--net"]
        if self._user_namespace:
            enter += ["--user", "--preserve-credentials"]
        return [*enter, "--", *argv]

    def start_ready_process(self, argv: Sequence[str], **options: Any) -> ReadyProcess:
        """:func:`start_ready_process` inside this namespace."""
        options.setdefault("name", os.path.basename(argv[0]))
        return start_ready_process(self.command(argv), **options)

    def python_process(self, code: str, *args: str, **options: Any) -> ReadyProcess:
        """:func:`python_process` inside this namespace."""
        options.setdefault("name", "python peer")
        return self.start_ready_process([PYTHON, "-c", code, *args], **options)

    def run(self, argv: Sequence[str], **options: Any) -> subprocess.CompletedProcess[str]:
        """``subprocess.run`` inside this namespace (text output captured unless told)."""
        options.setdefault("capture_output", True)
        options.setdefault("text", True)
        options.setdefault("timeout", 30 * time_factor())
        return subprocess.run(self.command(argv), **options)

    def call_inside(
        self, function: Callable[..., ResultT], *args: Any, **kwargs: Any
    ) -> ResultT:
        """Call ``function`` on a new thread of this process that has joined the namespace.

        Sockets it creates (a ``udp_multicast`` bus) stay in the namespace and work from any
        thread afterwards; the caller's own thread never changes namespace. Needs root (the
        namespace was made without a user namespace); raises :class:`NamespaceUnavailable`.
        """
        if self._user_namespace:
            raise NamespaceUnavailable(
                "call_inside needs root: this namespace lives in a user namespace, which a "
                "thread of a running Python process cannot join; start a process inside instead"
            )
        outcome: dict[str, Any] = {}

        def run_inside() -> None:
            try:
                _join_network_namespace(self.pid)
                outcome["result"] = function(*args, **kwargs)
            except BaseException as error:  # handed to the caller below
                outcome["error"] = error

        worker = threading.Thread(target=run_inside, name="inside network namespace")
        worker.start()
        worker.join()
        if "error" in outcome:
            raise outcome["error"]
        return outcome["result"]

    def close(self) -> None:
        """Let the holder go; the namespace ends when nothing else is inside."""
        if self._holder.popen.stdin is not None:
            self._holder.popen.stdin.close()
        try:
            self._holder.popen.wait(5 * time_factor())
        except subprocess.TimeoutExpired:
            self._holder.stop()
        self._holder.stop()

    def __enter__(self) -> NetworkNamespace:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


def _join_network_namespace(pid: int) -> None:
    libc = ctypes.CDLL(None, use_errno=True)
    descriptor = os.open(f"/proc/{pid}/ns/net", os.O_RDONLY)
    try:
        if libc.setns(descriptor, _CLONE_NEWNET) != 0:
            number = ctypes.get_errno()
            raise NamespaceUnavailable(
                f"cannot join the network namespace of process {pid}: {os.strerror(number)}"
            )
    finally:
        os.close(descriptor)


def network_namespace_problem() -> str | None:
    """Why :func:`private_network_namespace` cannot work here, or None if it should."""
    if not sys.platform.startswith("linux"):
        return f"network namespaces need Linux, this is {sys.platform}"
    missing = [tool for tool in ("unshare", "nsenter", "ip") if shutil.which(tool) is None]
    if missing:
        return (
            f"missing {', '.join(missing)} (Debian packages util-linux and iproute2: "
            "`sudo apt-get install util-linux iproute2`)"
        )
    return None


def private_network_namespace(timeout: float = 10.0) -> NetworkNamespace:
    """Make a :class:`NetworkNamespace` (root: a plain one; others: inside a user namespace).

    Raises :class:`NamespaceUnavailable` saying why when this machine cannot make one.
    """
    problem = network_namespace_problem()
    if problem:
        raise NamespaceUnavailable(problem)
    user_namespace = os.geteuid() != 0
    unshare = ["unshare", "--net"]
    if user_namespace:
        unshare += ["--user", "--map-root-user"]
    argv = [*unshare, "--", "sh", "-c", f"{_NAMESPACE_SETUP} && echo ready && exec cat >/dev/null"]
    try:
        holder = start_ready_process(
            argv, timeout=timeout, stdin=subprocess.PIPE, name="network namespace holder"
        )
    except PeerProcessError as error:
        raise NamespaceUnavailable(
            f"could not make a private network namespace with `{' '.join(unshare)}`"
            f"{'' if not user_namespace else ' (unprivileged user namespaces may be disabled)'}: "
            f"{error}"
        ) from None
    return NetworkNamespace(holder, user_namespace)


def inet_sockets_of(pid: int) -> set[int]:
    """Inodes of the TCP and UDP sockets (IPv4 and IPv6) process ``pid`` holds open: a process
    with none can be reached over no network port."""
    inodes = set()
    for name in os.listdir(f"/proc/{pid}/fd"):
        try:
            target = os.readlink(f"/proc/{pid}/fd/{name}")
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(int(target[len("socket:["):-1]))
    inet = set()
    for table in ("tcp", "tcp6", "udp", "udp6"):
        try:
            lines = Path(f"/proc/{pid}/net/{table}").read_text().splitlines()[1:]
        except OSError:
            continue
        inet |= {int(line.split()[9]) for line in lines}
    return inodes & inet
