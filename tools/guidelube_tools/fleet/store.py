"""The fleet store: events, telemetry and state as the recorders write them, and the daily oil
rollup the reports read. PostgreSQL for a fleet, SQLite for one engineer's laptop; both hold
the same tables and answer the same questions (`oil_days`, `last_states`, `events`).

What each part owns:
- the schema and its version (`guidelube_schema`), made and migrated by `init()` /
  `migrate()` (`guidelube fleet db init|migrate`), idempotent; version 1 is the recorder's
  first, unversioned `guidelube_events` table, which `migrate` converts in one transaction;
- the settings the recorders share (`guidelube_settings`): downsampling intervals,
  retention, how much of a payload is kept;
- `write(batch)`: one transaction per batch. Events go in with ON CONFLICT DO NOTHING, and
  only the rows really inserted feed the daily rollup (PostgreSQL: one statement, the
  INSERT's RETURNING feeding the rollup's upsert), so a redelivered event is never counted
  twice and the rollup cannot disagree with the events;
- PostgreSQL's monthly partitions (native range partitioning on the event time, created on
  demand, dropped whole by `prune()` once past their retention).

The oil figures are columns (oil_ml, baseline_ml, run_s, mode, level); the payload keeps only
the fields that have no column ("compact"), or nothing ("none").
"""

from __future__ import annotations

import json
import math
import sqlite3
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from datetime import UTC, date, datetime
from typing import Any

from guidelube.errors import GuidelubeError, InputError

from guidelube_tools.fleet.machine_days import MachineDays

# PostgreSQL's schema: 3 added the rollup's packed row (`oil_packed`) and its covering key;
# SQLite's file stays at 2 (it has no packed row: a laptop's store is small)
SCHEMA_VERSION = 3
SQLITE_SCHEMA_VERSION = 2

# name -> (default, parser, meaning)
SETTINGS: dict[str, tuple[str, str]] = {
    "telemetry_every_s": ("60", "keep one telemetry sample per machine per interval (0: none)"),
    "state_every_s": ("300", "keep one state per machine per interval in the history (0: none)"),
    "keep_events_days": ("0", "drop event partitions older than this (0: keep for ever)"),
    "keep_telemetry_days": ("90", "drop telemetry partitions older than this (0: for ever)"),
    "keep_state_days": ("90", "drop state-history partitions older than this (0: for ever)"),
    "payload": ("compact", "compact: the fields without a column; none: no payload"),
}

# fields of an event that have a column of their own (not repeated in a compact payload)
EVENT_COLUMNS = ("event_id", "seq", "time", "machine", "site", "mode", "level", "oil_ml",
                 "baseline_ml", "run_s")
EARLIEST = datetime(2000, 1, 1, tzinfo=UTC).timestamp()
LATEST = datetime(2100, 1, 1, tzinfo=UTC).timestamp()


def parse_setting(name: str, value: str) -> str:
    """A setting's value checked: a number >= 0 for the intervals and retentions."""
    if name not in SETTINGS:
        raise InputError(f"unknown store setting {name!r} (known: {', '.join(SETTINGS)})")
    if name == "payload":
        if value not in ("compact", "none"):
            raise InputError(f"payload = {value!r}: must be compact or none")
        return value
    try:
        number = float(value)
    except ValueError:
        number = math.nan
    if not math.isfinite(number) or number < 0:
        raise InputError(f"{name} = {value!r}: must be a number >= 0")
    return f"{number:g}"


# -- rows the recorder hands over ------------------------------------------------------------
@dataclass(frozen=True)
class EventRow:
    event_id: str
    site: str
    machine: str
    kind: str
    seq: int
    time: float
    mode: str | None
    level: int | None
    oil_ml: float | None
    baseline_ml: float | None  # with run_s: both set or both None
    run_s: float | None
    payload: dict[str, Any] | None  # None: the store keeps no payload
    received_at: float


@dataclass(frozen=True)
class TelemetryRow:
    site: str
    machine: str
    seq: int
    time: float
    level: int | None
    pri_s: float | None
    im_a: float | None
    payload: dict[str, Any]


@dataclass(frozen=True)
class StateRow:
    site: str
    machine: str
    time: float
    online: bool
    payload: dict[str, Any]


@dataclass
class Batch:
    events: list[EventRow] = field(default_factory=list)
    telemetry: list[TelemetryRow] = field(default_factory=list)
    states: list[StateRow] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.events) + len(self.telemetry) + len(self.states)


@dataclass(frozen=True)
class Written:
    new_event_ids: list[str]
    duplicates: int
    telemetry: int
    states: int


def compact(body: dict[str, Any], mode: str) -> dict[str, Any] | None:
    if mode == "none":
        return None
    return {k: v for k, v in body.items() if k not in EVENT_COLUMNS}


def _bucket(t: float, every_s: float) -> float:
    return math.floor(t / every_s) * every_s


def _month(t: float) -> date:
    d = datetime.fromtimestamp(t, UTC)
    return date(d.year, d.month, 1)


def _next_month(d: date) -> date:
    return date(d.year + (d.month == 12), d.month % 12 + 1, 1)


# -- what the reports get -------------------------------------------------------------------
# oil_days: one MachineDays a machine (machine_days.py), ordered by machine, its days
# ascending: the days and the rollup's figures column-wise


def _day_start(t: float) -> float:
    d = datetime.fromtimestamp(t, UTC).date()
    return datetime(d.year, d.month, d.day, tzinfo=UTC).timestamp()


class Store:
    """What both back-ends share: settings, the per-cycle view of a batch."""

    url: str
    settings: dict[str, str]

    def setting_s(self, name: str) -> float:
        return float(self.settings.get(name, SETTINGS[name][0]))

    def _downsampled(self, batch: Batch) -> tuple[list[TelemetryRow], list[StateRow]]:
        every_t = self.setting_s("telemetry_every_s")
        tele = batch.telemetry if every_t > 0 else []
        return tele, batch.states

    def close(self) -> None:  # pragma: no cover - overridden
        raise NotImplementedError


# -- PostgreSQL ------------------------------------------------------------------------------
# The rollup row as `fleet oil` reads it: ten big-endian 8-byte fields, the day (days since
# 1970-01-01), the six counts as int8 and the three sums as float8 in ml and s (the values
# the report was sent as columns before: `oil_ul::float8 / 1000`, exactly)
PG_OIL_PACK = (
    "int8send((day - date '1970-01-01')::int8) || int8send(cycles) || int8send(cycles_smart)"
    " || int8send(cycles_ordinary) || int8send(cycles_shadow) || int8send(cycles_other)"
    " || float8send(oil_ul::float8 / 1000) || float8send(baseline_ul::float8 / 1000)"
    " || float8send(run_ms::float8 / 1000) || int8send(cycles_no_baseline)"
)

