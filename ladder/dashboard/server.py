"""The dashboard's web server: the page, its live WebSocket stream, field writes and /metrics.

It runs on a thread of its own with its own asyncio loop, so nothing it does runs on a loop
thread. One sampler reads the host a few times a second while at least one page is connected,
encodes the sample once, and offers the same text to every page; a page still receiving the
previous sample skips this one rather than queueing. While no page is open it only reads the
plotted fields, twice a second, into a :class:`~ladder.dashboard.snapshot.History` of the last
five minutes, so a page opens with its plots drawn (the cost, a few attribute reads, is below
what ``benchmarks/bench_dashboard.py`` can tell from noise).

The page arrives with the host's current state in it (a ``<script type="application/json">``
block the page renders before its stream opens), so its first paint has the loops, the fields,
the devices and the plots' history. The stream's first message (``hello``) carries the same.

It answers only its own origin (``ladder.dashboard.access``: Host and Origin checked, 403
otherwise), closes connections that send no complete request within ``IDLE_TIMEOUT_S``, holds
at most ``MAX_PAGES`` live pages, and answers every malformed write with a 400 naming the
problem.
"""

from __future__ import annotations

import asyncio
import codecs
import collections
import json
import logging
import math
import os
import secrets
import tempfile
import threading
import time
from collections.abc import Iterable, Mapping
from importlib import resources
from pathlib import Path
from typing import Any

from aiohttp import WSCloseCode, web
from prometheus_client.exposition import choose_encoder

from ladder.dashboard.access import AccessRules, OriginError
from ladder.dashboard.metrics import HostCollector, ToastCounter, make_registry
from ladder.dashboard.snapshot import (
    DiagnosticsReader,
    History,
    describe_host,
    describe_toast,
    field_values,
    plain_value,
    plotted_fields,
    sample_host,
)
from ladder.errors import HostStateError, LadderError
from ladder.fields import FieldKind, fields_of
from ladder.toasts import Toast

logger = logging.getLogger("ladder.dashboard")

TOKEN_HEADER = "X-Ladder-Token"
_STATIC = {
    "/dashboard.js": ("dashboard.js", "text/javascript"),
    "/dashboard.css": ("dashboard.css", "text/css"),
}
_SEND_TIMEOUT_S = 5.0
#: A connection that has sent no complete request head for this long (a half-open or slowloris
#: client), or sits idle between requests for this long, is closed.
IDLE_TIMEOUT_S = 10.0
#: A write's body must arrive within this many seconds of its head.
BODY_TIMEOUT_S = 10.0
#: Largest write body accepted; ``{"value": ...}`` needs far less.
MAX_BODY_BYTES = 64 * 1024
#: Live pages (WebSocket streams) served at once; more are refused with 503.
MAX_PAGES = 32
#: Writes (and token checks) a connection, a token and all refused requests together may make a
#: second; past it the answer is 429. Refused writes count too, so guessing tokens is as slow.
WRITES_PER_SECOND = 50
_WRITE_SHAPE = '{"value": 1.5}'
#: Where index.html receives the host's current state.
_STATE_MARK = b'<script id="initial-state" type="application/json"></script>'


class DashboardError(LadderError, OSError):
    """The dashboard could not start (the message names the address and the cause).

    An ``OSError`` too, since most causes are the socket's (a busy port, an address not here).
    """


def token_directory(environ: Mapping[str, str] = os.environ) -> Path:
    """Where a service keeps its token file: systemd's RuntimeDirectory= or StateDirectory=,
    else ``$XDG_RUNTIME_DIR/ladder``, else ``~/.local/state/ladder``."""
    for variable in ("RUNTIME_DIRECTORY", "STATE_DIRECTORY"):
        if environ.get(variable):
            return Path(environ[variable].split(":")[0])
    if environ.get("XDG_RUNTIME_DIR"):
        return Path(environ["XDG_RUNTIME_DIR"]) / "ladder"
    return Path.home() / ".local" / "state" / "ladder"


def _encode(message: dict[str, Any]) -> str:
    return json.dumps(message, separators=(",", ":"), allow_nan=False)


