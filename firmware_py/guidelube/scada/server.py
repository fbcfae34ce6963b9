"""A read-only Modbus TCP server for SCADA ([scada] modbus_listen).

Served from the snapshot the web page uses (guidelube.hmi.snapshot.SnapshotBox: one
immutable document per control-loop tick, swapped by reference), plus the oil counters and
the reservoir estimate, read at most once a second from the state database through its own
read-only connection, as `guidelube status` reads them. The loop never waits for this
server: it takes no lock the loop holds and never writes.

The protocol part is small on purpose (Modbus Application Protocol v1.1b3 over TCP): MBAP
header, functions 3 (holding registers) and 4 (input registers), both answering the same
image (registers.py); every other function, writes included, is refused with exception 1
(illegal function), an address outside the table with 2, a quantity outside 1..125 with 3,
a frame with a bad protocol id or length closes the connection. At most `max_clients`
connections are served; an idle one is closed after `idle_timeout_s`. A connection beyond
`max_clients` closes the quietest one to make room: first those that have not had a request
answered (oldest first), then the one answered longest ago. Modbus has no login, so the
slots cannot be kept for the SCADA; this keeps them from whoever only holds them (four
connections that sent nothing, or a byte a minute, locked every client out for as long as
they were held)."""

from __future__ import annotations

import logging
import socket
import struct
import threading
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from guidelube.config.hmi import split_listen
from guidelube.scada import registers

log = logging.getLogger("guidelube.scada")

ILLEGAL_FUNCTION, ILLEGAL_ADDRESS, ILLEGAL_VALUE, GATEWAY_NO_RESPONSE = 1, 2, 3, 0x0B
READ_FUNCTIONS = (3, 4)
MAX_QUANTITY = 125
MAX_PDU = 253


def values_document(snapshot: Mapping[str, Any] | None, state: Mapping[str, Any],
                    now_mono: float, published_mono: float | None) -> dict[str, Any]:
    """What the register table reads: the snapshot's live values and the stored counters."""
    snap = snapshot or {}
    decision = snap.get("decision") or {}
    shadow = state.get("shadow") or {}
    period = float(snap.get("poll_period_s") or 1.0)
    fresh = published_mono is not None and now_mono - published_mono <= 3 * period + 1.0
    return {
        "online": int(bool(snapshot) and fresh),
        "mode": snap.get("mode") or state.get("mode"),
        "effective_mode": snap.get("effective_mode"),
        "phase": snap.get("phase"),
        "pump_on": snap.get("pump_on"),
        "cutting": snap.get("cutting"),
        "alarms": snap.get("alarm_codes") if snapshot else state.get("alarms"),
        "level": snap.get("level"),
        "pri_s": decision.get("pri_s"),
        "f_dry_n": snap.get("f_dry_n"),
        "i_dry_a": snap.get("i_dry_a"),
        "im_a": snap.get("im_a"),
        "oil_today_ml": state.get("oil_today_ml"),
        "oil_total_ml": state.get("oil_total_ml"),
        "cycles_total": state.get("cycles_total"),
        "reservoir_ml": state.get("reservoir_ml"),
        "refill_days": state.get("refill_days"),
        "ticks": snap.get("ticks"),
        "shadow_saving_pct": shadow.get("saving_pct") if isinstance(shadow, Mapping) else None,
    }


def stored_state(db: Path, low_ml: float | None, now: float) -> dict[str, Any]:
    """The counters `guidelube status` shows, from the state database (read-only)."""
    from guidelube.state import open_readonly, reservoir_forecast
    from guidelube.state.store import local_day

    store = open_readonly(db)
    try:
        counters = store.counters()
        total = counters.get("total", {}).get("all", {})
        today = counters.get("day", {}).get(local_day(now), {})
        forecast = reservoir_forecast(store, now, low_ml)
        return {
            "mode": store.meta("mode"),
            "alarms": sorted(a["code"] for a in store.active_alarms()),
            "oil_today_ml": float(today.get("oil_ml", 0.0)),
            "oil_total_ml": float(total.get("oil_ml", 0.0)),
            "cycles_total": int(total.get("cycles", 0)),
            "reservoir_ml": forecast.get("reservoir_ml"),
            "refill_days": forecast.get("refill_days"),
        }
    finally:
        store.close()