PG_SCHEMA = [
    "CREATE TABLE IF NOT EXISTS guidelube_schema (version integer NOT NULL,"
    " applied_at timestamptz NOT NULL DEFAULT now(), note text NOT NULL)",
    "CREATE TABLE IF NOT EXISTS guidelube_settings (name text PRIMARY KEY, value text NOT NULL)",
    # the event time is the partition key, so it is part of the unique key
    "CREATE TABLE IF NOT EXISTS guidelube_events ("
    " time timestamptz NOT NULL, event_id text NOT NULL, site text NOT NULL,"
    " machine text NOT NULL, kind text NOT NULL, seq bigint NOT NULL, mode text,"
    " level smallint, oil_ml double precision, baseline_ml double precision,"
    " run_s double precision, payload jsonb, received_at timestamptz NOT NULL,"
    " PRIMARY KEY (event_id, time)) PARTITION BY RANGE (time)",
    "CREATE INDEX IF NOT EXISTS guidelube_events_machine_time ON guidelube_events"
    " (machine, time)",
    # one row per machine and day (a year of 500 machines is 182,500 rows), the cycles per
    # mode as columns; the sums in integer microlitres and milliseconds: exact, and the
    # same whatever the order the events arrived in. `oil_packed` is the row as `fleet oil`
    # reads it (PG_OIL_PACK), computed by the server on every upsert; the key covers it, so
    # the fleet's year is read by an index-only scan in (machine, day) order and sent as one
    # bytea a machine (benchmarks/RESULTS-fleet.md, section 3)
    "CREATE TABLE IF NOT EXISTS guidelube_oil_daily ("
    " machine text NOT NULL, day date NOT NULL, site text NOT NULL, cycles bigint NOT NULL,"
    " cycles_smart bigint NOT NULL, cycles_ordinary bigint NOT NULL,"
    " cycles_shadow bigint NOT NULL, cycles_other bigint NOT NULL,"
    " oil_ul bigint NOT NULL, baseline_ul bigint NOT NULL,"
    " run_ms bigint NOT NULL, cycles_no_baseline bigint NOT NULL,"
    " oil_packed bytea GENERATED ALWAYS AS (" + PG_OIL_PACK + ") STORED,"
    " PRIMARY KEY (machine, day) INCLUDE (oil_packed))",
    "CREATE INDEX IF NOT EXISTS guidelube_oil_daily_day ON guidelube_oil_daily (day)",
    # time is the start of the sample's downsampling interval: one row per machine and
    # interval, whichever recorder got it first
    "CREATE TABLE IF NOT EXISTS guidelube_telemetry ("
    " time timestamptz NOT NULL, machine text NOT NULL, site text NOT NULL,"
    " sample_time timestamptz NOT NULL, seq bigint NOT NULL, level smallint,"
    " pri_s double precision, im_a double precision, payload jsonb,"
    " PRIMARY KEY (machine, time, site)) PARTITION BY RANGE (time)",
    "CREATE TABLE IF NOT EXISTS guidelube_state ("
    " time timestamptz NOT NULL, machine text NOT NULL, site text NOT NULL,"
    " sample_time timestamptz NOT NULL, online boolean NOT NULL, payload jsonb NOT NULL,"
    " PRIMARY KEY (machine, time, site)) PARTITION BY RANGE (time)",
    "CREATE TABLE IF NOT EXISTS guidelube_state_last ("
    " site text NOT NULL, machine text NOT NULL, time timestamptz NOT NULL,"
    " online boolean NOT NULL, payload jsonb NOT NULL, PRIMARY KEY (site, machine))",
]
# version 2 -> 3, in one transaction (the rollup is rewritten: the recorders wait)
PG_MIGRATE_3 = [
    "ALTER TABLE guidelube_oil_daily ADD COLUMN oil_packed bytea GENERATED ALWAYS AS ("
    + PG_OIL_PACK + ") STORED",
    "ALTER TABLE guidelube_oil_daily DROP CONSTRAINT guidelube_oil_daily_pkey, ADD PRIMARY KEY"
    " (machine, day) INCLUDE (oil_packed)",
]
PARTITIONED = ("guidelube_events", "guidelube_telemetry", "guidelube_state")
MODES = ("smart", "ordinary", "shadow")  # the lube event's modes; anything else is "other"

ROLLUP_COLUMNS = ("machine, day, site, cycles, cycles_smart, cycles_ordinary, cycles_shadow,"
                  " cycles_other, oil_ul, baseline_ul, run_ms, cycles_no_baseline")
# the rollup's figures of a set of lube events, grouped by machine, day, site
PG_ROLLUP_AGG = (
    "machine, (time AT TIME ZONE 'UTC')::date, max(site), count(*),"
    " count(*) FILTER (WHERE mode = 'smart'), count(*) FILTER (WHERE mode = 'ordinary'),"
    " count(*) FILTER (WHERE mode = 'shadow'),"
    " count(*) FILTER (WHERE mode IS NULL OR mode NOT IN ('smart', 'ordinary', 'shadow')),"
    " coalesce(sum(round(oil_ml * 1000)::bigint), 0)::bigint,"
    " coalesce(sum(round(baseline_ml * 1000)::bigint), 0)::bigint,"
    " coalesce(sum(round(run_s * 1000)::bigint), 0)::bigint,"
    " count(*) FILTER (WHERE baseline_ml IS NULL)"
)
PG_ROLLUP_ADD = (
    " ON CONFLICT (machine, day) DO UPDATE SET site = excluded.site,"
    " cycles = d.cycles + excluded.cycles,"
    " cycles_smart = d.cycles_smart + excluded.cycles_smart,"
    " cycles_ordinary = d.cycles_ordinary + excluded.cycles_ordinary,"
    " cycles_shadow = d.cycles_shadow + excluded.cycles_shadow,"
    " cycles_other = d.cycles_other + excluded.cycles_other,"
    " oil_ul = d.oil_ul + excluded.oil_ul, baseline_ul = d.baseline_ul + excluded.baseline_ul,"
    " run_ms = d.run_ms + excluded.run_ms,"
    " cycles_no_baseline = d.cycles_no_baseline + excluded.cycles_no_baseline"
)

