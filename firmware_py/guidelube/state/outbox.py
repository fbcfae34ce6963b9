"""The durable outbox: events stored in SQLite before they are published (store and forward).

Two sides share one database file:

- the control loop calls `enqueue(conn, kind, payload)` inside its own transaction, in the
  same commit as the record the event describes, so an event exists exactly when its cause
  does (a power cut loses both or neither). `enqueue` never commits.
- the MQTT link opens `Outbox(db_path)` on its own connection, reads `pending()` in order,
  and calls `ack(row_id)` only when the broker has acknowledged the message (PUBACK for
  QoS 1). paho keeps its session in memory only, so the outbox, not paho, is what survives
  a restart.

Sequence numbers: one counter per stream and machine, kept in its own table so it survives
restarts and the deletion of acknowledged rows. Lube, alarm and rollout events share the
"event" stream (seq 1, 2, 3 ... without gaps, so a consumer can see a loss); telemetry has
its own stream because it may be dropped under the budget without leaving holes in the
events.

Budget policy (written down in docs/mqtt.md): the outbox has a size budget in bytes of
payload. Lube, alarm and rollout events are never dropped, even over budget (a lost oil
record is worse than a full disk partition). Telemetry is dropped oldest first to make room;
a telemetry message that cannot fit even after that is not stored. Filling to 80 % and to
100 % of the budget raises alarms, which the link reports through a callback
(`Outbox.check_fill`), and clears them when the outbox drains below the threshold again.
"""

from __future__ import annotations

import json
import math
import sqlite3
import threading
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from guidelube.core.resolution import round_lube_event
from guidelube.errors import InputError

EventKind = Literal["lube", "alarm", "telemetry", "rollout"]
EVENT_KINDS: tuple[str, ...] = ("lube", "alarm", "telemetry", "rollout")
# Kinds that are never dropped by the budget policy.
DURABLE_KINDS: frozenset[str] = frozenset({"lube", "alarm", "rollout"})

DEFAULT_BUDGET_BYTES = 16 * 1024 * 1024
FILL_THRESHOLDS: tuple[float, ...] = (0.8, 1.0)

_SCHEMA = """
CREATE TABLE IF NOT EXISTS outbox (
    row_id     INTEGER PRIMARY KEY AUTOINCREMENT,
    kind       TEXT NOT NULL,
    machine    TEXT NOT NULL,
    stream     TEXT NOT NULL,
    seq        INTEGER NOT NULL,
    event_id   TEXT NOT NULL UNIQUE,
    time       REAL NOT NULL,
    payload    TEXT NOT NULL,
    size_bytes INTEGER NOT NULL
);
CREATE INDEX IF NOT EXISTS outbox_kind ON outbox(kind, row_id);
CREATE TABLE IF NOT EXISTS outbox_seq (
    machine  TEXT NOT NULL,
    stream   TEXT NOT NULL,
    last_seq INTEGER NOT NULL,
    PRIMARY KEY (machine, stream)
);
CREATE TABLE IF NOT EXISTS outbox_meta (
    key   TEXT PRIMARY KEY,
    value INTEGER NOT NULL
);
"""


def stream_of(kind: str) -> str:
    return "telemetry" if kind == "telemetry" else "event"


def create_schema(conn: sqlite3.Connection, budget_bytes: int | None = None) -> None:
    """Create the outbox tables if missing; set the size budget when given.

    Safe to call on every start. Does not commit a surrounding transaction of the caller's
    beyond what sqlite's DDL implies; call it at start-up, before the loop runs.
    """
    conn.executescript(_SCHEMA)
    if budget_bytes is not None:
        if budget_bytes <= 0:
            raise InputError(f"outbox budget_bytes = {budget_bytes}: must be > 0")
        conn.execute(
            "INSERT INTO outbox_meta(key, value) VALUES('budget_bytes', ?) "
            "ON CONFLICT(key) DO UPDATE SET value = excluded.value",
            (int(budget_bytes),),
        )
    conn.commit()


def _budget(conn: sqlite3.Connection) -> int:
    row = conn.execute("SELECT value FROM outbox_meta WHERE key = 'budget_bytes'").fetchone()
    return int(row[0]) if row else DEFAULT_BUDGET_BYTES


def _used(conn: sqlite3.Connection) -> int:
    row = conn.execute("SELECT COALESCE(SUM(size_bytes), 0) FROM outbox").fetchone()
    return int(row[0])


def _bump_meta(conn: sqlite3.Connection, key: str, by: int) -> None:
    conn.execute(
        "INSERT INTO outbox_meta(key, value) VALUES(?, ?) "
        "ON CONFLICT(key) DO UPDATE SET value = value + excluded.value",
        (key, by),
    )


