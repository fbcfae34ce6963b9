"""The controller's durable state in SQLite: what must survive a power cut.

Owns the schema (versioned in `meta`) and every write the controller makes: cycle records
with their inputs and reasons, oil counters (total, per mode, per level, per day) that only
ever grow, the serialised cycle state, the reservoir estimate, alarms, active model
versions and detected cutting windows. WAL mode; each must-survive change is ONE transaction
committed with synchronous=FULL, and the outbox row describing it (state/outbox.py: a table
of state, which the MQTT link reads; storage knows no network) is written in that same
transaction, so an event is never lost and never sent for a change that did not happen.

The store takes timestamps as arguments (the controller's injected clock); it reads no clock.

Storage errors (a full disk, an I/O error) do not reach the control loop: a write that
fails is kept in memory, in order, with every write after it, and `flush()` writes them
when storage works again (`write_error` says why it failed meanwhile; `active_codes()`
already includes alarms raised since). Nothing is lost unless the process dies before the
flush; then the stored state is the last one committed, and a resumed cycle counts its
planned oil (counters err towards more oil).
"""

from __future__ import annotations

import functools
import json
import logging
import sqlite3
import time as _time
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from guidelube.errors import DataFileError
from guidelube.state import outbox, unwritten
from guidelube.state.integrity import DeferredCheck, check_failed_marker, check_pages
from guidelube.state.kept import KeptWrites

SCHEMA_VERSION = 1
from guidelube.state.reads import StateReads  # noqa: E402

log = logging.getLogger(__name__)