# One statement: the events really inserted (RETURNING skips the conflicts) feed the
# rollup's upsert; the statement returns the new event ids.
# A batch's events reach the server by binary COPY into a session's temporary table
# (psycopg's C copy: half the client's time of array parameters), emptied at commit
PG_BATCH_COLUMNS = ("time, event_id, site, machine, kind, seq, mode, level, oil_ml,"
                    " baseline_ml, run_s, payload, received_at")
PG_BATCH_TYPES = ["timestamptz", "text", "text", "text", "text", "int8", "text", "int2",
                  "float8", "float8", "float8", "jsonb", "timestamptz"]
PG_BATCH_TABLE = (
    "CREATE TEMPORARY TABLE IF NOT EXISTS guidelube_batch (time timestamptz, event_id text,"
    " site text, machine text, kind text, seq int8, mode text, level int2, oil_ml float8,"
    " baseline_ml float8, run_s float8, payload jsonb, received_at timestamptz)"
    " ON COMMIT DELETE ROWS"
)
PG_WRITE_EVENTS = (
    "WITH ins AS (INSERT INTO guidelube_events (time, event_id, site, machine, kind, seq,"
    " mode, level, oil_ml, baseline_ml, run_s, payload, received_at) SELECT "
    + PG_BATCH_COLUMNS + " FROM guidelube_batch"
    " ON CONFLICT DO NOTHING RETURNING event_id, time, site, machine, kind, mode, oil_ml,"
    " baseline_ml, run_s),"
    " up AS (INSERT INTO guidelube_oil_daily AS d (" + ROLLUP_COLUMNS + ")"
    " SELECT " + PG_ROLLUP_AGG + " FROM ins WHERE kind = 'lube' GROUP BY 1, 2"
    " ORDER BY 1, 2, 3" + PG_ROLLUP_ADD + ")"
    " SELECT event_id FROM ins"
)
PG_WRITE_TELEMETRY = (
    "INSERT INTO guidelube_telemetry (time, machine, site, sample_time, seq, level, pri_s,"
    " im_a, payload) SELECT * FROM unnest(%b::timestamptz[], %b::text[], %b::text[],"
    " %b::timestamptz[], %b::bigint[], %b::smallint[], %b::float8[], %b::float8[],"
    " %b::jsonb[]) ON CONFLICT DO NOTHING"
)
PG_WRITE_STATE = (
    "INSERT INTO guidelube_state (time, machine, site, sample_time, online, payload)"
    " SELECT * FROM unnest(%b::timestamptz[], %b::text[], %b::text[], %b::timestamptz[],"
    " %b::bool[], %b::jsonb[]) ON CONFLICT DO NOTHING"
)
PG_WRITE_STATE_LAST = (
    "INSERT INTO guidelube_state_last AS s (site, machine, time, online, payload)"
    " SELECT * FROM unnest(%b::text[], %b::text[], %b::timestamptz[], %b::bool[],"
    " %b::jsonb[]) ON CONFLICT (site, machine) DO UPDATE SET time = excluded.time,"
    " online = excluded.online, payload = excluded.payload WHERE excluded.time >= s.time"
)
# Oil per machine and day: whole days from the rollup (its packed rows, a machine's days in
# one bytea), and the first, partial day (when --since is not a midnight) from the raw
# events, packed alike and put before the machine's whole days
# The days are aggregated in the order the sorted subquery gives them (the key's index-only
# scan): an ORDER BY inside string_agg made PostgreSQL 15 sort every machine's days again
# (+40 % of the server's time); the order is checked when the days are unpacked
PG_OIL_ROLLUP = (
    "SELECT machine, string_agg(oil_packed, '') FROM (SELECT machine, oil_packed"
    " FROM guidelube_oil_daily WHERE day >= %(first_full_day)s{machine}"
    " ORDER BY machine, day) AS d GROUP BY machine"
)
PG_OIL_PARTIAL = (
    "SELECT machine, " + PG_OIL_PACK + " FROM (SELECT " + PG_ROLLUP_AGG
    + " FROM guidelube_events WHERE kind = 'lube' AND time >= %(since)s"
    " AND time < %(first_full)s{machine} GROUP BY 1, 2) AS p (" + ROLLUP_COLUMNS + ")"
)
PG_OIL_WITH_PARTIAL = (
    "SELECT machine, coalesce(p.packed, '') || coalesce(r.packed, '')"
    " FROM (" + PG_OIL_ROLLUP + ") AS r (machine, packed)"
    " FULL JOIN (" + PG_OIL_PARTIAL + ") AS p (machine, packed) USING (machine)"
)


def _pg_error_text(exc: Exception) -> str:
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


