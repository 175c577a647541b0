"""The web dashboard of a running host (being built; see start_dashboard)."""

from __future__ import annotations

from typing import Any


def start_dashboard(host: Any, address: tuple[str, int]) -> Any:
    """Serve the dashboard for ``host`` on ``address``; returns a handle with url, token, stop()."""
    raise NotImplementedError("the dashboard is not built yet")
