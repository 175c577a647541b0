"""The web dashboard of a running host: a live page, field writes with a token, and /metrics.

``start_dashboard(host, (bind_host, port))`` serves it in the background and returns a
:class:`DashboardServer` with ``url``, ``token`` and ``stop()``.
"""

from __future__ import annotations

from ladder.dashboard.server import TOKEN_HEADER, DashboardError, DashboardServer, start_dashboard

__all__ = ["TOKEN_HEADER", "DashboardError", "DashboardServer", "start_dashboard"]