class ScadaServer:
    """The server; `start()` binds (OSError when it cannot), `close()` is idempotent."""

    def __init__(self, cfg: Any, snapshot: Callable[[], Mapping[str, Any] | None], db: Path,
                 *, low_ml: float | None = None, wall: Callable[[], float] = time.time,
                 mono: Callable[[], float] = time.monotonic,
                 state_every_s: float = 1.0) -> None:
        self.cfg = cfg
        self._snapshot = snapshot
        self._db = Path(db)
        self._low_ml = low_ml
        self._wall, self._mono = wall, mono
        self._state_every_s = state_every_s
        self._state: dict[str, Any] = {}
        self._state_at = -float("inf")
        self._last_snap: Any = None
        self._last_snap_mono: float | None = None
        self._lock = threading.Lock()
        self._clients = threading.BoundedSemaphore(cfg.max_clients)
        self._sock: socket.socket | None = None
        self._closed = threading.Event()
        self._threads: list[threading.Thread] = []
        # each served connection: [answered requests, when the last was answered (or the
        # connection accepted), monotonic s] (under _lock)
        self._conns: dict[socket.socket, list[float]] = {}
        self._said_at: dict[str, float] = {}  # when each kind of admission was last logged
        self._since_said: dict[str, int] = {}

    # -- the image --------------------------------------------------------------------
    def image(self) -> list[int]:
        now = self._mono()
        with self._lock:
            snap = self._snapshot()
            if snap is not self._last_snap:
                self._last_snap, self._last_snap_mono = snap, now
            if now - self._state_at >= self._state_every_s:
                try:
                    self._state = stored_state(self._db, self._low_ml, self._wall())
                except Exception as exc:  # a locked or missing database: keep the last
                    log.debug("scada: state not read: %s", exc)
                self._state_at = now
            doc = values_document(snap, self._state, now, self._last_snap_mono)
        return registers.encode(doc)

    # -- protocol ---------------------------------------------------------------------
    def answer(self, unit: int, pdu: bytes) -> bytes:
        """The response PDU to one request PDU."""
        fc = pdu[0]
        if unit not in (self.cfg.unit_id, 0, 255):
            return bytes([fc | 0x80, GATEWAY_NO_RESPONSE])
        if fc not in READ_FUNCTIONS:
            return bytes([fc | 0x80, ILLEGAL_FUNCTION])
        if len(pdu) != 5:
            return bytes([fc | 0x80, ILLEGAL_VALUE])
        start, count = struct.unpack(">HH", pdu[1:5])
        if not 1 <= count <= MAX_QUANTITY:
            return bytes([fc | 0x80, ILLEGAL_VALUE])
        if start + count > registers.SIZE:
            return bytes([fc | 0x80, ILLEGAL_ADDRESS])
        words = self.image()[start:start + count]
        return bytes([fc, 2 * count]) + struct.pack(f">{count}H", *words)

    # -- serving ----------------------------------------------------------------------
    def start(self) -> tuple[str, int]:
        host, port = split_listen(self.cfg.modbus_listen)
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        sock = socket.socket(family, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((host, port))
            sock.listen(16)
        except OSError:
            sock.close()
            raise
        sock.settimeout(0.5)
        self._sock = sock
        t = threading.Thread(target=self._accept_loop, name="guidelube-scada", daemon=True)
        t.start()
        self._threads.append(t)
        return self.address

    @property
    def address(self) -> tuple[str, int]:
        assert self._sock is not None
        host, port = self._sock.getsockname()[:2]
        return host, port

    def _accept_loop(self) -> None:
        assert self._sock is not None
        while not self._closed.is_set():
            try:
                conn, peer = self._sock.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            if not self._clients.acquire(blocking=False) and not self._make_room(peer[0]):
                self._refused(peer[0])
                conn.close()
                continue
            with self._lock:
                self._conns[conn] = [0, time.monotonic()]
            t = threading.Thread(target=self._serve, args=(conn,), daemon=True,
                                 name="guidelube-scada-client")
            t.start()

    def _make_room(self, newcomer: str) -> bool:
        """Close the quietest connection and take its slot (True), or find none (False)."""
        with self._lock:
            if not self._conns:
                return False
            victim = min(self._conns, key=lambda c: (self._conns[c][0] > 0, self._conns[c][1]))
        try:
            peer = victim.getpeername()[0]
        except OSError:
            peer = "?"
        try:
            victim.shutdown(socket.SHUT_RDWR)  # its thread sees the end and frees the slot
        except OSError:
            pass
        if not self._clients.acquire(timeout=2.0):
            return False
        self._say("room", logging.INFO, "scada: the quietest connection (%s) closed to make"
                  " room for %s (%d clients at most)", peer, newcomer, self.cfg.max_clients)
        return True

    def _refused(self, peer: str) -> None:
        self._say("refused", logging.WARNING, "scada: %s refused: %d clients already", peer,
                  self.cfg.max_clients)

    def _say(self, kind: str, level: int, message: str, *args: object) -> None:
        """Logged at most once a minute per kind, with how many since (a connection flood
        is not a log flood)."""
        self._since_said[kind] = self._since_said.get(kind, 0) + 1
        now = time.monotonic()
        if now - self._said_at.get(kind, -float("inf")) >= 60.0:
            log.log(level, message + " (%d times in the last minute)", *args,
                    self._since_said[kind])
            self._said_at[kind], self._since_said[kind] = now, 0

    def _recv(self, conn: socket.socket, n: int) -> bytes | None:
        buf = b""
        while len(buf) < n:
            chunk = conn.recv(n - len(buf))
            if not chunk:
                return None
            buf += chunk
        return buf

    def _serve(self, conn: socket.socket) -> None:
        conn.settimeout(self.cfg.idle_timeout_s)
        try:
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            while not self._closed.is_set():
                head = self._recv(conn, 7)
                if head is None:
                    return
                tid, proto, length, unit = struct.unpack(">HHHB", head)
                if proto != 0 or not 2 <= length <= MAX_PDU + 1:
                    return  # not Modbus TCP: drop the connection
                pdu = self._recv(conn, length - 1)
                if pdu is None:
                    return
                reply = self.answer(unit, pdu)
                conn.sendall(struct.pack(">HHHB", tid, 0, len(reply) + 1, unit) + reply)
                with self._lock:
                    served = self._conns.get(conn)
                    if served is not None:
                        served[0] += 1
                        served[1] = time.monotonic()
        except (OSError, TimeoutError):
            return
        finally:
            with self._lock:
                self._conns.pop(conn, None)
            conn.close()
            self._clients.release()

    def close(self) -> None:
        if self._closed.is_set():
            return
        self._closed.set()
        if self._sock is not None:
            self._sock.close()
        with self._lock:
            conns = list(self._conns)
        for c in conns:
            try:
                c.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        for t in self._threads:
            t.join(timeout=2)