class PostgresStore(Store):
    placeholder = "%s"

    def __init__(self, url: str, *, create: bool = True, check: bool = True) -> None:
        try:
            import psycopg
        except ImportError:
            from guidelube.errors import MissingExtraError

            raise MissingExtraError("fleet store", "psycopg") from None
        self._psycopg = psycopg
        self.url = url
        self._months: set[tuple[str, date]] = set()
        self._batch_table = False
        try:
            self.conn = psycopg.connect(url, connect_timeout=5)
        except psycopg.Error as exc:
            raise GuidelubeError(
                f"cannot use PostgreSQL at {redact(url)}: {_pg_error_text(exc)}"
            ) from None
        self.conn.autocommit = True
        self.settings = {k: v[0] for k, v in SETTINGS.items()}
        if not check:
            return  # `fleet db init|migrate`: the caller decides
        try:
            version = self.version()
            if version == 0 and create:
                self.init()
            elif version < SCHEMA_VERSION:
                self.close()
                raise GuidelubeError(
                    f"{redact(url)}: the fleet store has schema version {version}, this tool "
                    f"needs {SCHEMA_VERSION}: run `guidelube fleet db migrate --db URL`"
                    if version else
                    f"{redact(url)}: no fleet store here: run `guidelube fleet db init --db URL`"
                )
            elif version > SCHEMA_VERSION:
                self.close()
                raise GuidelubeError(
                    f"{redact(url)}: the fleet store has schema version {version}, newer than "
                    f"this tool's {SCHEMA_VERSION}: upgrade guidelube-tools"
                )
            self.settings = self.read_settings()
        except psycopg.Error as exc:
            self.close()
            raise GuidelubeError(f"{redact(url)}: {_pg_error_text(exc)}") from None

    # -- schema -----------------------------------------------------------------------------
    def version(self) -> int:
        """The schema version here: 0 for none, 1 for the first unversioned events table."""
        row = self.conn.execute(
            "SELECT to_regclass('guidelube_schema') IS NOT NULL,"
            " to_regclass('guidelube_events') IS NOT NULL"
        ).fetchone()
        assert row is not None
        if row[0]:
            got = self.conn.execute("SELECT max(version) FROM guidelube_schema").fetchone()
            return int(got[0]) if got and got[0] is not None else 0
        return 1 if row[1] else 0

    def init(self) -> int:
        """Make the schema where there is none; returns the version now. Idempotent."""
        version = self.version()
        if version == 1:
            raise GuidelubeError(
                f"{redact(self.url)}: holds a version 1 event table: run "
                "`guidelube fleet db migrate --db URL`"
            )
        if version >= SCHEMA_VERSION:
            return version
        with self.conn.transaction():
            self.conn.execute("SELECT pg_advisory_xact_lock(727274)")
            if self.version() == 0:
                for ddl in PG_SCHEMA:
                    self.conn.execute(ddl)
                self._defaults()
                self.conn.execute(
                    "INSERT INTO guidelube_schema (version, note) VALUES (%s, 'init')",
                    (SCHEMA_VERSION,),
                )
        return SCHEMA_VERSION

    def migrate(self) -> tuple[int, int]:
        """Bring the schema to this tool's version: (from, to), in one transaction. Version
        1's events are copied into the partitioned table and counted into the rollup; version
        2's rollup gets its packed row and covering key (the table is rewritten)."""
        before = self.version()
        if before == 0:
            return 0, self.init()
        if before >= SCHEMA_VERSION:
            return before, before
        with self.conn.transaction():
            self.conn.execute("SELECT pg_advisory_xact_lock(727274)")
            before = self.version()  # another migrate may have run while this one waited
            if before >= SCHEMA_VERSION:
                return before, before
            if before == 1:
                self._migrate_from_1()
            else:
                for ddl in PG_MIGRATE_3:
                    self.conn.execute(ddl)
            self.conn.execute(
                "INSERT INTO guidelube_schema (version, note) VALUES (%s, %s)",
                (SCHEMA_VERSION, f"migrated from {before}"),
            )
        # the rewritten rollup has no visibility map yet: without it the key's index-only
        # scan would visit the heap for every row until autovacuum came by
        self.conn.execute("VACUUM (ANALYZE) guidelube_oil_daily")
        return before, SCHEMA_VERSION

    def _migrate_from_1(self) -> None:
        self.conn.execute("ALTER TABLE guidelube_events RENAME TO guidelube_events_v1")
        self.conn.execute("ALTER INDEX IF EXISTS guidelube_events_mt"
                          " RENAME TO guidelube_events_v1_mt")
        for ddl in PG_SCHEMA:
            self.conn.execute(ddl)
        self._defaults()
        months = self.conn.execute(
            "SELECT DISTINCT date_trunc('month', to_timestamp(time) AT TIME ZONE 'UTC')::date"
            " FROM guidelube_events_v1"
        ).fetchall()
        for (m,) in months:
            self._create_partition("guidelube_events", m)
        num = "CASE WHEN jsonb_typeof(p->'{0}') = 'number' THEN (p->>'{0}')::float8 END"
        self.conn.execute(
            "WITH old AS (SELECT *, payload::jsonb AS p FROM guidelube_events_v1),"
            " ins AS (INSERT INTO guidelube_events (time, event_id, site, machine, kind,"
            " seq, mode, level, oil_ml, baseline_ml, run_s, payload, received_at)"
            " SELECT to_timestamp(time), event_id, site, machine, kind, seq, mode,"
            " CASE WHEN jsonb_typeof(p->'level') = 'number' THEN"
            " round((p->>'level')::numeric)::smallint END, oil_ml,"
            f" CASE WHEN ({num.format('run_s')}) >= 0 THEN ({num.format('baseline_ml')})"
            " END, CASE WHEN (" + num.format("baseline_ml") + ") >= 0 THEN ("
            + num.format("run_s") + ") END,"
            f" p - '{{{','.join(EVENT_COLUMNS)}}}'::text[],"
            " to_timestamp(received_at) FROM old ON CONFLICT DO NOTHING"
            " RETURNING time, site, machine, kind, mode, oil_ml, baseline_ml, run_s)"
            " INSERT INTO guidelube_oil_daily (" + ROLLUP_COLUMNS + ")"
            " SELECT " + PG_ROLLUP_AGG + " FROM ins WHERE kind = 'lube' GROUP BY 1, 2"
        )
        self.conn.execute("DROP TABLE guidelube_events_v1")

    def _defaults(self) -> None:
        for name, (default, _meaning) in SETTINGS.items():
            self.conn.execute(
                "INSERT INTO guidelube_settings (name, value) VALUES (%s, %s)"
                " ON CONFLICT (name) DO NOTHING", (name, default),
            )

    def read_settings(self) -> dict[str, str]:
        rows = self.conn.execute("SELECT name, value FROM guidelube_settings").fetchall()
        return {**{k: v[0] for k, v in SETTINGS.items()}, **{str(n): str(v) for n, v in rows}}

    def set_settings(self, values: dict[str, str]) -> None:
        with self.conn.transaction():
            for name, value in values.items():
                self.conn.execute(
                    "INSERT INTO guidelube_settings (name, value) VALUES (%s, %s)"
                    " ON CONFLICT (name) DO UPDATE SET value = excluded.value",
                    (name, parse_setting(name, value)),
                )
        self.settings = self.read_settings()

    # -- partitions -------------------------------------------------------------------------
    def _create_partition(self, table: str, month: date) -> None:
        name = f"{table}_p{month:%Y_%m}"
        self.conn.execute(
            f"CREATE TABLE IF NOT EXISTS {name} PARTITION OF {table} FOR VALUES FROM"
            f" ('{month.isoformat()}+00') TO ('{_next_month(month).isoformat()}+00')"
        )

    def _ensure_partitions(self, table: str, times: Sequence[float]) -> None:
        months = {_month(t) for t in times} - {m for t, m in self._months if t == table}
        if not months:
            return
        with self.conn.transaction():
            # two recorders creating the same partition would fail; one at a time
            self.conn.execute("SELECT pg_advisory_xact_lock(727275)")
            for m in sorted(months):
                self._create_partition(table, m)
        self._months.update((table, m) for m in months)

    def partitions(self) -> list[tuple[str, str]]:
        """(table, partition) of every partition, oldest first."""
        rows = self.conn.execute(
            "SELECT p.relname, c.relname FROM pg_inherits i JOIN pg_class c ON c.oid ="
            " i.inhrelid JOIN pg_class p ON p.oid = i.inhparent WHERE p.relname = ANY(%s)"
            " ORDER BY 1, 2", (list(PARTITIONED),),
        ).fetchall()
        return [(str(a), str(b)) for a, b in rows]

    def prune(self, now: float) -> list[str]:
        """Drop the partitions wholly older than their table's retention; their names."""
        keep = {"guidelube_events": self.setting_s("keep_events_days"),
                "guidelube_telemetry": self.setting_s("keep_telemetry_days"),
                "guidelube_state": self.setting_s("keep_state_days")}
        dropped = []
        for table, part in self.partitions():
            days = keep[table]
            try:
                year, month = int(part[-7:-3]), int(part[-2:])
            except ValueError:
                continue  # not one of ours
            upper = datetime.combine(_next_month(date(year, month, 1)), datetime.min.time(), UTC)
            if days > 0 and upper.timestamp() <= now - days * 86400:
                with self.conn.transaction():
                    self.conn.execute(f"DROP TABLE {part}")
                self._months.discard((table, date(year, month, 1)))
                dropped.append(part)
        return dropped

    # -- writing ----------------------------------------------------------------------------
    def write(self, batch: Batch) -> Written:
        """One batch in one transaction (retried once after a deadlock with another
        recorder); nothing of it is stored when this raises."""
        psycopg = self._psycopg
        tele, states = self._downsampled(batch)
        every_t, every_s = self.setting_s("telemetry_every_s"), self.setting_s("state_every_s")
        self._ensure_partitions("guidelube_events", [e.time for e in batch.events])
        self._ensure_partitions("guidelube_telemetry", [_bucket(t.time, every_t) for t in tele])
        if every_s > 0:
            self._ensure_partitions("guidelube_state",
                                    [_bucket(s.time, every_s) for s in states])
        if batch.events and not self._batch_table:
            # outside the batch's transaction: a refused batch must not take it along
            self.conn.execute(PG_BATCH_TABLE)
            self._batch_table = True
        for attempt in (1, 2):
            try:
                with self.conn.transaction():
                    return self._write(batch, tele, states, every_t, every_s)
            except (psycopg.errors.DeadlockDetected, psycopg.errors.SerializationFailure):
                if attempt == 2:
                    raise
        raise AssertionError("unreachable")

    def _write(self, batch: Batch, tele: list[TelemetryRow], states: list[StateRow],
               every_t: float, every_s: float) -> Written:
        from psycopg.types.json import Jsonb

        new: list[str] = []
        ev = sorted({e.event_id: e for e in batch.events}.values(), key=lambda e: e.event_id)
        if ev:
            cur = self.conn.cursor()
            with cur.copy(f"COPY guidelube_batch ({PG_BATCH_COLUMNS}) FROM STDIN"
                          " (FORMAT BINARY)") as copy:
                copy.set_types(PG_BATCH_TYPES)
                for e in ev:
                    copy.write_row((
                        datetime.fromtimestamp(e.time, UTC), e.event_id, e.site, e.machine,
                        e.kind, e.seq, e.mode, e.level, e.oil_ml, e.baseline_ml, e.run_s,
                        Jsonb(e.payload) if e.payload is not None else None,
                        datetime.fromtimestamp(e.received_at, UTC)))
            cur.execute(PG_WRITE_EVENTS, binary=True)
            new = [str(r[0]) for r in cur.fetchall()]
        tele_n = 0
        if tele:
            cur = self.conn.execute(PG_WRITE_TELEMETRY, binary=True, params=(
                [datetime.fromtimestamp(_bucket(t.time, every_t), UTC) for t in tele],
                [t.machine for t in tele], [t.site for t in tele],
                [datetime.fromtimestamp(t.time, UTC) for t in tele], [t.seq for t in tele],
                [t.level for t in tele], [t.pri_s for t in tele], [t.im_a for t in tele],
                [Jsonb(t.payload) if t.payload is not None else None for t in tele],
            ))
            tele_n = cur.rowcount
        state_n = 0
        if states:
            if every_s > 0:
                cur = self.conn.execute(PG_WRITE_STATE, binary=True, params=(
                    [datetime.fromtimestamp(_bucket(s.time, every_s), UTC) for s in states],
                    [s.machine for s in states], [s.site for s in states],
                    [datetime.fromtimestamp(s.time, UTC) for s in states],
                    [s.online for s in states], [Jsonb(s.payload) for s in states],
                ))
                state_n = cur.rowcount
            last: dict[tuple[str, str], StateRow] = {}
            for s in states:
                k = (s.site, s.machine)
                if k not in last or s.time >= last[k].time:
                    last[k] = s
            rows = [last[k] for k in sorted(last)]
            self.conn.execute(PG_WRITE_STATE_LAST, binary=True, params=(
                [s.site for s in rows], [s.machine for s in rows],
                [datetime.fromtimestamp(s.time, UTC) for s in rows],
                [s.online for s in rows], [Jsonb(s.payload) for s in rows],
            ))
        return Written(new, len(batch.events) - len(new), tele_n, state_n)

    # -- reading ----------------------------------------------------------------------------
    def oil_days(self, since: float, machine: str | None = None) -> list[MachineDays]:
        first_full = _day_start(since)
        if first_full < since:
            first_full += 86400.0
        params = {"since": datetime.fromtimestamp(since, UTC),
                  "first_full": datetime.fromtimestamp(first_full, UTC),
                  "first_full_day": datetime.fromtimestamp(first_full, UTC).date(),
                  "machine": machine}
        # no `machine = %s OR %s IS NULL`: a prepared plan could not use the index with it
        only = " AND machine = %(machine)s" if machine else ""
        sql = PG_OIL_WITH_PARTIAL if first_full > since else PG_OIL_ROLLUP
        # never prepared (psycopg prepares a query run 5 times on a connection): the plan
        # for "day >= $1" PostgreSQL then keeps guesses a third of the rows, and sorted a
        # year read through the day index (260 ms) instead of the key's index-only scan
        rows = self.conn.execute(
            sql.format(machine=only), params, binary=True, prepare=False).fetchall()
        # by machine as Python orders text, not a collation (SQLite's binary order)
        return [MachineDays.from_packed(m, packed) for m, packed in sorted(rows)]

    def last_states(self, site: str | None = None) -> list[dict[str, Any]]:
        rows = self.conn.execute(
            "SELECT payload FROM guidelube_state_last WHERE (%s::text IS NULL OR site = %s)"
            " ORDER BY site, machine", (site, site),
        ).fetchall()
        return [dict(r[0]) for r in rows]

    def events(self, since: float, until: float | None, machine: str | None,
               kind: str | None, mode: str | None = None) -> Iterator[tuple[Any, ...]]:
        """Events in time order for the CSV export and the shadow figures of `fleet oil`,
        streamed from a server-side cursor."""
        with self.conn.transaction(), self.conn.cursor(name="guidelube_export") as cur:
            cur.execute(
                "SELECT extract(epoch FROM time)::float8, site, machine, kind, seq, event_id,"
                " mode, level, oil_ml, baseline_ml, run_s, payload::text FROM guidelube_events"
                " WHERE time >= %s AND (%s::timestamptz IS NULL OR time < %s)"
                " AND (%s::text IS NULL OR machine = %s) AND (%s::text IS NULL OR kind = %s)"
                " AND (%s::text IS NULL OR mode = %s)"
                " ORDER BY time, machine, seq",
                (datetime.fromtimestamp(since, UTC),
                 *[datetime.fromtimestamp(until, UTC) if until is not None else None] * 2,
                 machine, machine, kind, kind, mode, mode),
            )
            yield from cur

    def counts(self) -> dict[str, int]:
        out = {}
        for table in ("guidelube_events", "guidelube_oil_daily", "guidelube_telemetry",
                      "guidelube_state", "guidelube_state_last"):
            row = self.conn.execute(f"SELECT count(*) FROM {table}").fetchone()
            out[table] = int(row[0]) if row else 0
        return out

    def query(self, sql: str, params: Sequence[Any] = ()) -> list[tuple[Any, ...]]:
        return [tuple(r) for r in self.conn.execute(sql, params).fetchall()]

    def close(self) -> None:
        self.conn.close()


