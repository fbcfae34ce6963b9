"""The local web page's HTTP server, in the controller's process, on its own threads.

Why it cannot delay a poll or a relay write:
- The control loop only publishes a snapshot (one reference swap, guidelube.hmi.snapshot)
  and drains the command queue it already drains for MQTT; it never waits for this server
  and takes no lock that a request holds.
- Connections live on one thread (_Reactor, a selectors loop) as buffers, not threads:
  slow and idle clients hold no thread, every request has a deadline from its first byte,
  and the caps (all clients, one address) close the oldest connection with no request
  being worked on rather than refuse a new one. /api/state (encoded once per snapshot)
  and the static files are answered there; what reads the database or waits for the loop
  goes to a few worker threads. HTTP/1.1 keep-alive, TCP_NODELAY.
- Before anything is served, the Host must be one the page is served under (421
  otherwise: DNS rebinding), and a POST's Origin this server (403).
- Its failures are its own: a request that raises is logged and answered 500; a server
  that cannot bind or load its certificate logs, raises the `hmi_unavailable` alarm and
  leaves the controller running without a page.

Commands are checked by the MQTT part's parser (guidelube.mqtt.commands.parse_command: the
same models, the same limits) and go through the controller's one command path
(CommandQueue.call, drained by the loop like the MQTT link's commands); the request waits
for the loop's reply, bounded, on a worker thread.
"""

from __future__ import annotations

import ipaddress
import json
import logging
import queue
import selectors
import socket
import ssl
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from http import HTTPStatus
from pathlib import Path
from typing import Any
from urllib.parse import SplitResult, parse_qs

from guidelube.hmi import pages
from guidelube.hmi.assets import CSS, JS
from guidelube.hmi.auth import COOKIE, Auth, Session
from guidelube.hmi.history import HistoryReader, oil_summary
from guidelube.hmi.snapshot import SnapshotBox, thaw

log = logging.getLogger("guidelube.hmi")

MAX_FORM_BYTES = 4096
SECURITY_HEADERS = (
    ("Content-Security-Policy",
     "default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' data:; "
     "connect-src 'self'; form-action 'self'; frame-ancestors 'none'; base-uri 'none'"),
    ("X-Content-Type-Options", "nosniff"),
    ("X-Frame-Options", "DENY"),
    ("Referrer-Policy", "same-origin"),
    ("Cache-Control", "no-store"),
)


# -- commands ------------------------------------------------------------------------
class CommandGateway:
    """From an HTTP body to the controller's one command path and back.

    The body is checked exactly as an MQTT payload is (guidelube.mqtt.commands
    parse_command: size, UTF-8, JSON object, the command's model, the machine), then handed
    to the loop with CommandQueue.call, which waits for its reply (or withdraws it, not
    run, when the loop does not take it in time). The reply is the one shape of every
    command: {"ok": true, "result": {...}} or {"ok": false, "error": "..."}.
    """

    def __init__(self, commands: Any, *, machine: str, max_bytes: int,
                 reply_timeout_s: float) -> None:
        self.commands = commands
        self.machine = machine
        self.max_bytes = max_bytes
        self.reply_timeout_s = reply_timeout_s

    def submit(self, name: str, body: bytes) -> tuple[int, dict[str, Any]]:
        from guidelube.mqtt.commands import CommandRefused, parse_command

        try:
            args = parse_command(name, body, machine=self.machine, max_bytes=self.max_bytes)
        except CommandRefused as exc:
            return 400, {"ok": False, "error": str(exc)}
        if self.commands is None:
            return 503, {"ok": False, "error": "this box accepts no commands"}
        reply = self.commands.call(name, args, machine=self.machine,
                                   timeout_s=self.reply_timeout_s)
        if reply.get("ok"):
            return 200, reply
        error = str(reply.get("error", ""))
        if error.startswith("busy"):
            return 503, reply
        if error.startswith(("not run:", "taken by the controller")):
            return 504, reply
        return 409, reply  # the controller refused it: nothing changed


# -- the application -----------------------------------------------------------------
class AlarmCache:
    """The active alarms as the page shows them, read from the database at most once per
    `ttl_s` (and at once when the snapshot's alarm codes change or a command ran), so that
    /api/state can be answered without a query."""

    def __init__(self, history: HistoryReader, ttl_s: float,
                 monotonic: Callable[[], float] = time.monotonic) -> None:
        self.history = history
        self.ttl_s = ttl_s
        self._now = monotonic
        self._cached: tuple[float, Any, list[dict[str, Any]]] | None = None

    def _codes(self, snap: Any) -> Any:
        return snap.get("alarm_codes") if snap is not None else None

    def fresh(self, snap: Any) -> bool:
        c = self._cached
        return (c is not None and self._now() - c[0] < self.ttl_s
                and c[1] == self._codes(snap))

    def read(self, snap: Any) -> list[dict[str, Any]]:
        c = self._cached
        if c is not None and self.fresh(snap):
            return c[2]
        try:
            alarms = self.history.active_alarms()
        except Exception as exc:  # a database not yet created, locked for long...
            log.debug("alarms not read: %s", exc)
            alarms = []
        self._cached = (self._now(), self._codes(snap), alarms)  # one reference swap
        return alarms

    def invalidate(self) -> None:
        self._cached = None