def _finite_values(value: Any) -> Any:
    """NaN and infinity become null: JSON cannot carry them, and an event must not fail
    (and with it the caller's transaction, the cycle record) because one input was bad."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _finite_values(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite_values(v) for v in value]
    return value


def _finite_time(payload: dict[str, Any]) -> float:
    t = payload.get("time")
    if isinstance(t, bool) or not isinstance(t, int | float) or not math.isfinite(t):
        raise InputError(f"outbox event 'time' = {t!r}: must be a finite epoch time in seconds")
    return float(t)


def enqueue(
    conn: sqlite3.Connection,
    kind: EventKind | str,
    payload: dict[str, Any],
    *,
    machine: str | None = None,
) -> int:
    """Store one event in the caller's open transaction; return its sequence number.

    `payload` must carry `time` (epoch seconds from the injected clock); `machine` comes from
    the argument or from `payload["machine"]`. The stored payload gets `machine`, `seq`,
    `epoch` and `event_id` (a UUID, fixed once stored, so a resend after a crash carries the
    same id and a consumer can drop the duplicate). `epoch` is the whole second of the first
    event this database ever stored: a new state database (a reinstall with --purge) starts
    `seq` at 1 again in a new, later epoch, so `(epoch, seq)` stays unique per machine. Does NOT commit: the caller's commit makes the event
    and the record it describes durable together. Returns 0 for a telemetry message that
    the budget policy did not store.
    """
    if kind not in EVENT_KINDS:
        raise InputError(f"outbox kind = {kind!r}: must be one of {', '.join(EVENT_KINDS)}")
    if not isinstance(payload, dict):
        raise InputError("outbox payload: must be a JSON object (dict)")
    name = machine if machine is not None else payload.get("machine")
    if not isinstance(name, str) or not name:
        raise InputError("outbox event: no machine given (argument or payload['machine'])")
    time_s = _finite_time(payload)
    stream = stream_of(kind)
    body: dict[str, Any] = _finite_values(dict(payload))
    if kind == "lube":  # the resolution the schema declares, not float32 noise
        body = round_lube_event(body)
    body["machine"] = name
    event_id = body.get("event_id")
    if not isinstance(event_id, str) or not event_id:
        event_id = uuid.uuid4().hex
    budget = _budget(conn)

    # Measure first (with a placeholder seq of the widest likely size), so that a telemetry
    # row that will be refused does not consume a sequence number.
    conn.execute("INSERT OR IGNORE INTO outbox_meta(key, value) VALUES('epoch', ?)",
                 (int(time_s),))
    epoch = int(conn.execute(
        "SELECT value FROM outbox_meta WHERE key = 'epoch'").fetchone()[0])
    body["epoch"] = epoch
    probe = dict(body, seq=10**12, event_id=event_id)
    try:
        size = len(json.dumps(probe, separators=(",", ":"), allow_nan=False))
    except (TypeError, ValueError) as exc:
        raise InputError(f"outbox {kind} event: payload is not JSON-serialisable: {exc}") from None

    if kind == "telemetry":
        used = _used(conn)
        if used + size > budget:
            # Oldest telemetry first; durable kinds are never touched.
            rows = conn.execute(
                "SELECT row_id, size_bytes FROM outbox WHERE kind = 'telemetry' ORDER BY row_id"
            ).fetchall()
            drop: list[int] = []
            for row_id, row_size in rows:
                if used + size <= budget:
                    break
                drop.append(int(row_id))
                used -= int(row_size)
            if used + size > budget:
                _bump_meta(conn, "telemetry_refused", 1)
                return 0
            if drop:
                conn.executemany("DELETE FROM outbox WHERE row_id = ?", [(r,) for r in drop])
                _bump_meta(conn, "telemetry_dropped", len(drop))

    conn.execute(
        "INSERT INTO outbox_seq(machine, stream, last_seq) VALUES(?, ?, 1) "
        "ON CONFLICT(machine, stream) DO UPDATE SET last_seq = last_seq + 1",
        (name, stream),
    )
    seq = int(
        conn.execute(
            "SELECT last_seq FROM outbox_seq WHERE machine = ? AND stream = ?", (name, stream)
        ).fetchone()[0]
    )
    body["seq"] = seq
    body["event_id"] = event_id
    text = json.dumps(body, separators=(",", ":"), allow_nan=False)
    conn.execute(
        "INSERT INTO outbox(kind, machine, stream, seq, event_id, time, payload, size_bytes) "
        "VALUES(?, ?, ?, ?, ?, ?, ?, ?)",
        (kind, name, stream, seq, event_id, time_s, text, len(text)),
    )
    return seq


@dataclass(frozen=True)
class OutboxRow:
    row_id: int
    kind: str
    machine: str
    seq: int
    event_id: str
    time: float
    payload: str  # the JSON text exactly as it will be published

    def payload_dict(self) -> dict[str, Any]:
        value: dict[str, Any] = json.loads(self.payload)
        return value


@dataclass(frozen=True)
class FillAlarm:
    """An edge of the fill level: `threshold` 0.8 or 1.0 crossed upwards (raised) or down."""

    threshold: float
    raised: bool
    fraction: float

    @property
    def code(self) -> str:
        return "outbox_full" if self.threshold >= 1.0 else "outbox_80pct"


FillCallback = Callable[[FillAlarm], None]


class Outbox:
    """The link's side of the outbox, on its own connection (safe across threads)."""

    def __init__(
        self,
        db_path: str | Path,
        *,
        budget_bytes: int | None = None,
        on_fill: FillCallback | None = None,
    ) -> None:
        self.db_path = str(db_path)
        self._lock = threading.Lock()
        # a "file:" URI is the controller's in-memory state (its file unusable at start)
        self._conn = sqlite3.connect(self.db_path, timeout=30.0, check_same_thread=False,
                                     uri=self.db_path.startswith("file:"))
        self._conn.execute("PRAGMA journal_mode=WAL")
        # An ack is a deletion: losing it on power cut means a duplicate, never a loss, so
        # NORMAL is enough here; the controller's enqueue commits use FULL.
        self._conn.execute("PRAGMA synchronous=NORMAL")
        self._conn.execute("PRAGMA busy_timeout=30000")
        create_schema(self._conn, budget_bytes)
        self._on_fill = on_fill
        self._raised: set[float] = set()

    # -- the producer's convenience (tests, tools; the controller uses enqueue() directly)
    def enqueue(
        self, kind: EventKind | str, payload: dict[str, Any], machine: str | None = None
    ) -> int:
        with self._lock:
            try:
                seq = enqueue(self._conn, kind, payload, machine=machine)
                self._conn.commit()
            except BaseException:
                self._conn.rollback()
                raise
            return seq

    def pending(self, limit: int = 100, after_row_id: int = 0) -> list[OutboxRow]:
        """Unacknowledged rows in the order they were stored."""
        with self._lock:
            rows = self._conn.execute(
                "SELECT row_id, kind, machine, seq, event_id, time, payload FROM outbox "
                "WHERE row_id > ? ORDER BY row_id LIMIT ?",
                (after_row_id, limit),
            ).fetchall()
        return [OutboxRow(int(r[0]), r[1], r[2], int(r[3]), r[4], float(r[5]), r[6]) for r in rows]

    def ack(self, row_id: int) -> None:
        """The broker has the message: delete it (idempotent)."""
        with self._lock:
            self._conn.execute("DELETE FROM outbox WHERE row_id = ?", (row_id,))
            self._conn.commit()

    def ack_many(self, row_ids: list[int]) -> None:
        """Several acknowledgements in one transaction (one fsync, not one per message)."""
        with self._lock:
            self._conn.executemany("DELETE FROM outbox WHERE row_id = ?", [(r,) for r in row_ids])
            self._conn.commit()

    def count(self, kind: str | None = None) -> int:
        with self._lock:
            if kind is None:
                row = self._conn.execute("SELECT COUNT(*) FROM outbox").fetchone()
            else:
                row = self._conn.execute(
                    "SELECT COUNT(*) FROM outbox WHERE kind = ?", (kind,)
                ).fetchone()
        return int(row[0])

    def used_bytes(self) -> int:
        with self._lock:
            return _used(self._conn)

    def budget_bytes(self) -> int:
        with self._lock:
            return _budget(self._conn)

    def fill_fraction(self) -> float:
        with self._lock:
            return _used(self._conn) / _budget(self._conn)

    def stats(self) -> dict[str, int]:
        with self._lock:
            meta = dict(self._conn.execute("SELECT key, value FROM outbox_meta").fetchall())
            used = _used(self._conn)
            n = int(self._conn.execute("SELECT COUNT(*) FROM outbox").fetchone()[0])
        return {
            "pending": n,
            "used_bytes": used,
            "budget_bytes": int(meta.get("budget_bytes", DEFAULT_BUDGET_BYTES)),
            "telemetry_dropped": int(meta.get("telemetry_dropped", 0)),
            "telemetry_refused": int(meta.get("telemetry_refused", 0)),
        }

    def check_fill(self) -> list[FillAlarm]:
        """Compare the fill level with 80 % / 100 %; report each edge once via the callback."""
        fraction = self.fill_fraction()
        edges: list[FillAlarm] = []
        for threshold in FILL_THRESHOLDS:
            above = fraction >= threshold
            if above and threshold not in self._raised:
                self._raised.add(threshold)
                edges.append(FillAlarm(threshold, True, fraction))
            elif not above and threshold in self._raised:
                self._raised.discard(threshold)
                edges.append(FillAlarm(threshold, False, fraction))
        if self._on_fill is not None:
            for edge in edges:
                self._on_fill(edge)
        return edges

    def close(self) -> None:
        with self._lock:
            self._conn.close()