# -- SQLite ----------------------------------------------------------------------------------
SQLITE_V2 = [
    "CREATE TABLE IF NOT EXISTS guidelube_schema (version INTEGER NOT NULL,"
    " applied_at REAL NOT NULL DEFAULT (unixepoch()), note TEXT NOT NULL)",
    "CREATE TABLE IF NOT EXISTS guidelube_settings (name TEXT PRIMARY KEY, value TEXT NOT NULL)",
    "CREATE TABLE IF NOT EXISTS guidelube_events ("
    " event_id TEXT PRIMARY KEY, site TEXT NOT NULL, machine TEXT NOT NULL, kind TEXT NOT NULL,"
    " seq INTEGER NOT NULL, time REAL NOT NULL, mode TEXT, level INTEGER, oil_ml REAL,"
    " baseline_ml REAL, run_s REAL, payload TEXT, received_at REAL NOT NULL)",
    "CREATE INDEX IF NOT EXISTS guidelube_events_machine_time ON guidelube_events"
    " (machine, time)",
    "CREATE INDEX IF NOT EXISTS guidelube_events_time ON guidelube_events (time)",
    "CREATE TABLE IF NOT EXISTS guidelube_oil_daily ("
    " machine TEXT NOT NULL, day TEXT NOT NULL, site TEXT NOT NULL, cycles INTEGER NOT NULL,"
    " cycles_smart INTEGER NOT NULL, cycles_ordinary INTEGER NOT NULL,"
    " cycles_shadow INTEGER NOT NULL, cycles_other INTEGER NOT NULL, oil_ul INTEGER NOT NULL,"
    " baseline_ul INTEGER NOT NULL, run_ms INTEGER NOT NULL, cycles_no_baseline INTEGER NOT NULL,"
    " PRIMARY KEY (machine, day))",
    "CREATE TABLE IF NOT EXISTS guidelube_telemetry ("
    " time REAL NOT NULL, machine TEXT NOT NULL, site TEXT NOT NULL, sample_time REAL NOT NULL,"
    " seq INTEGER NOT NULL, level INTEGER, pri_s REAL, im_a REAL, payload TEXT,"
    " PRIMARY KEY (machine, time, site))",
    "CREATE TABLE IF NOT EXISTS guidelube_state ("
    " time REAL NOT NULL, machine TEXT NOT NULL, site TEXT NOT NULL, sample_time REAL NOT NULL,"
    " online INTEGER NOT NULL, payload TEXT NOT NULL, PRIMARY KEY (machine, time, site))",
    "CREATE TABLE IF NOT EXISTS guidelube_state_last ("
    " site TEXT NOT NULL, machine TEXT NOT NULL, time REAL NOT NULL, online INTEGER NOT NULL,"
    " payload TEXT NOT NULL, PRIMARY KEY (site, machine))",
]
SQLITE_ROLLUP_UPSERT = (
    "INSERT INTO guidelube_oil_daily AS d (" + ROLLUP_COLUMNS + ")"
    " VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)" + PG_ROLLUP_ADD
)
# the rollup's figures of the raw events, per machine, day and site (the partial first day)
SQLITE_ROLLUP_AGG = (
    "machine, date(time, 'unixepoch'), max(site), count(*), sum(mode IS 'smart'),"
    " sum(mode IS 'ordinary'), sum(mode IS 'shadow'),"
    " sum(mode IS NULL OR mode NOT IN ('smart', 'ordinary', 'shadow')),"
    " coalesce(sum(round(oil_ml * 1000)), 0), coalesce(sum(round(baseline_ml * 1000)), 0),"
    " coalesce(sum(round(run_s * 1000)), 0), sum(baseline_ml IS NULL)"
)