@dataclass
class HmiContext:
    box: SnapshotBox
    auth: Auth
    history: HistoryReader
    gateway: CommandGateway
    machine: str
    poll_period_s: float
    ordinary_oil_ml: float
    lube_max_s: float
    tls: bool
    request_timeout_s: float
    hosts: frozenset[str] = frozenset({"127.0.0.1", "localhost", "::1"})
    any_ip_host: bool = False
    alarms: AlarmCache = field(init=False)
    _state: tuple[Any, Any, bytes] | None = field(default=None, init=False)

    def __post_init__(self) -> None:
        self.alarms = AlarmCache(self.history, min(1.0, self.poll_period_s))

    @property
    def every_ms(self) -> int:
        # live views refresh at most at the poll rate (and not faster than once a second)
        return int(max(1.0, self.poll_period_s) * 1000)

    def host_allowed(self, name: str) -> bool:
        name = name.rstrip(".")
        if name in self.hosts:
            return True
        if not self.any_ip_host:
            return False
        try:
            ipaddress.ip_address(name)
        except ValueError:
            return False
        return True

    def state_body(self, snap: Any, alarms: list[dict[str, Any]]) -> bytes:
        """/api/state's JSON, encoded once per snapshot and alarm list (the loop publishes
        a new snapshot each poll; between two, every client gets the same bytes)."""
        c = self._state
        if c is not None and c[0] is snap and c[1] is alarms:
            return c[2]
        doc = thaw(snap)
        doc["alarms"] = alarms
        body = json.dumps(doc, allow_nan=False, default=str).encode("utf-8")
        self._state = (snap, alarms, body)
        return body


class _Headers(dict[str, str]):
    """A request's headers by lower-case name (the one value of each: a repeated Host,
    Content-Length or Cookie is refused by the parser)."""

    def get(self, key: str, default: Any = None) -> Any:
        return dict.get(self, key.lower(), default)


@dataclass
class Request:
    method: str
    target: str
    version: str
    headers: _Headers
    body: bytes
    client: tuple[str, int]
    host: str  # the Host header as sent, lower case ("" when an HTTP/1.0 client sent none)


@dataclass
class Response:
    status: int
    headers: list[tuple[str, str]]
    body: bytes
    version: str = "HTTP/1.1"  # the request's (HTTP/1.0 keep-alive is said so)
    head_only: bool = False  # a HEAD: the headers of the GET, no body