def _deferrable(
    result: Callable[..., Any] = lambda *a, **k: None,
) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """A write that, when storage fails, is kept for `flush()` instead of raising; the
    method then returns `result(self, *args)`: what it would have returned."""

    def wrap(fn: Callable[..., Any]) -> Callable[..., Any]:
        @functools.wraps(fn)
        def method(self: StateStore, *args: Any, **kwargs: Any) -> Any:
            def run() -> Any:
                return fn(self, *args, **kwargs)

            done, value = self._kept.write(fn.__name__, run, lambda: unwritten.describe(
                fn, (self, *args), kwargs))
            return value if done else result(self, *args, **kwargs)

        return method

    return wrap

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS cycles (
    id INTEGER PRIMARY KEY,
    cycle_no INTEGER NOT NULL UNIQUE,
    started_at REAL NOT NULL,
    ended_at REAL,
    status TEXT NOT NULL CHECK (status IN ('pumping', 'completed', 'aborted')),
    mode TEXT NOT NULL,              -- what the pump did: smart or ordinary
    run_mode TEXT NOT NULL,          -- the configured mode: smart, ordinary or shadow
    level INTEGER,
    base_pri_s REAL NOT NULL,
    ratio REAL NOT NULL,
    pri_s REAL NOT NULL,
    on_s REAL,
    oil_ml REAL,
    shadow TEXT,                     -- JSON: what smart would have done (shadow mode)
    inputs TEXT NOT NULL,            -- JSON: conditions, IM, I_dry, F_dry, models, signals
    reasons TEXT NOT NULL            -- JSON list: why this decision (fallback, over-temp...)
);
CREATE TABLE IF NOT EXISTS counters (
    scope TEXT NOT NULL CHECK (scope IN ('total', 'mode', 'level', 'day')),
    key TEXT NOT NULL,
    oil_ml REAL NOT NULL CHECK (oil_ml >= 0),
    on_s REAL NOT NULL CHECK (on_s >= 0),
    cycles INTEGER NOT NULL CHECK (cycles >= 0),
    PRIMARY KEY (scope, key)
);
CREATE TABLE IF NOT EXISTS cycle_state (
    id INTEGER PRIMARY KEY CHECK (id = 1),
    state TEXT NOT NULL,
    updated_at REAL NOT NULL
);
CREATE TABLE IF NOT EXISTS reservoir (
    id INTEGER PRIMARY KEY CHECK (id = 1),
    capacity_ml REAL NOT NULL,
    used_ml REAL NOT NULL CHECK (used_ml >= 0),
    refilled_at REAL
);
CREATE TABLE IF NOT EXISTS alarms (
    id INTEGER PRIMARY KEY,
    code TEXT NOT NULL,
    message TEXT NOT NULL,
    raised_at REAL NOT NULL,
    cleared_at REAL,
    acked_at REAL,
    details TEXT NOT NULL DEFAULT '{}'
);
CREATE INDEX IF NOT EXISTS alarms_active ON alarms (code) WHERE cleared_at IS NULL;
CREATE TABLE IF NOT EXISTS models (
    role TEXT PRIMARY KEY,           -- friction_z, current_z, friction_x, current_x
    source TEXT NOT NULL,
    identity TEXT NOT NULL,
    version TEXT,
    activated_at REAL NOT NULL
);
CREATE TABLE IF NOT EXISTS cuts (
    id INTEGER PRIMARY KEY,
    started_at REAL NOT NULL,
    ended_at REAL NOT NULL,
    speed_rpm REAL,
    doc_mm REAL,
    feed_mm_rev REAL,
    im_a REAL NOT NULL,
    x_current_a REAL,
    spindle_current_a REAL,
    temperatures TEXT NOT NULL DEFAULT '{}',
    mode TEXT NOT NULL,
    since_lube_s REAL
);
CREATE INDEX IF NOT EXISTS cuts_time ON cuts (started_at);
-- every query of the controller's start-up, status, export and the web page goes through
-- an index (tests/test_state_indexes.py reads their plans): a year of records costs what a
-- day does. Created at every start, so an older file gets them at its next start.
CREATE INDEX IF NOT EXISTS cycles_started ON cycles (started_at);
CREATE INDEX IF NOT EXISTS cycles_ended ON cycles (ended_at, started_at);
CREATE INDEX IF NOT EXISTS cycles_open ON cycles (cycle_no) WHERE status = 'pumping';
CREATE INDEX IF NOT EXISTS cycles_run_mode ON cycles (run_mode, started_at);
-- the shadow ledger (state/shadow.py, in the first state document): its level mix and sums
-- over the whole trial from the indexed expressions, without parsing each record JSON (a
-- trial of a week: 5 -> 1.3 ms at start-up). The expressions are the ledger own, letter by
-- letter (and no semicolon in these comments: the schema is split at them)
CREATE INDEX IF NOT EXISTS cycles_shadow ON cycles (run_mode, json_extract(shadow, '$.level'),
    oil_ml, json_extract(shadow, '$.oil_ml'), started_at)
    WHERE run_mode = 'shadow' AND status != 'pumping' AND shadow IS NOT NULL;
"""


class DamagedStateFile(DataFileError):
    """A state database SQLite cannot read as one (garbage, truncated, malformed)."""


@dataclass(frozen=True)
class CycleEnd:
    """Everything a finished pump cycle changes, written in one transaction."""

    cycle_no: int
    ended_at: float
    status: str  # completed or aborted
    on_s: float
    oil_ml: float
    mode: str
    level: int | None
    day: str  # local date, YYYY-MM-DD, of the cycle's start


def _close_quietly(conn: sqlite3.Connection | None) -> None:
    """A connection opened before the start failed: closed, so nothing holds the file."""
    if conn is not None:
        try:
            conn.close()
        except sqlite3.Error:
            pass


def _stored_version(conn: sqlite3.Connection, path: Path) -> int | None:
    try:
        row = conn.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()
    except sqlite3.OperationalError:
        return None  # a new file: no meta table yet
    if row is not None and int(row[0]) > SCHEMA_VERSION:
        raise DataFileError(
            f"{path}: state schema version {row[0]} is newer than this guidelube "
            f"understands ({SCHEMA_VERSION}); refusing to touch it"
        )
    return int(row[0]) if row is not None else None




def _connect(path: Path, *, readonly: bool, memory: str | None) -> sqlite3.Connection:
    """The store's connection: a shared in-memory database named `memory`, a WAL reader
    (`readonly`), or the controller's writer of the file."""
    if memory is not None:
        conn = sqlite3.connect(memory, uri=True, isolation_level=None, timeout=10.0,
                               check_same_thread=False)
    elif readonly:
        # a WAL reader takes no lock a writer waits for; the URI mode makes every write
        # fail instead of silently creating or migrating something
        conn = sqlite3.connect(f"{path.resolve().as_uri()}?mode=ro", uri=True,
                               isolation_level=None, timeout=10.0, check_same_thread=False)
    else:
        path.parent.mkdir(parents=True, exist_ok=True)
        # isolation_level=None: we issue BEGIN/COMMIT ourselves, so a transaction is
        # exactly what we say it is
        conn = sqlite3.connect(str(path), isolation_level=None, timeout=10.0,
                               check_same_thread=False)
    conn.row_factory = sqlite3.Row
    if memory is None and not readonly:
        conn.execute("PRAGMA journal_mode=WAL")
        conn.execute("PRAGMA synchronous=FULL")
        conn.execute("PRAGMA foreign_keys=ON")
    return conn