class SqliteStore(Store):
    placeholder = "?"

    def __init__(self, path: str, *, create: bool = True, check: bool = True) -> None:
        self.url = path
        self.settings = {k: v[0] for k, v in SETTINGS.items()}
        try:
            self.conn = sqlite3.connect(path, check_same_thread=False, timeout=30,
                                        isolation_level=None)
            self.conn.execute("PRAGMA journal_mode=WAL")
            if not check:
                return
            version = self.version()
            if version == 0 and create:
                self.init()
            elif version == 0:
                raise GuidelubeError(f"{path}: no fleet store here (run `guidelube fleet "
                                     "record` or `guidelube fleet db init` first)")
            elif version == 1:
                # a laptop's file is migrated in place: one user, no downtime to plan
                self.migrate()
            elif version > SQLITE_SCHEMA_VERSION:
                raise GuidelubeError(
                    f"{path}: the fleet store has schema version {version}, newer than this "
                    f"tool's {SQLITE_SCHEMA_VERSION}: upgrade guidelube-tools"
                )
            self.settings = self.read_settings()
        except sqlite3.Error as exc:
            raise GuidelubeError(f"{path}: cannot open the event database: {exc}") from None

    def version(self) -> int:
        names = {r[0] for r in self.conn.execute(
            "SELECT name FROM sqlite_master WHERE type = 'table'")}
        if "guidelube_schema" in names:
            got = self.conn.execute("SELECT max(version) FROM guidelube_schema").fetchone()
            return int(got[0]) if got and got[0] is not None else 0
        return 1 if "guidelube_events" in names else 0

    def init(self) -> int:
        version = self.version()
        if version == 1:
            return self.migrate()[1]
        if version >= SQLITE_SCHEMA_VERSION:
            return version
        self.conn.execute("BEGIN IMMEDIATE")
        try:
            for ddl in SQLITE_V2:
                self.conn.execute(ddl)
            self._defaults()
            self.conn.execute("INSERT INTO guidelube_schema (version, note) VALUES (?, 'init')",
                              (SQLITE_SCHEMA_VERSION,))
            self.conn.execute("COMMIT")
        except BaseException:
            self.conn.execute("ROLLBACK")
            raise
        return SQLITE_SCHEMA_VERSION

    def migrate(self) -> tuple[int, int]:
        before = self.version()
        if before == 0:
            return 0, self.init()
        if before >= SQLITE_SCHEMA_VERSION:
            return before, before
        self.conn.execute("BEGIN IMMEDIATE")
        try:
            self.conn.execute("ALTER TABLE guidelube_events RENAME TO guidelube_events_v1")
            self.conn.execute("DROP INDEX IF EXISTS guidelube_events_mt")
            for ddl in SQLITE_V2:
                self.conn.execute(ddl)
            self._defaults()
            old = self.conn.execute(
                "SELECT event_id, site, machine, kind, seq, time, mode, oil_ml, payload,"
                " received_at FROM guidelube_events_v1").fetchall()
            rows = []
            for event_id, site, machine, kind, seq, t, mode, oil, payload, received in old:
                try:
                    body = json.loads(payload)
                except (TypeError, ValueError):
                    body = {}
                body = body if isinstance(body, dict) else {}
                rows.append(event_from_body(body, event_id=event_id, site=site,
                                            machine=machine, kind=kind, seq=seq, time=t,
                                            mode=mode, oil_ml=oil, received_at=received,
                                            payload_mode=self._setting_now("payload")))
            self._insert_events(rows)
            self.conn.execute("DROP TABLE guidelube_events_v1")
            self.conn.execute(
                "INSERT INTO guidelube_schema (version, note) VALUES (?, 'migrated from 1')",
                (SQLITE_SCHEMA_VERSION,))
            self.conn.execute("COMMIT")
        except BaseException:
            self.conn.execute("ROLLBACK")
            raise
        return before, SQLITE_SCHEMA_VERSION

    def _setting_now(self, name: str) -> str:
        row = self.conn.execute("SELECT value FROM guidelube_settings WHERE name = ?",
                                (name,)).fetchone()
        return str(row[0]) if row else SETTINGS[name][0]

    def _defaults(self) -> None:
        self.conn.executemany(
            "INSERT INTO guidelube_settings (name, value) VALUES (?, ?)"
            " ON CONFLICT (name) DO NOTHING", [(k, v[0]) for k, v in SETTINGS.items()])

    def read_settings(self) -> dict[str, str]:
        if self.version() < 2:
            return {k: v[0] for k, v in SETTINGS.items()}
        rows = self.conn.execute("SELECT name, value FROM guidelube_settings").fetchall()
        return {**{k: v[0] for k, v in SETTINGS.items()}, **{str(n): str(v) for n, v in rows}}

    def set_settings(self, values: dict[str, str]) -> None:
        checked = [(n, parse_setting(n, v)) for n, v in values.items()]
        self.conn.execute("BEGIN IMMEDIATE")
        self.conn.executemany(
            "INSERT INTO guidelube_settings (name, value) VALUES (?, ?)"
            " ON CONFLICT (name) DO UPDATE SET value = excluded.value", checked)
        self.conn.execute("COMMIT")
        self.settings = self.read_settings()

    def prune(self, now: float) -> list[str]:
        """SQLite has no partitions: rows older than the retention are deleted."""
        out = []
        for table, name in (("guidelube_events", "keep_events_days"),
                            ("guidelube_telemetry", "keep_telemetry_days"),
                            ("guidelube_state", "keep_state_days")):
            days = self.setting_s(name)
            if days > 0:
                cur = self.conn.execute(f"DELETE FROM {table} WHERE time < ?",
                                        (now - days * 86400,))
                if cur.rowcount:
                    out.append(f"{table}: {cur.rowcount} row(s)")
        return out

    def _insert_events(self, events: Sequence[EventRow]) -> list[str]:
        new = []
        rollup: dict[tuple[str, str], list[int]] = {}
        sites: dict[tuple[str, str], str] = {}
        for e in events:
            cur = self.conn.execute(
                "INSERT INTO guidelube_events (event_id, site, machine, kind, seq, time, mode,"
                " level, oil_ml, baseline_ml, run_s, payload, received_at)"
                " VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?) ON CONFLICT DO NOTHING",
                (e.event_id, e.site, e.machine, e.kind, e.seq, e.time, e.mode, e.level,
                 e.oil_ml, e.baseline_ml, e.run_s,
                 json.dumps(e.payload, sort_keys=True) if e.payload is not None else None,
                 e.received_at))
            if cur.rowcount != 1:
                continue
            new.append(e.event_id)
            if e.kind != "lube":
                continue
            day = datetime.fromtimestamp(e.time, UTC).date().isoformat()
            # cycles, smart, ordinary, shadow, other, oil, baseline, run_s, no baseline
            acc = rollup.setdefault((e.machine, day), [0] * 9)
            sites[(e.machine, day)] = e.site
            acc[0] += 1
            acc[1 + (MODES.index(e.mode) if e.mode in MODES else 3)] += 1
            acc[5] += round((e.oil_ml or 0.0) * 1000)
            if e.baseline_ml is None:
                acc[8] += 1
            else:
                acc[6] += round(e.baseline_ml * 1000)
                acc[7] += round((e.run_s or 0.0) * 1000)
        self.conn.executemany(SQLITE_ROLLUP_UPSERT,
                              [(*k, sites[k], *v) for k, v in sorted(rollup.items())])
        return new

    def write(self, batch: Batch) -> Written:
        tele, states = self._downsampled(batch)
        every_t, every_s = self.setting_s("telemetry_every_s"), self.setting_s("state_every_s")
        self.conn.execute("BEGIN IMMEDIATE")
        try:
            new = self._insert_events(list({e.event_id: e for e in batch.events}.values()))
            tele_n = 0
            for t in tele:
                tele_n += self.conn.execute(
                    "INSERT INTO guidelube_telemetry (time, machine, site, sample_time, seq,"
                    " level, pri_s, im_a, payload) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)"
                    " ON CONFLICT DO NOTHING",
                    (_bucket(t.time, every_t), t.machine, t.site, t.time, t.seq, t.level,
                     t.pri_s, t.im_a, json.dumps(t.payload) if t.payload is not None else None),
                ).rowcount
            state_n = 0
            for s in states:
                if every_s > 0:
                    state_n += self.conn.execute(
                        "INSERT INTO guidelube_state (time, machine, site, sample_time, online,"
                        " payload) VALUES (?, ?, ?, ?, ?, ?) ON CONFLICT DO NOTHING",
                        (_bucket(s.time, every_s), s.machine, s.site, s.time, int(s.online),
                         json.dumps(s.payload)),
                    ).rowcount
                self.conn.execute(
                    "INSERT INTO guidelube_state_last AS l (site, machine, time, online, payload)"
                    " VALUES (?, ?, ?, ?, ?) ON CONFLICT (site, machine) DO UPDATE SET"
                    " time = excluded.time, online = excluded.online, payload = excluded.payload"
                    " WHERE excluded.time >= l.time",
                    (s.site, s.machine, s.time, int(s.online), json.dumps(s.payload)))
            self.conn.execute("COMMIT")
        except BaseException:
            self.conn.execute("ROLLBACK")
            raise
        return Written(new, len(batch.events) - len(new), tele_n, state_n)

    def oil_days(self, since: float, machine: str | None = None) -> list[MachineDays]:
        first_full = _day_start(since)
        if first_full < since:
            first_full += 86400.0
        first_day = datetime.fromtimestamp(first_full, UTC).date().isoformat()
        params = {"first_day": first_day, "since": since, "first_full": first_full,
                  "machine": machine}
        parts = ("SELECT " + ROLLUP_COLUMNS + " FROM guidelube_oil_daily"
                 " WHERE day >= :first_day AND (:machine IS NULL OR machine = :machine)")
        if first_full > since:
            parts += (" UNION ALL SELECT " + SQLITE_ROLLUP_AGG + " FROM guidelube_events"
                      " WHERE kind = 'lube' AND time >= :since AND time < :first_full"
                      " AND (:machine IS NULL OR machine = :machine) GROUP BY 1, 2")
        # the day as days since 1970-01-01, as PostgreSQL packs it (julianday of a date is
        # its midnight, x.5)
        return MachineDays.from_rows(self.conn.execute(
            "SELECT machine, CAST(julianday(day) - 2440587.5 AS INTEGER), cycles,"
            " cycles_smart, cycles_ordinary, cycles_shadow, cycles_other, oil_ul / 1000.0,"
            " baseline_ul / 1000.0, run_ms / 1000.0, cycles_no_baseline"
            f" FROM ({parts}) ORDER BY machine, day", params,
        ))

    def last_states(self, site: str | None = None) -> list[dict[str, Any]]:
        rows = self.conn.execute(
            "SELECT payload FROM guidelube_state_last WHERE (? IS NULL OR site = ?)"
            " ORDER BY site, machine", (site, site)).fetchall()
        return [json.loads(r[0]) for r in rows]

    def events(self, since: float, until: float | None, machine: str | None,
               kind: str | None, mode: str | None = None) -> Iterator[tuple[Any, ...]]:
        yield from self.conn.execute(
            "SELECT time, site, machine, kind, seq, event_id, mode, level, oil_ml, baseline_ml,"
            " run_s, payload FROM guidelube_events WHERE time >= ? AND (? IS NULL OR time < ?)"
            " AND (? IS NULL OR machine = ?) AND (? IS NULL OR kind = ?)"
            " AND (? IS NULL OR mode = ?)"
            " ORDER BY time, machine, seq",
            (since, until, until, machine, machine, kind, kind, mode, mode))

    def counts(self) -> dict[str, int]:
        return {t: int(self.conn.execute(f"SELECT count(*) FROM {t}").fetchone()[0])
                for t in ("guidelube_events", "guidelube_oil_daily", "guidelube_telemetry",
                          "guidelube_state", "guidelube_state_last")}

    def query(self, sql: str, params: Sequence[Any] = ()) -> list[tuple[Any, ...]]:
        return [tuple(r) for r in self.conn.execute(sql, tuple(params)).fetchall()]

    def close(self) -> None:
        self.conn.close()


