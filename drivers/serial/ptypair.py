"""A linked pair of pseudo-terminals (made by socat), so a driver and a simulator can each open a path.

``os.openpty()`` gives a path for one end only; RTU servers and serial drivers both open a path,
so the simulators run on a socat pair: ``socat pty,raw,echo=0,link=A pty,raw,echo=0,link=B``.
Killing socat makes both ports vanish (the driver sees a vanished device); starting it again on
the same link paths brings them back.
"""

from __future__ import annotations

import logging
import os
import shutil
import subprocess
import time
from pathlib import Path

logger = logging.getLogger("ladder.drivers.serial.ptypair")


class PtyPairError(RuntimeError):
    """socat is missing or did not make the pair in time."""


class PtyPair:
    """Two linked pty paths, ``driver_end`` and ``device_end``."""

    def __init__(self, directory: str | os.PathLike[str], name: str = "tty") -> None:
        directory = Path(directory)
        self.driver_end = str(directory / f"{name}-driver")
        self.device_end = str(directory / f"{name}-device")
        self._process: subprocess.Popen[bytes] | None = None

    def start(self, timeout_s: float = 5.0) -> PtyPair:
        """Start socat and return once both paths exist."""
        socat = shutil.which("socat")
        if socat is None:
            raise PtyPairError("socat not found (Debian package socat; tools/_setup.sh installs it)")
        self._process = subprocess.Popen(
            [
                socat,
                # perm=0600: the pair is this user's alone (a pty may default to group tty, 0620)
                f"pty,raw,echo=0,perm=0600,link={self.driver_end}",
                f"pty,raw,echo=0,perm=0600,link={self.device_end}",
            ],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            start_new_session=True,  # a Ctrl-C at the terminal does not take the ports away first
        )
        deadline = time.monotonic() + timeout_s
        while not (os.path.exists(self.driver_end) and os.path.exists(self.device_end)):
            if self._process.poll() is not None:
                error = self._process.stderr.read().decode(errors="replace") if self._process.stderr else ""
                raise PtyPairError(f"socat exited with {self._process.returncode}: {error.strip()}")
            if time.monotonic() > deadline:
                self.stop()
                raise PtyPairError(f"socat made no pty pair within {timeout_s} s")
            time.sleep(0.005)  # polling for a path to appear: there is no event for it
        return self

    @property
    def running(self) -> bool:
        """True while socat runs."""
        return self._process is not None and self._process.poll() is None

    def stop(self, timeout_s: float = 5.0) -> None:
        """Kill socat; both paths vanish. Idempotent."""
        process, self._process = self._process, None
        if process is None:
            return
        process.terminate()
        try:
            process.wait(timeout_s)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(timeout_s)
        if process.stderr:
            process.stderr.close()
        for path in (self.driver_end, self.device_end):
            try:
                os.unlink(path)
            except FileNotFoundError:
                pass

    def __enter__(self) -> PtyPair:
        return self.start()

    def __exit__(self, *exc_info: object) -> None:
        self.stop()