class _Exchange:
    """One request turned into one Response (the page's routes); built per request."""

    def __init__(self, ctx: HmiContext, req: Request) -> None:
        self._ctx = ctx
        self.req = req
        self.command = req.method
        self.path = req.target
        self.headers = req.headers
        self.client_address = req.client
        self.response: Response | None = None

    # -- helpers ----------------------------------------------------------------------
    @property
    def ctx(self) -> HmiContext:
        return self._ctx

    def _send(self, status: int, body: bytes, ctype: str,
              headers: tuple[tuple[str, str], ...] = ()) -> None:
        self.response = Response(status, [("Content-Type", ctype), *headers], body)

    def _html(self, status: int, text: str, headers: tuple[tuple[str, str], ...] = ()) -> None:
        self._send(status, text.encode("utf-8"), "text/html; charset=utf-8", headers)

    def _json(self, status: int, doc: Any, headers: tuple[tuple[str, str], ...] = ()) -> None:
        body = json.dumps(doc, allow_nan=False, default=str).encode("utf-8")
        self._send(status, body, "application/json", headers)

    def _redirect(self, to: str, headers: tuple[tuple[str, str], ...] = ()) -> None:
        self._send(303, b"", "text/plain", (("Location", to),) + headers)

    def _cookie(self, name: str) -> str | None:
        for part in self.headers.get("Cookie", "").split(";"):
            k, _, v = part.strip().partition("=")
            if k == name:
                return v
        return None

    def _session(self) -> Session | None:
        return self.ctx.auth.session(self._cookie(COOKIE), self.req.host)

    def _cookie_header(self, value: str, max_age: int | None = None) -> tuple[str, str]:
        parts = [f"{COOKIE}={value}", "Path=/", "HttpOnly", "SameSite=Strict"]
        if self.ctx.tls:
            parts.append("Secure")
        if max_age is not None:
            parts.append(f"Max-Age={max_age}")
        return ("Set-Cookie", "; ".join(parts))

    def _same_origin(self) -> bool:
        """A browser names the page a POST comes from; it must be this server. A client
        that sends no Origin (a script, not a browser) still needs the tokens."""
        origin = self.headers.get("Origin")
        if origin is None:
            return True
        host = self.headers.get("Host", "")
        scheme = "https" if self.ctx.tls else "http"
        return bool(host) and origin == f"{scheme}://{host}"

    def _body(self, limit: int) -> bytes | None:
        # the connection read exactly Content-Length bytes (and refused a missing, bad or
        # too large one, chunked bodies too, before reading any)
        if len(self.req.body) > limit:
            self._json(413, {"ok": False, "error": f"body larger than {limit} bytes"})
            return None
        return self.req.body

    def _page(self, title: str, path: str, body: str, session: Session | None,
              status: int = 200) -> None:
        self._html(status, pages.layout(title, path, body, machine=self.ctx.machine,
                                        logged_in=session is not None,
                                        csrf=session.csrf if session else ""))

    def _alarms(self) -> list[dict[str, Any]]:
        return self.ctx.alarms.read(self.ctx.box.latest())

    # -- GET ----------------------------------------------------------------------------
    def do_HEAD(self) -> None:
        self.do_GET()

    def do_GET(self) -> None:
        url = _STATE_URL if self.path == "/api/state" else _split_target(self.path)
        path = url.path
        ctx = self.ctx
        snap = ctx.box.latest()
        if path == "/static/app.css":
            self._send(200, CSS.encode(), "text/css; charset=utf-8")
        elif path == "/static/app.js":
            self._send(200, JS.encode(), "text/javascript; charset=utf-8")
        elif path == "/":
            inner = pages.now_fragment(snap, self._alarms())
            self._page("Now", "/", pages.live("/now/fragment", ctx.every_ms, inner),
                       self._session())
        elif path == "/now/fragment":
            self._html(200, pages.now_fragment(snap, self._alarms()))
        elif path == "/api/state":
            if snap is None:
                self._json(503, {"ok": False, "error": "the controller has not polled yet"})
                return
            self._send(200, ctx.state_body(snap, self._alarms()), "application/json")
        elif path == "/history":
            self._history(snap)
        elif path in ("/actions", "/commissioning", "/commissioning/fragment"):
            session = self._session()
            if session is None:
                if path.endswith("/fragment"):
                    self._json(401, {"ok": False, "error": "login needed"})
                else:
                    self._redirect(f"/login?next={path}")
                return
            if path == "/actions":
                self._page("Actions", path, pages.actions_body(
                    snap, self._alarms(), session.csrf, ctx.lube_max_s), session)
            elif path == "/commissioning":
                self._page("Commissioning", path, pages.commissioning_body(
                    snap, session.csrf, ctx.lube_max_s, ctx.every_ms), session)
            else:
                self._html(200, pages.io_fragment(snap))
        elif path == "/login":
            q = parse_qs(url.query)
            nxt = _local_path(q.get("next", ["/"])[0])
            self._page("Log in", "/login", pages.login_body(
                ctx.auth.login_token(), nxt, enabled=ctx.auth.enabled), self._session())
        else:
            self._html(404, pages.layout("Not found", path, "<p>No such page.</p>",
                                         machine=ctx.machine, logged_in=False))

    def _history(self, snap: Any) -> None:
        ctx = self.ctx
        now = snap["time"] if snap is not None else time.time()
        trace = ctx.box.trace()
        try:
            cycles = ctx.history.cycles(20)
            counters = ctx.history.counters()
            reservoir = ctx.history.reservoir()
            oil = ctx.history.oil_since(trace[0][0]) if trace else []
            shadow, curve = ctx.history.shadow(now), ctx.history.shadow_curve(now)
        except Exception as exc:
            log.debug("history not read: %s", exc)
            cycles, counters, reservoir, oil, shadow, curve = [], {}, {}, [], None, []
        from guidelube.state import local_day

        rows = oil_summary(counters, local_day(now), ctx.ordinary_oil_ml)
        body = pages.history_body(rows, cycles, pages.chart_svg(trace, oil), reservoir,
                                  shadow, pages.shadow_chart_svg(curve))
        self._page("History", "/history", body, self._session())

    # -- POST ---------------------------------------------------------------------------
    def do_POST(self) -> None:
        path = _split_target(self.path).path
        if not self._same_origin():
            self._json(403, {"ok": False, "error": "cross-site request refused"})
            return
        if path == "/login":
            self._login()
        elif path == "/logout":
            self._logout()
        elif path.startswith("/api/cmd/"):
            self._command(path[len("/api/cmd/"):])
        else:
            self._json(404, {"ok": False, "error": "no such endpoint"})

    def _form(self) -> dict[str, str] | None:
        body = self._body(MAX_FORM_BYTES)
        if body is None:
            return None
        try:
            q = parse_qs(body.decode("utf-8"), max_num_fields=10)
        except (UnicodeDecodeError, ValueError):
            self._json(400, {"ok": False, "error": "not a form"})
            return None
        return {k: v[0] for k, v in q.items()}

    def _login(self) -> None:
        ctx = self.ctx
        client = self.client_address[0]
        if not ctx.auth.enabled:
            self._page("Log in", "/login", pages.login_body("", "/", enabled=False), None,
                       status=403)
            return
        wait = ctx.auth.retry_after_s(client)
        if wait > 0:
            self._page("Log in", "/login", pages.login_body(
                ctx.auth.login_token(), "/",
                f"Too many failed logins: try again in {wait:.0f} s."), None, status=429)
            return
        form = self._form()
        if form is None:
            return
        nxt = _local_path(form.get("next", "/"))
        if not ctx.auth.login_token_ok(form.get("token", "")):
            self._page("Log in", "/login", pages.login_body(
                ctx.auth.login_token(), nxt, "The login form expired: try again."), None,
                status=403)
            return
        session = ctx.auth.login(client, form.get("password", ""), self._cookie(COOKIE),
                                 host=self.req.host)
        if session is None:
            log.warning("web page: failed login from %s", client)
            self._page("Log in", "/login", pages.login_body(
                ctx.auth.login_token(), nxt, "Wrong password."), None, status=401)
            return
        log.info("web page: operator logged in from %s", client)
        self._redirect(nxt, (self._cookie_header(session.sid),))

    def _logout(self) -> None:
        session = self._session()
        form = self._form()
        if form is None:
            return
        if session is not None:
            if not self.ctx.auth.csrf_ok(session, form.get("csrf")):
                self._json(403, {"ok": False, "error": "CSRF token missing or wrong"})
                return
            self.ctx.auth.logout(session.sid)
        self._redirect("/", (self._cookie_header("", max_age=0),))

    def _command(self, name: str) -> None:
        session = self._session()
        if session is None:
            self._json(401, {"ok": False, "error": "login needed"})
            return
        if not self.ctx.auth.csrf_ok(session, self.headers.get("X-CSRF-Token")):
            self._json(403, {"ok": False, "error": "CSRF token missing or wrong"})
            return
        ctype = self.headers.get("Content-Type", "").split(";")[0].strip().lower()
        if ctype != "application/json":
            self._json(415, {"ok": False, "error": "the body must be application/json"})
            return
        body = self._body(self.ctx.gateway.max_bytes)
        if body is None:
            return
        status, doc = self.ctx.gateway.submit(name, body)
        self.ctx.alarms.invalidate()  # an alarm-ack shows at the next read, not a second on
        log.info("web page: command %s from %s: %s", name, self.client_address[0],
                 "ok" if doc.get("ok") else doc.get("error"))
        self._json(status, doc)