def embedded_json(message: dict[str, Any]) -> str:
    """``message`` as JSON that can sit inside an HTML ``<script>`` element whatever its strings hold.

    ``<``, ``>`` and ``&`` are written as JSON escapes, so no ``</script>`` or ``<!--`` can end
    or change the element; the text parses back to the same data.
    """
    return _encode(message).replace("<", "\\u003c").replace(">", "\\u003e").replace("&", "\\u0026")


def _resolve(future: asyncio.Future[None]) -> None:
    if not future.done():
        future.set_result(None)


def format_address(host: str, port: int) -> str:
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"


class _Page:
    """One connected page and whether a send to it is still in flight."""

    __slots__ = ("socket", "sending", "skipped", "send_lock")

    def __init__(self, socket: web.WebSocketResponse) -> None:
        self.socket = socket
        self.sending = False
        self.skipped = 0
        self.send_lock = asyncio.Lock()  # samples and toasts go out whole, one after the other


class DashboardServer:
    """A running dashboard: ``url``, ``token`` (needed for writes), ``stop()``."""

    def __init__(
        self,
        host: Any,
        address: tuple[str, int],
        *,
        token: str | None = None,
        sample_interval_s: float = 0.25,
        allowed_origins: Iterable[str] = (),
        history_s: float = 300.0,
        history_interval_s: float = 0.5,
    ) -> None:
        bind_host, port = address
        if not isinstance(bind_host, str) or not bind_host:
            raise DashboardError(
                f"dashboard: bind address {bind_host!r} is not a host; give one such as 127.0.0.1 "
                "(0.0.0.0 to listen on every interface)"
            )
        if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
            raise DashboardError(f"dashboard: port {port!r} is not a port number (0-65535)")
        if not sample_interval_s > 0:
            raise DashboardError(f"dashboard: sample_interval_s must be > 0, got {sample_interval_s!r}")
        if not history_interval_s > 0:
            raise DashboardError(f"dashboard: history_interval_s must be > 0, got {history_interval_s!r}")
        if not history_s >= 0:
            raise DashboardError(f"dashboard: history_s must be >= 0, got {history_s!r}")
        try:
            plotted = plotted_fields(host.cart_class)
        except ValueError as error:
            raise DashboardError(f"dashboard: {error}") from None
        if token is not None and not token:
            raise DashboardError("dashboard: an empty token would let anyone write; pass None for a new one")
        if isinstance(allowed_origins, str):
            allowed_origins = [allowed_origins]
        try:
            self.access = AccessRules(bind_host, allowed_origins)
        except OriginError as error:
            raise DashboardError(f"dashboard: allowed {error}") from None
        self.host = host
        self.bind_host = bind_host
        self.requested_port = port
        self.port: int | None = None
        self.token = token if token is not None else secrets.token_urlsafe(18)
        self.sample_interval_s = sample_interval_s
        self.history_interval_s = history_interval_s
        self.fields = fields_of(host.cart_class)
        self.plotted = plotted
        shortest = min(sample_interval_s, history_interval_s)
        self.history = History(
            [field.name for field in plotted], history_s, math.ceil(history_s / shortest) + 2
        )
        self._fields_by_name = {field.name: field for field in self.fields}
        self._diagnostics = DiagnosticsReader()
        self.toast_counter = ToastCounter()
        self._pages: set[_Page] = set()
        self._pages_connecting = 0
        self._refusals_logged: set[str] = set()
        self._write_rate = RateLimit(WRITES_PER_SECOND)
        self._registry = make_registry(
            HostCollector(host, self.toast_counter, self._diagnostics, self._pages)
        )
        self._static = {
            route: (resources.files("ladder.dashboard").joinpath(name).read_bytes(), kind)
            for route, (name, kind) in _STATIC.items()
        }
        self._index_page = resources.files("ladder.dashboard").joinpath("index.html").read_bytes()
        if _STATE_MARK not in self._index_page:
            raise DashboardError("dashboard: index.html has no initial-state element")
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._start_error: BaseException | None = None
        self._stop_requested: asyncio.Event | None = None
        self._sampler: asyncio.Task[None] | None = None
        self._page_joined: asyncio.Future[None] | None = None  # resolved when a page opens
        self._unsubscribe: Any = None
        self._stop_lock = threading.Lock()
        self._stopped = False
        self.samples_sent = 0
        self.history_samples = 0
        self.token_file: Path | None = None

    @property
    def url(self) -> str:
        """Where the page is, with the real port once bound."""
        port = self.port if self.port is not None else self.requested_port
        return f"http://{format_address(self.bind_host, port)}/"

    def write_token_file(self, directory: str | os.PathLike[str] | None = None) -> Path:
        """Write ``token`` to ``dashboard-PORT.token`` only this user can read (mode 0600).

        ``directory`` defaults to :func:`token_directory`. ``stop()`` removes the file. For
        services, whose output goes to a journal other users read. Raises ``OSError``.
        """
        folder = Path(directory) if directory is not None else token_directory()
        folder.mkdir(mode=0o700, parents=True, exist_ok=True)
        path = folder / f"dashboard-{self.port if self.port is not None else self.requested_port}.token"
        descriptor, temporary = tempfile.mkstemp(dir=folder, prefix=".dashboard-token-")  # mode 0600
        try:
            with os.fdopen(descriptor, "w", encoding="utf-8") as file:
                file.write(self.token + "\n")
            os.replace(temporary, path)
        except BaseException:
            os.unlink(temporary)
            raise
        self.token_file = path
        return path

    @property
    def clients(self) -> int:
        """How many pages are connected."""
        return len(self._pages)

    def start(self, timeout_s: float = 10.0) -> None:
        """Bind and start serving; returns once the socket listens. Raises DashboardError."""
        self._thread = threading.Thread(target=self._serve, name="ladder-dashboard", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout_s):
            self.stop()
            raise DashboardError(
                f"dashboard: did not start listening on {format_address(self.bind_host, self.requested_port)} "
                f"within {timeout_s:g} s"
            )
        if self._start_error is not None:
            self._stopped = True
            raise DashboardError(
                f"dashboard: cannot listen on {format_address(self.bind_host, self.requested_port)}: "
                f"{self._start_error}"
            ) from self._start_error
        for toast in self.host.toasts.recent():
            self.toast_counter.add(toast)
        self._unsubscribe = self.host.toasts.subscribe(self._toast_arrived)
        logger.info("dashboard serving %s", self.url)

    def stop(self, timeout_s: float = 5.0) -> None:
        """Close the pages and the socket; bounded by ``timeout_s``. Idempotent."""
        with self._stop_lock:
            if self._stopped:
                return
            self._stopped = True
        if self._unsubscribe is not None:
            self._unsubscribe()
        if self.token_file is not None:
            try:
                self.token_file.unlink()
            except OSError as error:
                logger.warning("dashboard: could not remove its token file %s: %s", self.token_file, error)
        loop, requested = self._loop, self._stop_requested
        if loop is not None and requested is not None:
            try:
                loop.call_soon_threadsafe(requested.set)
            except RuntimeError:
                pass  # the loop has already closed
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                logger.error("dashboard did not stop within %.1f s", timeout_s)
        logger.info("dashboard stopped")

    # --- the server thread ---

    def _serve(self) -> None:
        loop = asyncio.new_event_loop()
        self._loop = loop
        runner: web.AppRunner | None = None
        try:
            self._stop_requested = asyncio.Event()
            runner = loop.run_until_complete(self._listen())
        except BaseException as error:
            self._start_error = error
            if runner is not None:
                loop.run_until_complete(runner.cleanup())
            loop.close()
            self._ready.set()
            return
        self._ready.set()
        try:
            loop.run_until_complete(self._stop_requested.wait())
            loop.run_until_complete(self._close(runner))
        except Exception:
            logger.exception("dashboard server failed")
        finally:
            loop.close()

    async def _listen(self) -> web.AppRunner:
        app = web.Application(
            middlewares=[self._unexpected_errors, self._own_origin_only],
            client_max_size=MAX_BODY_BYTES,
        )
        app.router.add_get("/", self._index)
        app.router.add_get("/dashboard.js", self._static_file)
        app.router.add_get("/dashboard.css", self._static_file)
        app.router.add_get("/ws", self._websocket)
        app.router.add_get("/api/state", self._state)
        app.router.add_post("/api/fields/{name}", self._write_field)
        app.router.add_post("/api/token", self._check_token)
        app.router.add_get("/metrics", self._metrics)
        runner = web.AppRunner(
            app, handle_signals=False, access_log=None, shutdown_timeout=1.0,
            keepalive_timeout=IDLE_TIMEOUT_S,
        )
        await runner.setup()
        try:
            site = web.TCPSite(runner, self.bind_host, self.requested_port)
            await site.start()
        except BaseException:
            await runner.cleanup()
            raise
        self.port = runner.addresses[0][1]
        self._sampler = asyncio.get_running_loop().create_task(self._sample())
        return runner

    async def _close(self, runner: web.AppRunner) -> None:
        if self._sampler is not None:
            self._sampler.cancel()
            await asyncio.gather(self._sampler, return_exceptions=True)
        await asyncio.gather(
            *(page.socket.close(code=WSCloseCode.GOING_AWAY, message=b"dashboard stopping")
              for page in list(self._pages)),
            return_exceptions=True,
        )
        await runner.cleanup()

    @web.middleware
    async def _unexpected_errors(self, request: web.Request, handler: Any) -> web.StreamResponse:
        """A handler's bug is logged with its traceback and answered 500 with JSON, never silently."""
        try:
            return await handler(request)
        except web.HTTPException:
            raise
        except Exception:
            logger.exception("dashboard: %s %s from %s failed", request.method, request.path, request.remote)
            return _refuse(500, "the dashboard failed on this request; the cart's log has the details")

    @web.middleware
    async def _own_origin_only(self, request: web.Request, handler: Any) -> web.StreamResponse:
        """403 for a foreign Host (DNS rebinding) and for a WebSocket or write from a foreign page."""
        host = request.headers.get("Host")
        refusal = self.access.host_refusal(host)
        if refusal is None and (request.method != "GET" or request.path == "/ws"):
            refusal = self.access.origin_refusal(request.headers.get("Origin"), host)
        if refusal is None:
            return await handler(request)
        self._log_refusal(f"{request.method} {request.path} from {request.remote} refused: {refusal}")
        return _refuse(403, refusal)

    def _log_refusal(self, text: str) -> None:
        # A hostile page may retry forever: each distinct refusal is a warning once, then debug.
        if text in self._refusals_logged or len(self._refusals_logged) >= 100:
            logger.debug("dashboard: %s", text)
            return
        self._refusals_logged.add(text)
        logger.warning("dashboard: %s", text)

    async def _static_file(self, request: web.Request) -> web.Response:
        body, kind = self._static[request.path]
        return web.Response(body=body, content_type=kind, charset="utf-8",
                            headers={"Cache-Control": "no-cache"})

    async def _index(self, _request: web.Request) -> web.Response:
        """The page, with the host's current state in it for its first paint."""
        page = self._index_page
        try:
            state = embedded_json(self._hello())
        except Exception:
            logger.exception("dashboard: reading the host for the page failed; the page waits for its stream")
        else:
            page = page.replace(_STATE_MARK, _STATE_MARK.replace(b"></", b">" + state.encode() + b"</"), 1)
        return web.Response(body=page, content_type="text/html", charset="utf-8",
                            headers={"Cache-Control": "no-store"})

    def _hello(self) -> dict[str, Any]:
        hello = describe_host(self.host)
        hello["type"] = "hello"
        hello["toasts"] = [describe_toast(toast) for toast in self.host.toasts.recent()]
        hello["sample"] = sample_host(self.host, self.fields, self._diagnostics)
        hello["history"] = self.history.message()
        return hello

    async def _state(self, _request: web.Request) -> web.Response:
        return web.json_response(self._hello(), dumps=_encode)

    async def _websocket(self, request: web.Request) -> web.StreamResponse:
        if len(self._pages) + self._pages_connecting >= MAX_PAGES:
            self._log_refusal(f"live page from {request.remote} refused: {MAX_PAGES} pages are connected")
            return _refuse(503, f"{MAX_PAGES} pages are connected already; close one and retry")
        socket = web.WebSocketResponse(heartbeat=20.0, max_msg_size=65536, timeout=1.0)
        self._pages_connecting += 1
        try:
            await socket.prepare(request)
            page = _Page(socket)
            await socket.send_str(_encode(self._hello()))
        except ConnectionError:
            logger.debug("dashboard: page from %s left during its handshake", request.remote)
            return socket
        finally:
            self._pages_connecting -= 1
        self._pages.add(page)
        logger.debug("dashboard: page connected from %s (%d connected)", request.remote, len(self._pages))
        if self._page_joined is not None:
            _resolve(self._page_joined)  # the sampler goes from the history rate to the live rate now
        try:
            async for _message in socket:
                pass  # the page only listens; writes come as POST requests
        finally:
            self._pages.discard(page)
            logger.debug("dashboard: page from %s left (%d connected)", request.remote, len(self._pages))
        return socket

    async def _sample(self) -> None:
        """While a page is open: whole samples at ``sample_interval_s``, sent to every page.
        Otherwise only the plotted fields, into the history, at ``history_interval_s``."""
        loop = asyncio.get_running_loop()
        next_time = loop.time()
        while True:
            watched = bool(self._pages)
            try:
                if watched:
                    sample = sample_host(self.host, self.fields, self._diagnostics)
                    if sample["running"]:
                        self._record_history(sample["time"], sample["fields"])
                    text = _encode(sample)
                elif self.host.running and self.host.cart is not None:
                    self._record_history(time.time(), field_values(self.host, self.plotted))
            except Exception:
                logger.exception("dashboard: reading the host failed")
            else:
                if watched:
                    self._offer(text)
                    self.samples_sent += 1
            next_time += self.sample_interval_s if watched else self.history_interval_s
            now = loop.time()
            if next_time < now:
                next_time = now  # fell behind (a long pause): keep the rate, drop the backlog
            if watched:
                await asyncio.sleep(next_time - now)
                continue
            # as asyncio.sleep, but a page opening ends it early (see _websocket)
            waker = self._page_joined = loop.create_future()
            timer = loop.call_later(next_time - now, _resolve, waker)
            await waker
            timer.cancel()
            if self._pages:
                next_time = loop.time()  # a page opened: its live samples start now

    def _record_history(self, time_s: float, values: Mapping[str, Any]) -> None:
        self.history.record(time_s, values)
        self.history_samples += 1

    def _offer(self, text: str) -> None:
        for page in list(self._pages):
            if page.sending:
                page.skipped += 1
                continue
            page.sending = True
            asyncio.get_running_loop().create_task(self._send(page, text))

    async def _send(self, page: _Page, text: str) -> None:
        try:
            async with page.send_lock:
                await asyncio.wait_for(page.socket.send_str(text), _SEND_TIMEOUT_S)
        except (ConnectionError, RuntimeError, asyncio.TimeoutError) as error:
            if isinstance(error, asyncio.TimeoutError):
                logger.info("dashboard: dropping a page that stopped receiving (no progress in %g s)",
                            _SEND_TIMEOUT_S)
            else:  # the page left while a message was on its way: an ordinary leave
                logger.debug("dashboard: page left while a message was sent (%s)", type(error).__name__)
            self._pages.discard(page)
            await page.socket.close()
        finally:
            page.sending = False

    def _toast_arrived(self, toast: Toast) -> None:
        """Toast subscriber: runs on the toast dispatcher's thread."""
        self.toast_counter.add(toast)
        loop = self._loop
        if loop is None or not self._pages:
            return
        text = _encode({"type": "toast", **describe_toast(toast)})
        try:
            loop.call_soon_threadsafe(self._push_toast, text)
        except RuntimeError:
            pass  # the server has stopped

    def _push_toast(self, text: str) -> None:
        for page in list(self._pages):
            asyncio.get_running_loop().create_task(self._send_toast(page, text))

    async def _send_toast(self, page: _Page, text: str) -> None:
        try:
            async with page.send_lock:
                await asyncio.wait_for(page.socket.send_str(text), _SEND_TIMEOUT_S)
        except (ConnectionError, RuntimeError, asyncio.TimeoutError):
            self._pages.discard(page)

    async def _metrics(self, request: web.Request) -> web.Response:
        # OpenMetrics when the scraper asks for it (Prometheus does), else the text format 0.0.4
        encode, content_type = choose_encoder(request.headers.get("Accept", ""))
        return web.Response(body=encode(self._registry), headers={"Content-Type": content_type})

    # --- writes ---

    def _token_refusal(self, request: web.Request) -> tuple[int, str] | None:
        """Why a write request may not write (status, message), or None when its token is right.

        Each request counts against the rate of its connection and of the token it gave (and, when
        refused, of all refused requests): past :data:`WRITES_PER_SECOND` it is a 429.
        """
        supplied = request.headers.get(TOKEN_HEADER, "")
        if not supplied:
            authorization = request.headers.get("Authorization", "")
            if authorization.lower().startswith("bearer "):
                supplied = authorization[7:].strip()
        refusal: tuple[int, str] | None = None
        if not supplied:
            refusal = 401, "read-only: writing a field needs the token the ladder command printed at start"
        elif not secrets.compare_digest(supplied.encode(), self.token.encode()):
            refusal = 403, "wrong token: use the one the ladder command printed at start"
        now = time.monotonic()
        peer = request.transport.get_extra_info("peername") if request.transport is not None else None
        keys = [("connection", str(peer)), ("token", supplied)] + ([("refused", "")] if refusal else [])
        if not all([self._write_rate.allow(key, now) for key in keys]):  # every bucket charged
            return 429, (f"too many writes: at most {WRITES_PER_SECOND} a second per connection and per "
                         "token; nothing was written")
        return refusal

    async def _check_token(self, request: web.Request) -> web.Response:
        """Whether the request's token may write: 200 ``{"write": true}``, else as a write is refused."""
        refusal = self._token_refusal(request)
        if refusal is not None:
            status, message = refusal
            self._log_refusal(f"token check from {request.remote} refused: {message}")
            return _refuse(status, message)
        return web.json_response({"write": True})

    async def _write_field(self, request: web.Request) -> web.Response:
        refusal = self._token_refusal(request)
        if refusal is not None:
            status, message = refusal
            self._log_refusal(f"write to {request.match_info['name']!r} from {request.remote} refused: {message}")
            return _refuse(status, message)
        name = request.match_info["name"]
        field = self._fields_by_name.get(name)
        cart_name = self.host.cart_class.__name__
        if field is None:
            return _refuse(404, f"cart {cart_name} has no field {name!r}")
        if field.kind is not FieldKind.UPPER_IO:
            return _refuse(
                403, f"field {name!r} is {field.kind.value}: only upper_io fields can be written"
            )
        try:
            raw = await self._read_body(request, name)
            value = _value_in_body(raw, request.charset, name)
            write = self.host.write_field(name, value, source="dashboard", parse_text=True)
        except _BadBody as problem:
            return _refuse(problem.status, str(problem))
        except HostStateError as error:
            return _refuse(409, str(error))
        except (ValueError, TypeError, ArithmeticError) as error:
            message = str(error) or type(error).__name__
            return _refuse(400, message if repr(name) in message else f"field {name!r}: {message}")
        written = time.time()  # samples taken from now on read the new value
        logger.info("dashboard: cart %s field %s set to %r (was %r)", cart_name, name, write.value, write.previous)
        return web.json_response(
            {"field": name, "value": plain_value(write.value), "previous": plain_value(write.previous),
             "time": written},
            dumps=_encode,
        )


    async def _read_body(self, request: web.Request, name: str) -> bytes:
        if request.content_length is not None and request.content_length > MAX_BODY_BYTES:
            raise _BadBody(413, f"field {name!r}: the request body is over {MAX_BODY_BYTES} bytes")
        try:
            return await asyncio.wait_for(request.read(), BODY_TIMEOUT_S)
        except web.HTTPRequestEntityTooLarge:
            raise _BadBody(413, f"field {name!r}: the request body is over {MAX_BODY_BYTES} bytes") from None
        except asyncio.TimeoutError:
            raise _BadBody(408, f"field {name!r}: the request body did not arrive within {BODY_TIMEOUT_S:g} s") from None