def redact(url: str) -> str:
    if "@" in url and "://" in url:
        scheme, rest = url.split("://", 1)
        creds, host = rest.split("@", 1)
        return f"{scheme}://{creds.split(':', 1)[0]}@{host}" if ":" in creds else url
    return url


def is_postgres(target: str) -> bool:
    return target.startswith(("postgresql://", "postgres://"))


def open_store(target: str, *, create: bool = True,
               check: bool = True) -> PostgresStore | SqliteStore:
    """The store at a postgresql:// URL or an SQLite file; `create` makes the schema where
    there is none (the recorder), otherwise a missing schema is an error (the reports)."""
    if is_postgres(target):
        return PostgresStore(target, create=create, check=check)
    return SqliteStore(target, create=create, check=check)


# -- messages -> rows ------------------------------------------------------------------------
def _num(v: Any) -> float | None:
    if isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v):
        return float(v)
    return None


def event_from_body(body: dict[str, Any], *, event_id: str, site: str, machine: str, kind: str,
                    seq: int, time: float, mode: Any, oil_ml: Any, received_at: float,
                    payload_mode: str) -> EventRow:
    base, run_s = _num(body.get("baseline_ml")), _num(body.get("run_s"))
    if base is None or run_s is None or not (0 <= base <= 1e9 and 0 <= run_s <= 1e9):
        base = run_s = None  # no machine-time baseline: the report counts one timer cycle
    level = body.get("level")
    return EventRow(
        event_id=event_id, site=site, machine=machine, kind=kind, seq=seq, time=float(time),
        mode=mode if isinstance(mode, str) else None,
        level=level if isinstance(level, int) and not isinstance(level, bool)
        and 0 <= level < 32768 else None,
        oil_ml=_num(oil_ml), baseline_ml=base, run_s=run_s,
        payload=compact(body, payload_mode),
        received_at=received_at,
    )
