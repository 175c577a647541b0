"""Running the ``ladder`` command as a user would: a subprocess, its output, its exit code."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

REPO = Path(__file__).resolve().parents[2]
CONFIGS = REPO / "carts" / "configs"


class LadderResult:
    """A finished ``ladder`` command: exit code, output, and its --summary-json when asked for."""

    def __init__(self, completed: subprocess.CompletedProcess[str], summary_path: Path | None) -> None:
        self.returncode = completed.returncode
        self.stdout = completed.stdout
        self.stderr = completed.stderr
        self.summary: dict[str, Any] | None = None
        if summary_path is not None and summary_path.exists():
            self.summary = json.loads(summary_path.read_text())

    def __repr__(self) -> str:
        return f"exit {self.returncode}\n--- stdout\n{self.stdout[-3000:]}\n--- stderr\n{self.stderr[-3000:]}"


@pytest.fixture
def ladder(tmp_path: Path):
    """``ladder(*arguments, summary=True)``: run the command to its end (60 s at most)."""

    def run(*arguments: str, summary: bool = False, timeout: float = 60.0) -> LadderResult:
        summary_path = tmp_path / "summary.json" if summary else None
        extra = ["--summary-json", str(summary_path)] if summary_path else []
        completed = subprocess.run(
            [sys.executable, "-m", "ladder", *arguments, *extra],
            cwd=REPO, capture_output=True, text=True, timeout=timeout,
        )
        return LadderResult(completed, summary_path)

    return run