class RateLimit:
    """At most ``per_second`` events a second for each key, in bursts of up to as many (a token
    bucket per key); keeps at most ``max_keys`` keys, forgetting the least recently used."""

    def __init__(self, per_second: float, max_keys: int = 1024) -> None:
        self.per_second = per_second
        self.max_keys = max_keys
        self._buckets: collections.OrderedDict[Any, tuple[float, float]] = collections.OrderedDict()

    def allow(self, key: Any, now: float) -> bool:
        """Count one event for ``key`` at ``now`` (monotonic seconds); False past the rate."""
        level, since = self._buckets.pop(key, (self.per_second, now))
        level = min(self.per_second, level + (now - since) * self.per_second)
        allowed = level >= 1.0
        self._buckets[key] = (level - 1.0 if allowed else level, now)
        while len(self._buckets) > self.max_keys:
            self._buckets.popitem(last=False)
        return allowed


class _BadBody(Exception):
    """A write's body that cannot be read as ``{"value": ...}``: the HTTP status and why."""

    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = status


def _value_in_body(raw: bytes, charset: str | None, name: str) -> Any:
    """The ``value`` of a ``{"value": ...}`` JSON body; raises :class:`_BadBody` naming the problem."""
    where = f"field {name!r}: the request body"
    if charset is not None:
        try:
            known = codecs.lookup(charset).name
        except LookupError:
            raise _BadBody(400, f"{where} declares charset {charset!r}, which is unknown; send UTF-8 JSON") from None
        if known not in ("utf-8", "ascii"):
            raise _BadBody(400, f"{where} declares charset {charset!r}; JSON is sent as UTF-8")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as error:
        raise _BadBody(400, f"{where} is not UTF-8 text (byte {error.start})") from None

    def refuse_constant(literal: str) -> Any:
        raise _BadBody(400, f"{where} has {literal}, which is not a JSON number; send a finite number")

    def finite(literal: str) -> float:
        number = float(literal)
        if not math.isfinite(number):
            raise _BadBody(400, f"{where} has {literal}, a number too large for a float")
        return number

    try:
        body = json.loads(text, parse_constant=refuse_constant, parse_float=finite)
    except RecursionError:
        raise _BadBody(400, f"{where} is nested too deeply; send {_WRITE_SHAPE}") from None
    except ValueError as error:  # JSONDecodeError, or an integer of too many digits
        raise _BadBody(400, f"{where} must be JSON like {_WRITE_SHAPE} ({error})") from None
    if not isinstance(body, dict):
        raise _BadBody(400, f"{where} must be a JSON object like {_WRITE_SHAPE}, got {_json_kind(body)}")
    if "value" not in body:
        raise _BadBody(400, f'{where} has no "value": send {_WRITE_SHAPE}')
    extra = sorted(key for key in body if key != "value")
    if extra:
        raise _BadBody(400, f"{where} has unexpected keys {', '.join(map(repr, extra))}; send {_WRITE_SHAPE}")
    value = body["value"]
    if isinstance(value, (dict, list)):
        raise _BadBody(400, f"field {name!r}: expected a single value, got {_json_kind(value)}")
    return value