def _open_error(path: Path, exc: BaseException) -> Exception:
    """The one-line error of a store that could not be opened."""
    if isinstance(exc, DataFileError):
        return exc
    if isinstance(exc, sqlite3.DatabaseError) and not isinstance(exc, sqlite3.OperationalError):
        # not a database, malformed: the file is damaged
        return DamagedStateFile(f"{path}: cannot open state database: {exc}")
    # cannot open, read-only, disk full, locked; or the OS refused
    return DataFileError(f"{path}: cannot open state database: {exc}")


class StateStore(StateReads):
    def __init__(
        self, path: str | Path, *, reservoir_ml: float = 4000.0, machine: str = "machine",
        readonly: bool = False, start_problem: str | None = None,
        check_integrity: bool = True,
    ) -> None:
        """The controller's store (creates and migrates the file), or with `readonly` a
        reader's (status, export): opened `mode=ro`, never migrated, never locked for writing,
        so it can neither change the file nor make a running controller wait. With
        `start_problem` (see `open_for_controller`): an in-memory store for a controller
        whose file could not be used; `write_error` then says so for as long as it runs.
        `check_integrity` False defers the file's quick check (every page read: seconds on
        a year's file) to `check_integrity_later`, which the controller calls after its
        first poll (`integrity` says where it stands)."""
        self.path = Path(path)
        self.machine = machine
        self.readonly = readonly
        self._kept = KeptWrites(self.path, start_problem)
        self._integrity = DeferredCheck(
            self.path, self._kept, lambda: _connect(self.path, readonly=True, memory=None))
        # every code this process raised (newly or again while active): an alarm restored
        # from before a restart that no rule of this process raised is a memory, not a
        # judgement (the controller clears it after its first polls)
        self.asserted: set[str] = set()
        # what the MQTT link's outbox connects to: the file, or the shared in-memory db
        self.shared_path: str = str(self.path)
        # end_cycle calls so far: the shadow summary is read again after each
        self._cycles_ended = 0
        self._shadow_cache: tuple[tuple[int, str], dict[str, Any] | None] | None = None
        try:
            if start_problem is not None:
                # the file could not be used: the same schema in a shared in-memory
                # database (the link's outbox connects to it by name), lost at exit
                self.shared_path = f"file:guidelube-state-{uuid.uuid4().hex}?mode=memory&cache=shared"
            self.conn = _connect(self.path, readonly=readonly,
                                 memory=self.shared_path if start_problem is not None else None)
            if readonly:
                if _stored_version(self.conn, self.path) is None:
                    raise DataFileError(f"{self.path}: not a guidelube state database (no "
                                        "schema version); nothing was changed")
            else:
                self._migrate(reservoir_ml)
                if start_problem is None:
                    if check_integrity:
                        check_pages(self.conn)
                    self._integrity.state = "checked" if check_integrity else "deferred"
                    self._kept.opened()
                    unwritten.reserve(self.path)  # the marker's room, while there is some
            # active alarm codes, so that the loop's per-tick "clear if raised" costs no I/O
            self._active = {
                str(r[0]) for r in self.conn.execute(
                    "SELECT code FROM alarms WHERE cleared_at IS NULL")
            }
        except (DataFileError, sqlite3.DatabaseError, OSError) as exc:
            _close_quietly(getattr(self, "conn", None))
            raise _open_error(self.path, exc) from None
        if not readonly:
            # the outbox's tables (state/outbox.py): it runs its own script and commit, not
            # inside one of ours
            outbox.create_schema(self.conn)

    # -- plumbing -----------------------------------------------------------------------
    def _migrate(self, reservoir_ml: float) -> None:
        _stored_version(self.conn, self.path)
        with self.transaction():
            for stmt in _SCHEMA.split(";"):
                if stmt.strip():
                    self.conn.execute(stmt)
            self.conn.execute(
                "INSERT OR REPLACE INTO meta (key, value) VALUES ('schema_version', ?)",
                (str(SCHEMA_VERSION),),
            )
            self.conn.execute(
                "INSERT OR IGNORE INTO reservoir (id, capacity_ml, used_ml) VALUES (1, ?, 0)",
                (reservoir_ml,),
            )

    @contextmanager
    def transaction(self) -> Iterator[sqlite3.Connection]:
        self.conn.execute("BEGIN IMMEDIATE")
        try:
            yield self.conn
        except BaseException:
            self._rollback()
            raise
        try:
            self.conn.execute("COMMIT")
        except BaseException:
            self._rollback()  # a COMMIT that failed (disk full) leaves the transaction open
            raise

    def _rollback(self) -> None:
        if self.conn.in_transaction:
            try:
                self.conn.execute("ROLLBACK")
            except sqlite3.Error as exc:
                log.debug("rollback: %s", exc)

    # -- writes when storage fails (state/kept.py) ---------------------------------------
    @property
    def write_error(self) -> str | None:
        """Why changes are not reaching the state file (KeptWrites.write_error)."""
        return self._kept.write_error

    @property
    def start_problem(self) -> str | None:
        """Why this store runs in memory (its file could not be used at start), or None."""
        return self._kept.start_problem

    @property
    def lost(self) -> int:
        """Changes the stop could not write (0 until close() found storage still failing)."""
        return self._kept.lost

    @property
    def pending_writes(self) -> int:
        return len(self._kept.pending)

    def check_file(self) -> str | None:
        """Why the state file's path no longer leads to the open file (deleted or replaced
        while running), or None (KeptWrites.check_file); write_error says it from then on."""
        return self._kept.check_file()

    def flush(self) -> bool:
        """Write what was kept while storage failed, in order (KeptWrites.flush)."""
        return self._kept.flush()

    # -- the deferred integrity check (state/integrity.py) --------------------------------
    @property
    def integrity(self) -> str:
        return self._integrity.state

    def check_integrity_later(self) -> None:
        self._integrity.start()

    def wait_integrity(self, timeout_s: float) -> str:
        return self._integrity.wait(timeout_s)

    def integrity_problem(self) -> str | None:
        return self._integrity.problem()

    def _enqueue(self, kind: str, payload: dict[str, Any]) -> int | None:
        seq = outbox.enqueue(self.conn, kind, payload, machine=self.machine)
        return int(seq) if seq is not None else None

    def close(self) -> None:
        """Safe to call twice. Writes still kept for storage are tried once more; what they
        cannot write is lost: said, and `lost` counts it (KeptWrites.lost_at_stop)."""
        if self._kept.pending and not self.flush() and not self._kept.lost:
            self._kept.lost_at_stop()
        try:
            self.conn.close()
        except sqlite3.Error:
            pass

    # -- cycles -------------------------------------------------------------------------
    @_deferrable()
    def begin_cycle(
        self,
        *,
        cycle_no: int,
        started_at: float,
        decision: dict[str, Any],
        run_mode: str,
        shadow: dict[str, Any] | None,
        inputs: dict[str, Any],
        reasons: list[str],
        cycle_state: dict[str, Any],
    ) -> None:
        """Record a started cycle and the state that says it is pumping, atomically.

        The same cycle_no again (a restart resuming it) changes nothing: never doubled.
        """
        with self.transaction() as c:
            c.execute(
                "INSERT OR IGNORE INTO cycles (cycle_no, started_at, status, mode, run_mode,"
                " level, base_pri_s, ratio, pri_s, shadow, inputs, reasons)"
                " VALUES (?, ?, 'pumping', ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (
                    cycle_no,
                    started_at,
                    decision["mode"],
                    run_mode,
                    decision.get("level"),
                    decision["base_pri_s"],
                    decision["ratio"],
                    decision["pri_s"],
                    json.dumps(shadow) if shadow is not None else None,
                    json.dumps(inputs, default=str),
                    json.dumps(reasons),
                ),
            )
            self._put_state(c, cycle_state, started_at)

    @_deferrable(lambda self, *a, **k: True)
    def end_cycle(
        self, end: CycleEnd, cycle_state: dict[str, Any], event: dict[str, Any] | None = None
    ) -> bool:
        """Close a cycle: record, counters, reservoir, state and its lube event, atomically.

        Returns False (and changes nothing) when that cycle is already closed.
        """
        if end.on_s < 0 or end.oil_ml < 0:
            raise ValueError(f"cycle {end.cycle_no}: negative on_s or oil_ml")
        self._cycles_ended += 1
        with self.transaction() as c:
            cur = c.execute(
                "UPDATE cycles SET ended_at = ?, status = ?, on_s = ?, oil_ml = ?"
                " WHERE cycle_no = ? AND status = 'pumping'",
                (end.ended_at, end.status, end.on_s, end.oil_ml, end.cycle_no),
            )
            if cur.rowcount != 1:
                self._put_state(c, cycle_state, end.ended_at)
                return False
            keys = [("total", "all"), ("mode", end.mode), ("day", end.day)]
            if end.level is not None:
                keys.append(("level", str(end.level)))
            for scope, key in keys:
                c.execute(
                    "INSERT INTO counters (scope, key, oil_ml, on_s, cycles) VALUES (?,?,?,?,1)"
                    " ON CONFLICT (scope, key) DO UPDATE SET oil_ml = oil_ml + excluded.oil_ml,"
                    " on_s = on_s + excluded.on_s, cycles = cycles + 1",
                    (scope, key, end.oil_ml, end.on_s),
                )
            c.execute("UPDATE reservoir SET used_ml = used_ml + ? WHERE id = 1", (end.oil_ml,))
            self._put_state(c, cycle_state, end.ended_at)
            if event is not None:
                self._enqueue("lube", event)
        return True

    @_deferrable()
    def save_cycle_state(self, cycle_state: dict[str, Any], at: float) -> None:
        with self.transaction() as c:
            self._put_state(c, cycle_state, at)

    @staticmethod
    def _put_state(c: sqlite3.Connection, state: dict[str, Any], at: float) -> None:
        c.execute(
            "INSERT INTO cycle_state (id, state, updated_at) VALUES (1, ?, ?)"
            " ON CONFLICT (id) DO UPDATE SET state = excluded.state,"
            " updated_at = excluded.updated_at",
            (json.dumps(state), at),
        )

    def load_cycle_state(self) -> dict[str, Any] | None:
        row = self.conn.execute("SELECT state FROM cycle_state WHERE id = 1").fetchone()
        if row is None:
            return None
        try:
            data = json.loads(row[0])
        except json.JSONDecodeError:
            raise DataFileError(f"{self.path}: stored cycle state is not valid JSON") from None
        return data if isinstance(data, dict) else None

    def counters(self, day_keys: list[str] | None = None
                 ) -> dict[str, dict[str, dict[str, float]]]:
        """Every counter; with `day_keys`, of the day scope only those days (the loop's
        state and the refill forecast need a week, not a row per day since the start)."""
        out: dict[str, dict[str, dict[str, float]]] = {}
        if day_keys is None:
            rows = self.conn.execute("SELECT * FROM counters ORDER BY scope, key")
        else:
            marks = ", ".join("?" * len(day_keys)) or "NULL"
            rows = self.conn.execute(
                "SELECT * FROM counters WHERE scope IN ('total', 'mode', 'level') UNION ALL"
                f" SELECT * FROM counters WHERE scope = 'day' AND key IN ({marks})",
                tuple(day_keys))
        for r in rows:
            out.setdefault(r["scope"], {})[r["key"]] = {
                "oil_ml": r["oil_ml"],
                "on_s": r["on_s"],
                "cycles": r["cycles"],
            }
        return out

    def shadow(self, now: float, recent: int = 5) -> dict[str, Any]:
        """The shadow ledger (guidelube.state.shadow), from the cycle records."""
        from guidelube.state.shadow import shadow_ledger

        return shadow_ledger(self.conn, now, recent=recent)

    def shadow_summary(self, now: float) -> dict[str, Any] | None:
        """The ledger as the retained state carries it (None before a shadow cycle). Read
        again only when a cycle ended or the local day changed since the last reading: the
        state is checked every telemetry period, the ledger changes once a cycle."""
        from guidelube.state.shadow import shadow_state

        key = (self._cycles_ended, local_day(now))
        if self._shadow_cache is None or self._shadow_cache[0] != key:
            self._shadow_cache = (key, shadow_state(self.shadow(now, recent=0)))
        return self._shadow_cache[1]

    @_deferrable(lambda self, *a, **k: 0)
    def prune(self, before: float) -> int:
        """Delete closed cycle records and cutting windows that started before `before`.
        Counters are not touched: they keep the totals for ever."""
        with self.transaction() as c:
            n = c.execute(
                "DELETE FROM cycles WHERE started_at < ? AND status != 'pumping'", (before,)
            ).rowcount
            c.execute("DELETE FROM cuts WHERE started_at < ?", (before,))
        return int(n)

    # -- reservoir ----------------------------------------------------------------------
    def reservoir(self) -> dict[str, float | None]:
        r = self.conn.execute("SELECT * FROM reservoir WHERE id = 1").fetchone()
        return {
            "capacity_ml": r["capacity_ml"],
            "used_ml": r["used_ml"],
            "remaining_ml": max(0.0, r["capacity_ml"] - r["used_ml"]),
            "refilled_at": r["refilled_at"],
        }

    @_deferrable()
    def reservoir_refilled(self, at: float, capacity_ml: float | None = None) -> None:
        with self.transaction() as c:
            if capacity_ml is not None:
                c.execute("UPDATE reservoir SET capacity_ml = ? WHERE id = 1", (capacity_ml,))
            c.execute("UPDATE reservoir SET used_ml = 0, refilled_at = ? WHERE id = 1", (at,))

    # -- alarms -------------------------------------------------------------------------
    def raise_alarm(
        self, code: str, message: str, at: float, details: dict[str, Any] | None = None
    ) -> bool:
        """True when newly raised; an alarm already active with that code is left alone.
        A newly raised alarm is also one journal line at priority err (and its clearing one
        at info): the journal shows what the alarm output and MQTT show, once each."""
        self.asserted.add(code)  # judged to hold by this process (see `asserted`)
        if code in self._active:
            return False
        self._active.add(code)  # active now, for the alarm output, even if kept for later
        log.error("alarm raised: %s: %s", code, message)
        done, raised = self._kept.write("raise_alarm", lambda: self._raise_alarm_tx(
            code, message, at, details), lambda: {"unwritten": "raise_alarm", "code": code,
                                                  "message": message, "at": at,
                                                  "details": details or {}})
        return bool(raised) if done else True

    def _raise_alarm_tx(self, code: str, message: str, at: float,
                        details: dict[str, Any] | None) -> bool:
        with self.transaction() as c:
            if c.execute(
                "SELECT 1 FROM alarms WHERE code = ? AND cleared_at IS NULL", (code,)
            ).fetchone():
                return False
            c.execute(
                "INSERT INTO alarms (code, message, raised_at, details) VALUES (?, ?, ?, ?)",
                (code, message, at, json.dumps(details or {}, default=str)),
            )
            self._enqueue(
                "alarm",
                {"code": code, "state": "raised", "message": message, "time": at,
                 "details": details or {}},
            )
        return True

    def clear_alarm(self, code: str, at: float) -> bool:
        if code not in self._active:
            return False
        self._active.discard(code)
        log.info("alarm cleared: %s", code)
        done, cleared = self._kept.write("clear_alarm", lambda: self._clear_alarm_tx(code, at),
                                         lambda: {"unwritten": "clear_alarm", "code": code,
                                                  "at": at})
        return bool(cleared) if done else True

    def _clear_alarm_tx(self, code: str, at: float) -> bool:
        with self.transaction() as c:
            cur = c.execute(
                "UPDATE alarms SET cleared_at = ? WHERE code = ? AND cleared_at IS NULL",
                (at, code),
            )
            if cur.rowcount == 0:
                return False
            self._enqueue("alarm", {"code": code, "state": "cleared", "message": "",
                                    "time": at, "details": {}})
        return True

    def active_codes(self) -> frozenset[str]:
        return frozenset(self._active)

    @_deferrable()
    def record_event(self, kind: str, payload: dict[str, Any]) -> int | None:
        """An event with no record of its own (a model roll-out outcome)."""
        with self.transaction():
            return self._enqueue(kind, payload)

    @_deferrable(lambda self, *a, **k: True)
    def ack_alarm(self, code: str, at: float) -> bool:
        with self.transaction() as c:
            cur = c.execute(
                "UPDATE alarms SET acked_at = ? WHERE code = ? AND cleared_at IS NULL"
                " AND acked_at IS NULL",
                (at, code),
            )
            if cur.rowcount == 0:
                return False
            self._enqueue("alarm", {"code": code, "state": "acknowledged", "message": "",
                                    "time": at, "details": {}})
            return True

    # -- models -------------------------------------------------------------------------
    @_deferrable()
    def set_model(self, role: str, source: str, identity: str, version: str | None,
                  at: float) -> None:
        with self.transaction() as c:
            c.execute(
                "INSERT INTO models (role, source, identity, version, activated_at)"
                " VALUES (?, ?, ?, ?, ?) ON CONFLICT (role) DO UPDATE SET"
                " source = excluded.source, identity = excluded.identity,"
                " version = excluded.version, activated_at = excluded.activated_at"
                " WHERE models.identity != excluded.identity",
                (role, source, identity, version, at),
            )

    # -- meta ---------------------------------------------------------------------------
    @_deferrable()
    def set_meta(self, key: str, value: str) -> None:
        with self.transaction() as c:
            c.execute("INSERT OR REPLACE INTO meta (key, value) VALUES (?, ?)", (key, value))

    # -- cutting windows ----------------------------------------------------------------
    @_deferrable()
    def record_cut(self, cut: dict[str, Any]) -> None:
        with self.transaction() as c:
            c.execute(
                "INSERT INTO cuts (started_at, ended_at, speed_rpm, doc_mm, feed_mm_rev, im_a,"
                " x_current_a, spindle_current_a, temperatures, mode, since_lube_s)"
                " VALUES (:started_at, :ended_at, :speed_rpm, :doc_mm, :feed_mm_rev, :im_a,"
                " :x_current_a, :spindle_current_a, :temperatures, :mode, :since_lube_s)",
                cut | {"temperatures": json.dumps(cut.get("temperatures") or {})},
            )