def _local_path(p: str) -> str:
    """Only one of this server's pages may follow a login: no open redirect, and nothing
    of the request's own text in a Location header."""
    return p if p in {href for href, _ in pages.PAGES} else "/"


# -- the connections ------------------------------------------------------------------
MAX_HEAD_BYTES = 16 * 1024
SWITCH_INTERVAL_S = 0.0005
_REASONS = {s.value: s.phrase for s in HTTPStatus}
_SECURITY = "".join(f"{k}: {v}\r\n" for k, v in SECURITY_HEADERS).encode("latin-1")
# served by the connection thread itself: no database, no waiting (see _Reactor)
_INLINE_PATHS = frozenset({"/api/state", "/static/app.css", "/static/app.js"})
_SINGLE_HEADERS = frozenset({"host", "content-length", "cookie", "transfer-encoding"})


_HEADS: dict[tuple[Any, ...], bytes] = {}  # the encoded heads of the common answers


def encode_response(resp: Response, *, version: str, keep: bool, head: bool) -> bytes:
    key = (resp.status, tuple(resp.headers), len(resp.body), version, keep)
    head_bytes = _HEADS.get(key)
    if head_bytes is None:
        lines = [f"HTTP/1.1 {resp.status} {_REASONS.get(resp.status, '')}\r\n"
                 f"Server: guidelube\r\nContent-Length: {len(resp.body)}\r\n"]
        for k, v in resp.headers:
            lines.append(f"{k}: {v}\r\n")
        if not keep:
            lines.append("Connection: close\r\n")
        elif version == "HTTP/1.0":
            lines.append("Connection: keep-alive\r\n")
        head_bytes = "".join(lines).encode("latin-1") + _SECURITY + b"\r\n"
        if not any(k == "Set-Cookie" for k, _ in resp.headers):
            if len(_HEADS) >= 256:
                _HEADS.clear()
            _HEADS[key] = head_bytes
    return head_bytes if head else head_bytes + resp.body


class _BadRequest(Exception):
    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = status


def _split_target(target: str) -> SplitResult:
    """An origin-form request target (the parser refused every other form) as its path and
    query. Not urlsplit: that reads `//name/...` as a host and raises on `//[x`, and the
    path a client asked for is the path, whatever it looks like."""
    rest, _, _fragment = target.partition("#")
    path, _, query = rest.partition("?")
    return SplitResult("", "", path, query, "")


_STATE_URL = _split_target("/api/state")


def _host_name(host: str) -> str:
    """The name or address of a Host header, without its port and brackets; a Host that is
    not `name`, `name:port`, `[v6]` or `[v6]:port` comes back whole (and matches none)."""
    if host.startswith("["):
        inside, sep, after = host[1:].partition("]")
        if sep and (not after or (after[0] == ":" and after[1:].isdigit())):
            return inside
        return host
    if host.count(":") == 1:
        name, _, port = host.partition(":")
        return name if port.isdigit() else host
    return host


class _Conn:
    """One client connection as the reactor keeps it: what has arrived, what is to go."""

    __slots__ = ("sock", "addr", "inbuf", "out", "deadline", "opened", "busy", "keep",
                 "handshaking", "events", "closed", "served", "half_closed")

    def __init__(self, sock: socket.socket, addr: tuple[str, int], deadline: float,
                 now: float) -> None:
        self.sock = sock
        self.addr = addr
        self.inbuf = bytearray()
        self.out = memoryview(b"")
        self.deadline = deadline
        self.opened = now
        self.busy = False  # a request of it is being worked on (or its answer sent)
        self.keep = True
        self.handshaking = False
        self.events = 0
        self.closed = False
        self.served = 0  # requests answered on it
        self.half_closed = False  # the client shut its side: answer, then close