def _json_kind(value: Any) -> str:
    if isinstance(value, dict):
        return "an object"
    if isinstance(value, list):
        return "an array"
    if isinstance(value, str):
        return "a string"
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "a boolean"
    return "a number"


def _refuse(status: int, message: str) -> web.Response:
    return web.json_response({"error": message}, status=status)


def start_dashboard(
    host: Any,
    address: tuple[str, int],
    *,
    token: str | None = None,
    sample_interval_s: float = 0.25,
    allowed_origins: Iterable[str] = (),
    history_s: float = 300.0,
    history_interval_s: float = 0.5,
) -> DashboardServer:
    """Serve the dashboard of ``host`` on exactly ``address`` (port 0: any free port).

    Returns at once with the server listening in the background: ``url`` has the real port,
    ``token`` is what a page needs to write upper_io fields (a fresh random one unless given),
    ``stop()`` ends it. ``allowed_origins`` (``https://cart.example``) are pages besides the
    dashboard's own address that may stream and write, e.g. through a reverse proxy. Pages get
    a sample every ``sample_interval_s``; the plotted fields' last ``history_s`` seconds are kept,
    read every ``history_interval_s`` while no page is open. Raises :class:`DashboardError` when
    the address cannot be bound, an origin is malformed, or the cart's ``dashboard_plots`` names
    a field that cannot be plotted.
    """
    server = DashboardServer(
        host, address, token=token, sample_interval_s=sample_interval_s, allowed_origins=allowed_origins,
        history_s=history_s, history_interval_s=history_interval_s,
    )
    server.start()
    return server