@contextmanager
def reading(path: str | Path) -> Iterator[None]:
    """Around reads of a state database: a damaged file (a corrupt page found only when a
    query reaches it) is one line naming the file, not an internal error."""
    try:
        yield
    except sqlite3.DatabaseError as exc:
        raise DataFileError(
            f"{path}: state database is damaged ({exc}); keep a copy and restore or move it "
            "aside (the controller then starts a new one)"
        ) from None


# the sidecar files of a WAL database, moved aside with it
_SIDECARS = ("-wal", "-shm")


def _unlink_quietly(path: Path) -> None:
    try:
        path.unlink(missing_ok=True)
    except OSError:
        pass  # a read-only directory: the marker stays, the next start checks again


def open_for_controller(
    path: str | Path, *, reservoir_ml: float = 4000.0, machine: str = "machine",
    at: float | None = None, defer_check: bool = False,
) -> StateStore:
    """The controller's store. Nothing about storage is fatal at start: a file that cannot
    be opened, read or written (garbage, a file truncated to half, a read-only remount, a
    full disk) gives an in-memory store whose `start_problem` says why; the controller then
    runs on the maker's timer with `storage_error` raised (the store's `write_error` says
    so for the whole run). A damaged file is moved aside first (kept for analysis, as
    `NAME.damaged-YYYYmmdd-HHMMSS`), so the next start begins a new one.

    `defer_check`: the quick check of every page is left to the controller, after its first
    poll (`StateStore.check_integrity_later`), unless the last deferred check found the file
    damaged (its marker is there): then it is checked now."""
    p = Path(path)
    marker = check_failed_marker(p)
    check_now = not defer_check or marker.exists()
    try:
        store = StateStore(p, reservoir_ml=reservoir_ml, machine=machine,
                           check_integrity=check_now)
        if check_now:
            _unlink_quietly(marker)  # checked now: sound
        return store
    except DamagedStateFile as exc:
        _unlink_quietly(marker)
        problem = str(exc)
        stamp = _time.strftime("%Y%m%d-%H%M%S",
                               _time.localtime(at if at is not None else _time.time()))
        aside = p.with_name(f"{p.name}.damaged-{stamp}")
        try:
            p.replace(aside)
            for suffix in _SIDECARS:
                side = p.with_name(p.name + suffix)
                if side.exists():
                    side.replace(aside.with_name(aside.name + suffix))
        except OSError as err:
            problem += f"; not moved aside ({err.strerror})"
        else:
            problem += f"; moved aside to {aside.name} (kept), the next start begins a new one"
    except DataFileError as exc:
        problem = str(exc)
    problem += "; running on an in-memory state (not kept at exit)"
    log.error("%s", problem)
    return StateStore(p, reservoir_ml=reservoir_ml, machine=machine, start_problem=problem)