class _Reactor:
    """The web page's connections on one thread (selectors): accepting, reading requests,
    sending answers, deadlines. A connection costs a buffer, not a thread, so slow and idle
    clients cannot use up the page's threads:

    - A request (headers and body) must arrive within `request_timeout_s` of its first byte
      (a connection's first request: of the connection), its answer be taken within the
      same time, and an idle keep-alive connection ends after `keep_alive_s`; the deadlines
      are checked every 0.1 s, and a connection past its own is closed without an answer.
    - At most `max_clients` connections, `max_connections_per_client` from one address. A
      new connection beyond either closes the oldest of those that have no request being
      worked on (idle, or a request still trickling in): a client holding connections
      loses them to a client that comes to ask something. 503 only when every one of them
      is being worked on.
    - Requests for /api/state and the static files are answered on this thread (no
      database, no waiting: the state's JSON is encoded once per snapshot); every other
      one goes to `worker_threads` threads (the History page's queries, a login's hash, a
      command's wait for the control loop) and its answer comes back here to be sent.
    - HTTP/1.1 keep-alive (HTTP/1.0 with Connection: keep-alive), TCP_NODELAY, one request
      at a time per connection (a pipelined one waits in the buffer).
    """

    def __init__(self, listener: socket.socket, ctx: HmiContext, app: Callable[[Request],
                 Response], *, max_clients: int, per_client: int, workers: int,
                 keep_alive_s: float, tls: ssl.SSLContext | None) -> None:
        self.listener = listener
        self.ctx = ctx
        self.app = app
        self.max_clients = max_clients
        self.per_client = per_client
        self.keep_alive_s = keep_alive_s
        self.tls = tls
        self.sel = selectors.DefaultSelector()
        self.conns: dict[int, _Conn] = {}
        self.by_addr: dict[str, int] = {}
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._done: deque[tuple[_Conn, Response]] = deque()
        # connections whose next (pipelined) request is already in the buffer, taken one
        # request each per pass of the loop: not by recursion from the answer before (a
        # thousand pipelined requests were a RecursionError), and not all of one client's
        # before anyone else's
        self._ready: deque[_Conn] = deque()
        self._jobs: queue.SimpleQueue[tuple[_Conn, Request] | None] = queue.SimpleQueue()
        self._stop = threading.Event()
        self.refused = 0
        self.evicted = 0
        # started when a job finds none idle, up to `workers`: a page used by one tablet
        # runs one
        self._max_workers = workers
        self._workers: list[threading.Thread] = []
        self._idle = 0
        self._idle_lock = threading.Lock()
        listener.setblocking(False)
        self.sel.register(listener, selectors.EVENT_READ, None)
        self.sel.register(self._wake_r, selectors.EVENT_READ, None)

    # -- the thread ---------------------------------------------------------------------
    def run(self) -> None:
        next_sweep = 0.0
        while not self._stop.is_set():
            events = self.sel.select(0 if self._ready else 0.1)
            for key, mask in events:
                if key.fileobj is self.listener:
                    self._accept()
                elif key.fileobj is self._wake_r:
                    self._drain_wake()
                else:
                    self._on_event(key.data, mask)
            for _ in range(len(self._ready)):
                conn = self._ready.popleft()
                if not conn.closed and not conn.busy and conn.inbuf:
                    self._on_event(conn, 0)  # 0: neither read nor write, the next request
            now = time.monotonic()
            if now >= next_sweep:
                next_sweep = now + 0.1
                for conn in [c for c in self.conns.values()
                             if (not c.busy or c.out) and c.deadline <= now]:
                    self._close(conn)  # past its deadline: no answer to half a request
        for conn in list(self.conns.values()):
            self._close(conn)
        for _ in self._workers:
            self._jobs.put(None)

    def _on_event(self, conn: _Conn, mask: int) -> None:
        try:
            if conn.handshaking:
                self._handshake(conn)
            else:
                if mask & selectors.EVENT_WRITE:
                    self._write(conn)
                if mask & selectors.EVENT_READ and not conn.closed:
                    self._read(conn)
                if not mask:
                    self._next_request(conn)
        except (OSError, ssl.SSLError) as exc:
            log.debug("web page connection from %s: %s", conn.addr[0], exc)
            self._close(conn)
        except Exception:  # a bug: this connection only, never the page
            log.warning("web page connection from %s failed", conn.addr[0], exc_info=True)
            self._close(conn)

    def stop(self) -> None:
        self._stop.set()
        self._wake()

    def close(self) -> None:
        self.sel.close()
        self._wake_r.close()
        self._wake_w.close()

    def _wake(self) -> None:
        try:
            self._wake_w.send(b"x")
        except OSError:  # full (a wake-up is pending anyway) or closed
            pass

    def _drain_wake(self) -> None:
        try:
            while self._wake_r.recv(4096):
                pass
        except OSError:
            pass
        while self._done:
            conn, resp = self._done.popleft()
            if not conn.closed:
                try:
                    self._respond(conn, resp)
                except (OSError, ssl.SSLError) as exc:
                    log.debug("web page connection from %s: %s", conn.addr[0], exc)
                    self._close(conn)

    # -- admission ----------------------------------------------------------------------
    def _accept(self) -> None:
        for _ in range(64):
            try:
                sock, addr = self.listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:  # EMFILE and the like: this one only
                log.warning("web page: accept failed: %s", exc)
                return
            if not self._admit(addr[0]):
                self.refused += 1
                try:
                    if self.tls is None:
                        sock.send(b"HTTP/1.1 503 Service Unavailable\r\nRetry-After: 1\r\n"
                                  b"Content-Length: 0\r\nConnection: close\r\n\r\n")
                except OSError:
                    pass
                sock.close()
                continue
            sock.setblocking(False)
            try:
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            except OSError:
                pass
            now = time.monotonic()
            conn = _Conn(sock, (addr[0], addr[1]), now + self.ctx.request_timeout_s, now)
            if self.tls is not None:
                try:
                    conn.sock = self.tls.wrap_socket(sock, server_side=True,
                                                     do_handshake_on_connect=False)
                except (OSError, ssl.SSLError):
                    sock.close()
                    continue
                conn.handshaking = True
            self.conns[conn.sock.fileno()] = conn
            self.by_addr[conn.addr[0]] = self.by_addr.get(conn.addr[0], 0) + 1
            self._watch(conn, selectors.EVENT_READ)

    def _admit(self, address: str) -> bool:
        """Room for one more connection from `address`, made by closing the oldest idle or
        still-arriving one when a cap is reached; False when there is none to close."""
        if self.by_addr.get(address, 0) >= self.per_client and not self._evict(address):
            return False
        return len(self.conns) < self.max_clients or self._evict(None)

    def _evict(self, address: str | None) -> bool:
        idle = [c for c in self.conns.values()
                if not c.busy and (address is None or c.addr[0] == address)]
        if not idle:
            return False
        self.evicted += 1
        self._close(min(idle, key=lambda c: c.opened))
        return True

    # -- one connection -----------------------------------------------------------------
    def _watch(self, conn: _Conn, events: int) -> None:
        if events == conn.events:
            return
        if conn.events == 0:
            self.sel.register(conn.sock, events, conn)
        elif events == 0:
            self.sel.unregister(conn.sock)
        else:
            self.sel.modify(conn.sock, events, conn)
        conn.events = events

    def _close(self, conn: _Conn) -> None:
        if conn.closed:
            return
        conn.closed = True
        if conn.events:
            try:
                self.sel.unregister(conn.sock)
            except (KeyError, ValueError):
                pass
        self.conns.pop(conn.sock.fileno(), None)
        left = self.by_addr.get(conn.addr[0], 1) - 1
        if left > 0:
            self.by_addr[conn.addr[0]] = left
        else:
            self.by_addr.pop(conn.addr[0], None)
        try:
            conn.sock.close()
        except OSError:
            pass

    def _handshake(self, conn: _Conn) -> None:
        assert isinstance(conn.sock, ssl.SSLSocket)
        try:
            conn.sock.do_handshake()
        except ssl.SSLWantReadError:
            self._watch(conn, selectors.EVENT_READ)
            return
        except ssl.SSLWantWriteError:
            self._watch(conn, selectors.EVENT_READ | selectors.EVENT_WRITE)
            return
        conn.handshaking = False
        self._watch(conn, selectors.EVENT_READ)
        self._read(conn)  # the request may have come with the handshake's last flight

    def _read(self, conn: _Conn) -> None:
        while True:
            try:
                data = conn.sock.recv(65536)
            except (BlockingIOError, ssl.SSLWantReadError, InterruptedError):
                break
            except ssl.SSLWantWriteError:
                break
            if not data:
                # the client is done sending: answer a request it completed (then close),
                # close at once otherwise
                if not conn.busy and conn.inbuf:
                    self._watch(conn, 0)
                    conn.half_closed = True
                    self._next_request(conn)
                    if not conn.busy:
                        self._close(conn)
                else:
                    self._close(conn)
                return
            if not conn.inbuf and not conn.busy and conn.served:
                # the first byte of a keep-alive connection's next request: its deadline
                # starts now (a connection's first request counts from the connection)
                conn.deadline = time.monotonic() + self.ctx.request_timeout_s
            conn.inbuf += data
            if len(conn.inbuf) > MAX_HEAD_BYTES + self.ctx.gateway.max_bytes:
                self._close(conn)
                return
            if not isinstance(conn.sock, ssl.SSLSocket) or not conn.sock.pending():
                break
        if not conn.busy:
            self._next_request(conn)

    def _next_request(self, conn: _Conn) -> None:
        """Start the request complete in conn's buffer, if there is one."""
        try:
            req = self._parse(conn)
        except _BadRequest as exc:
            conn.inbuf.clear()
            conn.keep = False
            self._respond(conn, Response(exc.status, [("Content-Type", "application/json")],
                                         json.dumps({"ok": False, "error": str(exc)}).encode()))
            return
        if req is None:
            return
        conn.busy = True
        path = req.target.partition("?")[0]
        if req.method in ("GET", "HEAD") and path in _INLINE_PATHS and (
                path != "/api/state" or self.ctx.alarms.fresh(self.ctx.box.latest())):
            self._respond(conn, self._answer(req))  # still watched for reading: no syscall
        else:
            self._watch(conn, 0)  # nothing read while it is worked on
            self._submit(conn, req)

    def _parse(self, conn: _Conn) -> Request | None:
        buf = conn.inbuf
        end = buf.find(b"\r\n\r\n")
        if end < 0:
            if len(buf) > MAX_HEAD_BYTES:
                raise _BadRequest(431, "request header larger than 16 KiB")
            return None
        if end > MAX_HEAD_BYTES:
            raise _BadRequest(431, "request header larger than 16 KiB")
        try:
            text = bytes(buf[:end]).decode("latin-1")
        except UnicodeDecodeError:  # pragma: no cover - latin-1 decodes every byte
            raise _BadRequest(400, "bad request") from None
        lines = text.split("\r\n")
        parts = lines[0].split(" ")
        if len(parts) != 3 or parts[2] not in ("HTTP/1.1", "HTTP/1.0") or not parts[1]:
            raise _BadRequest(400, "bad request line")
        method, target, version = parts
        if not target.startswith("/"):
            # origin-form only: an absolute-form target names a host of its own (which the
            # Host check would not see), `*` and authority-form are for proxies
            raise _BadRequest(400, "bad request target (a path is expected)")
        headers = _Headers()
        for line in lines[1:]:
            name, sep, value = line.partition(":")
            # no space before the colon, no folded (obsolete) continuation lines
            if not sep or not name or name[0] in " \t" or name[-1] in " \t":
                raise _BadRequest(400, "bad header line")
            name = name.lower()
            if name in headers and name in _SINGLE_HEADERS:
                raise _BadRequest(400, f"{name} given twice")
            headers[name] = value.strip()
        if "transfer-encoding" in headers:
            raise _BadRequest(411, "Content-Length needed (no chunked bodies)")
        length_text = dict.get(headers, "content-length")
        if length_text is None:
            if method == "POST":
                raise _BadRequest(411, "Content-Length needed")
            length = 0
        else:
            # ASCII digits only: str.isdigit() also accepts "\xb2" (superscript two), which
            # int() refuses; and a number of thousands of digits is over any limit before
            # int() is asked (it refuses those beyond 4300 digits)
            if not (length_text.isascii() and length_text.isdigit()):
                raise _BadRequest(400, "bad Content-Length")
            limit = (self.ctx.gateway.max_bytes if target.startswith("/api/cmd/")
                     else MAX_FORM_BYTES)
            digits = length_text.lstrip("0") or "0"
            length = int(digits) if len(digits) <= 18 else limit + 1
            if length > limit:
                raise _BadRequest(413, f"body larger than {limit} bytes")
        start = end + 4
        if len(buf) < start + length:
            return None
        body = bytes(buf[start:start + length])
        del buf[:start + length]
        host = dict.get(headers, "host")
        if not host and version == "HTTP/1.1":
            # an empty Host is no Host: it would skip the Host check (an HTTP/1.0 request
            # without one is served under the listen address's names)
            raise _BadRequest(400, "Host header needed")
        connection = dict.get(headers, "connection", "").lower()
        conn.keep = not conn.half_closed and (
            "close" not in connection if version == "HTTP/1.1" else "keep-alive" in connection)
        return Request(method, target, version, headers, body, conn.addr,
                       (host or "").lower())

    def _answer(self, req: Request) -> Response:
        try:
            resp = self.app(req)
            resp.head_only = req.method == "HEAD"
            return resp
        except Exception:
            log.warning("web page request from %s failed", req.client[0], exc_info=True)
            return Response(500, [("Content-Type", "application/json")],
                            b'{"ok": false, "error": "internal error"}')

    def _submit(self, conn: _Conn, req: Request) -> None:
        self._jobs.put((conn, req))
        with self._idle_lock:
            grow = self._idle == 0 and len(self._workers) < self._max_workers
            if grow:
                self._idle += 1  # counted idle until it takes its first job
        if grow:
            t = threading.Thread(target=self._work, name="hmi-worker", daemon=True)
            self._workers.append(t)
            t.start()

    def _work(self) -> None:
        while True:
            job = self._jobs.get()
            with self._idle_lock:
                self._idle -= 1
            if job is None:
                return
            conn, req = job
            resp = self._answer(req)
            self._done.append((conn, resp))
            self._wake()
            with self._idle_lock:
                self._idle += 1

    def _respond(self, conn: _Conn, resp: Response) -> None:
        conn.busy = True
        conn.served += 1
        if resp.status == 421:
            # a connection aimed at another host is not kept (RFC 9110 15.5.20: the client
            # may retry on another connection); it would hold one of the page's slots
            conn.keep = False
        data = encode_response(resp, version=resp.version, keep=conn.keep,
                               head=resp.head_only)
        conn.out = memoryview(data)
        conn.deadline = time.monotonic() + self.ctx.request_timeout_s
        self._write(conn)

    def _write(self, conn: _Conn) -> None:
        while conn.out:
            try:
                n = conn.sock.send(conn.out)
            except (BlockingIOError, ssl.SSLWantWriteError, InterruptedError):
                self._watch(conn, selectors.EVENT_WRITE)
                return
            except ssl.SSLWantReadError:
                self._watch(conn, selectors.EVENT_READ)
                return
            conn.out = conn.out[n:]
        if not conn.keep:
            self._close(conn)
            return
        conn.busy = False
        conn.deadline = time.monotonic() + self.keep_alive_s
        self._watch(conn, selectors.EVENT_READ)
        if conn.inbuf:  # a pipelined request is already here: the loop's next pass
            conn.deadline = time.monotonic() + self.ctx.request_timeout_s
            self._ready.append(conn)


class HmiServer:
    """The web page: `start()` binds and serves on a thread; `close()` stops (idempotent)."""

    def __init__(self, cfg: Any, ctx: HmiContext, *, config_dir: Path | None = None) -> None:
        self.cfg = cfg
        self.ctx = ctx
        self.config_dir = config_dir
        self._listener: socket.socket | None = None
        self._reactor: _Reactor | None = None
        self._thread: threading.Thread | None = None

    @property
    def address(self) -> tuple[str, int] | None:
        if self._listener is None:
            return None
        host, port = self._listener.getsockname()[:2]
        return str(host), int(port)

    def _tls(self) -> ssl.SSLContext | None:
        if self.cfg.tls is None:
            return None

        def _p(f: str) -> str:
            q = Path(f)
            return str(q if q.is_absolute() or self.config_dir is None else self.config_dir / q)

        context = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
        context.minimum_version = ssl.TLSVersion.TLSv1_2
        context.load_cert_chain(_p(self.cfg.tls.cert_file), _p(self.cfg.tls.key_file))
        return context

    def start(self) -> None:
        """Raises OSError or ssl.SSLError when it cannot serve (the caller logs it)."""
        host, port = self.cfg.host, self.cfg.port
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        tls = self._tls()
        listener = socket.create_server((host, port), family=family, backlog=128,
                                        reuse_port=False)
        self._listener = listener
        self._reactor = _Reactor(
            listener, self.ctx, lambda req: handle(self.ctx, req),
            max_clients=self.cfg.max_clients, per_client=self.cfg.max_connections_per_client,
            workers=self.cfg.worker_threads, keep_alive_s=self.cfg.keep_alive_s, tls=tls)
        # Under load the connection thread always has work, and a thread waiting for the
        # interpreter lock (the control loop, back from a Modbus read) gets it only when
        # the holder is asked to drop it: after the switch interval, 5 ms by default, and
        # a tick waits for it after each of its reads. 0.5 ms bounds that wait; it costs
        # nothing while nobody waits (no drop request is made then).
        _switch_interval(+1)
        self._thread = threading.Thread(target=self._serve, name="hmi-connections",
                                        daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        assert self._reactor is not None
        try:
            self._reactor.run()
        except Exception:
            log.exception("web page server stopped (control goes on)")

    def close(self) -> None:
        reactor, self._reactor = self._reactor, None
        if reactor is not None:
            reactor.stop()
            if self._thread is not None:
                self._thread.join(5)
            reactor.close()
            _switch_interval(-1)
        listener, self._listener = self._listener, None
        if listener is not None:
            listener.close()
        self.ctx.history.close()


_switch_lock = threading.Lock()
_switch_state = [0, 0.0]  # servers running in this process, the interval before the first


def _switch_interval(delta: int) -> None:
    """The 0.5 ms switch interval while at least one server runs; the process's own
    interval back when the last one closes (a process-wide setting, so counted)."""
    with _switch_lock:
        if delta > 0 and _switch_state[0] == 0:
            _switch_state[1] = sys.getswitchinterval()
            sys.setswitchinterval(min(_switch_state[1], SWITCH_INTERVAL_S))
        _switch_state[0] += delta
        if delta < 0 and _switch_state[0] == 0:
            sys.setswitchinterval(_switch_state[1])


def handle(ctx: HmiContext, req: Request) -> Response:
    """The page's answer to one request: a Host it is not served under is 421 before
    anything else (DNS rebinding: a page elsewhere whose name now points at the box)."""
    if req.host and not ctx.host_allowed(_host_name(req.host)):
        return Response(421, [("Content-Type", "application/json")],
                        b'{"ok": false, "error": "this page is not served under that Host"}')
    ex = _Exchange(ctx, req)
    if req.method in ("GET", "HEAD"):
        ex.do_GET()
    elif req.method == "POST":
        ex.do_POST()
    else:
        return Response(405, [("Content-Type", "application/json"), ("Allow", "GET, HEAD, POST")],
                        b'{"ok": false, "error": "method not allowed"}')
    assert ex.response is not None
    ex.response.version = req.version
    return ex.response


def make_hmi(cfg: Any, commands: Any, *, db_path: Path, config_dir: Path | None,
             on_problem: Callable[[str], None]) -> HmiServer:
    """An HmiServer for the controller's config (not started). Problems that leave the page
    read-only (no or unreadable password) go to `on_problem`."""
    from guidelube.core.control_law import ordinary_decision
    from guidelube.errors import ConfigError

    hmi = cfg.hmi
    try:
        password = hmi.resolve_password(config_dir)
    except ConfigError as exc:
        on_problem(f"login disabled: {exc}")
        password = None
    max_bytes = cfg.mqtt.max_command_bytes if cfg.mqtt is not None else 1024 * 1024
    poll = cfg.controller.poll_period_s
    hosts, any_ip = hmi.allowed_hosts()
    ctx = HmiContext(
        box=SnapshotBox(),
        auth=Auth(password, idle_s=hmi.session_idle_s,
                  failures_per_minute=hmi.login_attempts_per_minute),
        history=HistoryReader(db_path),
        gateway=CommandGateway(commands, machine=cfg.machine.machine_id, max_bytes=max_bytes,
                               reply_timeout_s=max(5.0, 4 * poll)),
        machine=cfg.machine.machine_id,
        poll_period_s=poll,
        ordinary_oil_ml=ordinary_decision(cfg.control).oil_ml,
        lube_max_s=cfg.pump.max_on_s,
        tls=hmi.tls is not None,
        request_timeout_s=hmi.request_timeout_s,
        hosts=hosts,
        any_ip_host=any_ip,
    )
    return HmiServer(hmi, ctx, config_dir=config_dir)