def open_readonly(path: str | Path) -> StateStore:
    """For `guidelube status`/`export`: the file must exist (never create one by asking),
    and is only read (see StateStore's `readonly`)."""
    p = Path(path)
    if not p.exists():
        raise DataFileError(f"{p}: no state database (has `guidelube run` ever run here?)")
    return StateStore(p, readonly=True)


def local_day(epoch_s: float) -> str:
    return _time.strftime("%Y-%m-%d", _time.localtime(epoch_s))


FORECAST_DAYS = 7  # "recent daily use": the mean of the last full local days, up to a week


def reservoir_forecast(
    store: StateStore, now: float, low_ml: float | None = None
) -> dict[str, float | None]:
    """The reservoir estimate and the refill forecast: days until the estimate reaches the
    low level (`low_ml`; None: 10 % of the capacity) at the recent daily use, the mean oil
    of the full local days before today (up to FORECAST_DAYS, none before the first day
    on record). None when no use is recorded yet; 0 when already at or below the level."""
    r = store.reservoir()
    capacity = float(r["capacity_ml"] or 0.0)
    remaining = float(r["remaining_ml"] or 0.0)
    low = capacity * 0.1 if low_ml is None else float(low_ml)
    today = local_day(now)
    span = [local_day(now - 86_400.0 * k) for k in range(1, FORECAST_DAYS + 1)]
    days = store.counters(day_keys=span).get("day", {})
    row = store.conn.execute("SELECT MIN(key) FROM counters WHERE scope = 'day'").fetchone()
    first = row[0] if row is not None and row[0] is not None else today
    span = [d for d in span if d >= first and d != today]
    used = sum(float(days.get(d, {}).get("oil_ml", 0.0)) for d in span)
    daily = used / len(span) if span else None
    if remaining <= low:
        refill: float | None = 0.0
    elif not daily:
        refill = None
    else:
        refill = round((remaining - low) / daily, 1)
    return {
        "reservoir_ml": round(remaining, 1),
        "reservoir_low_ml": round(low, 1),
        "daily_use_ml": round(daily, 1) if daily is not None else None,
        "refill_days": refill,
    }
