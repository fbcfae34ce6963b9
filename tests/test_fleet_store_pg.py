"""The fleet store on a private PostgreSQL cluster (tests/pg_helpers.py): the schema made and
migrated by `fleet db`, monthly partitions, the daily oil rollup kept in the same statement
as the events so that a redelivered event is never counted twice, telemetry and state
downsampled into their own partitioned tables, retention, `fleet oil`, `fleet status --db`
and `fleet export` from the store; recorders in batches behind a real Mosquitto."""

from __future__ import annotations

import csv
import io
import json
import threading
import time
import uuid
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import psycopg
import pytest
from guidelube.cli import main
from guidelube_tools.fleet.connection import BrokerOptions
from guidelube_tools.fleet.record import parse_message, record
from guidelube_tools.fleet.store import Batch, PostgresStore, open_store
from mqtt_helpers import Broker, publish_once

DAY1 = datetime(2026, 12, 1, 8, 0, tzinfo=UTC).timestamp()
DAY = 86400.0


def lube(machine: str, seq: int, t: float, oil_ml: float, mode: str = "smart",
         baseline: tuple[float, float] | None = None) -> dict[str, Any]:
    e: dict[str, Any] = {"machine": machine, "event_id": f"{machine}-{seq}", "seq": seq,
                         "time": t, "mode": mode, "level": 2 if mode == "smart" else None,
                         "pri_s": 10.0, "oil_ml": oil_ml, "reasons": ["r1"]}
    if baseline is not None:
        e["run_s"], e["baseline_ml"] = baseline
    return e


def batch_of(events: list[dict[str, Any]], site: str = "s1") -> Batch:
    b = Batch()
    for e in events:
        row = parse_message(f"guidelube/v1/{site}/{e['machine']}/event/lube",
                            json.dumps(e).encode(), e["time"])
        assert row is not None
        b.events.append(row)  # type: ignore[arg-type]
    return b


def rollup(url: str) -> dict[tuple[str, str], tuple[int, float, float, int, int]]:
    """(machine, day) -> cycles, oil, baseline, cycles without one, smart cycles."""
    with psycopg.connect(url) as conn:
        rows = conn.execute(
            "SELECT machine, day::text, cycles, oil_ul / 1000.0, baseline_ul / 1000.0,"
            " cycles_no_baseline, cycles_smart FROM guidelube_oil_daily").fetchall()
    return {(m, d): (c, float(o), float(b), n, s) for m, d, c, o, b, n, s in rows}


def test_db_init_makes_a_versioned_partitioned_schema_and_is_idempotent(
    pg_url: str, capsys: Any
) -> None:
    assert main(["fleet", "db", "init", "--db", pg_url, "--json"]) == 0
    first = json.loads(capsys.readouterr().out)
    assert (first["schema_before"], first["schema"]) == (0, 3)
    assert main(["fleet", "db", "init", "--db", pg_url, "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["schema_before"] == 3
    assert main(["fleet", "db", "migrate", "--db", pg_url]) == 0
    assert "already at schema version 3" in capsys.readouterr().out
    with psycopg.connect(pg_url) as conn:
        kinds = dict(conn.execute(
            "SELECT relname, relkind::text FROM pg_class WHERE relname IN ('guidelube_events',"
            " 'guidelube_telemetry', 'guidelube_state', 'guidelube_oil_daily')").fetchall())
        versions = conn.execute("SELECT version FROM guidelube_schema").fetchall()
        pk = conn.execute(
            "SELECT pg_get_constraintdef(oid) FROM pg_constraint WHERE conrelid ="
            " 'guidelube_events'::regclass AND contype = 'p'").fetchone()
    assert kinds == {"guidelube_events": "p", "guidelube_telemetry": "p",
                     "guidelube_state": "p", "guidelube_oil_daily": "r"}
    assert versions == [(3,)]  # init twice recorded one version
    assert pk is not None and "time" in pk[0]  # the partition column is in the unique key


def test_db_settings_are_checked_and_stored(pg_url: str, capsys: Any) -> None:
    assert main(["fleet", "db", "init", "--db", pg_url, "--set", "telemetry_every_s=-5"]) == 2
    assert "telemetry_every_s = '-5': must be a number >= 0" in capsys.readouterr().err
    assert main(["fleet", "db", "init", "--db", pg_url, "--set", "colour=blue"]) == 2
    assert "unknown store setting 'colour'" in capsys.readouterr().err
    assert main(["fleet", "db", "init", "--db", pg_url, "--set", "keep_state_days=30",
                 "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["settings"]["keep_state_days"] == "30"


def test_a_redelivered_batch_is_stored_once_and_the_rollup_counts_it_once(pg_url: str) -> None:
    store = PostgresStore(pg_url)
    events = [lube("m1", 1, DAY1, 18.0, baseline=(330.0, 54.0)),
              lube("m1", 2, DAY1 + 330, 18.5, baseline=(330.0, 54.0)),
              lube("m1", 3, DAY1 + DAY, 54.0, "ordinary"),
              lube("m2", 1, DAY1 + 100, 43.2)]
    first = store.write(batch_of(events))
    # the broker delivers the first two again, with one new event, in one batch
    again = store.write(batch_of(events[:2] + [lube("m2", 2, DAY1 + 200, 10.1)]))
    # and the same event twice inside one batch
    twice = store.write(batch_of([lube("m2", 3, DAY1 + 300, 5.0)] * 2))
    store.close()
    assert (len(first.new_event_ids), first.duplicates) == (4, 0)
    assert (again.new_event_ids, again.duplicates) == (["m2-2"], 2)
    assert (twice.new_event_ids, twice.duplicates) == (["m2-3"], 1)
    r = rollup(pg_url)
    assert r[("m1", "2026-12-01")] == (2, 36.5, 108.0, 0, 2)
    assert r[("m1", "2026-12-02")] == (1, 54.0, 0.0, 1, 0)
    assert r[("m2", "2026-12-01")][0] == 3
    assert r[("m2", "2026-12-01")][1] == pytest.approx(58.3, abs=1e-9)


def test_events_land_in_monthly_partitions_and_prune_drops_old_ones(pg_url: str) -> None:
    store = PostgresStore(pg_url)
    nov = datetime(2026, 11, 30, 23, 59, 59, tzinfo=UTC).timestamp()
    store.write(batch_of([lube("m1", 1, nov, 9.0), lube("m1", 2, nov + 2, 9.0)]))
    parts = [p for t, p in store.partitions() if t == "guidelube_events"]
    assert parts == ["guidelube_events_p2026_11", "guidelube_events_p2026_12"]
    with psycopg.connect(pg_url) as conn:
        where = conn.execute(
            "SELECT tableoid::regclass::text, event_id FROM guidelube_events ORDER BY 2"
        ).fetchall()
    assert where == [("guidelube_events_p2026_11", "m1-1"), ("guidelube_events_p2026_12", "m1-2")]
    # nothing is dropped while retention is off (keep_events_days = 0) ...
    assert store.prune(nov + 400 * DAY) == []
    store.set_settings({"keep_events_days": "31"})
    # ... then only the partition whose every row is older than 31 days
    assert store.prune(datetime(2027, 1, 2, tzinfo=UTC).timestamp()) == [
        "guidelube_events_p2026_11"]
    assert [p for t, p in store.partitions() if t == "guidelube_events"] == [
        "guidelube_events_p2026_12"]
    # the daily rollup keeps the oil of the dropped month
    assert rollup(pg_url)[("m1", "2026-11-30")][:2] == (1, 9.0)
    store.close()


def test_telemetry_and_state_are_downsampled_per_machine_and_interval(pg_url: str) -> None:
    store = PostgresStore(pg_url)
    store.set_settings({"telemetry_every_s": "60", "state_every_s": "300"})
    b = Batch()
    for i in range(10):  # one telemetry every 20 s for 200 s: 60-s buckets 0..3 hold them
        row = parse_message("guidelube/v1/s1/m1/telemetry", json.dumps(
            {"machine": "m1", "event_id": f"t{i}", "seq": i + 1, "time": DAY1 + 20 * i,
             "level": 2, "im_a": 1.5, "signals": {"iz_a": 1.2}}).encode(), DAY1)
        b.telemetry.append(row)  # type: ignore[arg-type]
    for i, online in enumerate([True, True, False]):  # at 0, 100, 400 s
        row = parse_message("guidelube/v1/s1/m1/state", json.dumps(
            {"machine": "m1", "site": "s1", "online": online,
             "status": "online" if online else "offline",
             "time": DAY1 + [0, 100, 400][i]}).encode(), DAY1)
        b.states.append(row)  # type: ignore[arg-type]
    w = store.write(b)
    assert (w.telemetry, w.states) == (4, 2)
    assert store.last_states() == [{"machine": "m1", "site": "s1", "online": False,
                                    "status": "offline", "time": DAY1 + 400}]
    with psycopg.connect(pg_url) as conn:
        tele = conn.execute("SELECT extract(epoch FROM sample_time) - %s, payload"
                            " FROM guidelube_telemetry ORDER BY time", (DAY1,)).fetchall()
    assert [round(float(t)) for t, _p in tele] == [0, 60, 120, 180]
    # compact: the fields with a column of their own are not repeated in the payload
    assert tele[0][1] == {"signals": {"iz_a": 1.2}, "im_a": 1.5}
    store.close()


def test_migrate_converts_a_version_1_events_table_into_partitions_and_the_rollup(
    pg_url: str, capsys: Any
) -> None:
    old = [lube("m1", 1, DAY1, 18.0, baseline=(330.0, 54.0)), lube("m1", 2, DAY1 + 1, 20.0),
           lube("m2", 1, DAY1 - 40 * DAY, 7.5)]
    with psycopg.connect(pg_url, autocommit=True) as conn:
        conn.execute(
            "CREATE TABLE guidelube_events (event_id TEXT PRIMARY KEY, site TEXT NOT NULL,"
            " machine TEXT NOT NULL, kind TEXT NOT NULL, seq BIGINT NOT NULL, time DOUBLE"
            " PRECISION NOT NULL, mode TEXT, oil_ml DOUBLE PRECISION, payload TEXT NOT NULL,"
            " received_at DOUBLE PRECISION NOT NULL)")
        for e in old:
            conn.execute("INSERT INTO guidelube_events VALUES (%s, 's1', %s, 'lube', %s, %s,"
                         " %s, %s, %s, %s)", (e["event_id"], e["machine"], e["seq"], e["time"],
                                              e["mode"], e["oil_ml"], json.dumps(e), e["time"]))
    # a report on the old table says what to do
    assert main(["fleet", "oil", "--db", pg_url, "--since", "2026-10-01"]) == 2
    assert "run `guidelube fleet db migrate --db URL`" in capsys.readouterr().err
    assert main(["fleet", "db", "migrate", "--db", pg_url]) == 0
    assert "migrated from 1 to schema version 3" in capsys.readouterr().out
    assert main(["fleet", "oil", "--db", pg_url, "--since", "2026-10-01", "--json"]) == 0
    rows = {(r["machine"], r["day"]): r for r in json.loads(capsys.readouterr().out)}
    assert set(rows) == {("m1", "2026-12-01"), ("m2", "2026-10-22")}
    m1 = rows[("m1", "2026-12-01")]
    assert (m1["cycles"], m1["oil_ml"], m1["baseline_ml"], m1["baseline"]) == (
        2, 38.0, 108.0, "machine time + per cycle")
    with psycopg.connect(pg_url) as conn:
        level = conn.execute("SELECT level FROM guidelube_events WHERE event_id = 'm1-1'"
                             ).fetchone()
    assert level == (2,)


# version 2's schema as the tool made it (before the rollup's packed row and covering key)
V2_SCHEMA = [
    "CREATE TABLE guidelube_schema (version integer NOT NULL, applied_at timestamptz NOT NULL"
    " DEFAULT now(), note text NOT NULL)",
    "CREATE TABLE guidelube_settings (name text PRIMARY KEY, value text NOT NULL)",
    "CREATE TABLE guidelube_events (time timestamptz NOT NULL, event_id text NOT NULL,"
    " site text NOT NULL, machine text NOT NULL, kind text NOT NULL, seq bigint NOT NULL,"
    " mode text, level smallint, oil_ml double precision, baseline_ml double precision,"
    " run_s double precision, payload jsonb, received_at timestamptz NOT NULL,"
    " PRIMARY KEY (event_id, time)) PARTITION BY RANGE (time)",
    "CREATE INDEX guidelube_events_machine_time ON guidelube_events (machine, time)",
    "CREATE TABLE guidelube_oil_daily (machine text NOT NULL, day date NOT NULL,"
    " site text NOT NULL, cycles bigint NOT NULL, cycles_smart bigint NOT NULL,"
    " cycles_ordinary bigint NOT NULL, cycles_shadow bigint NOT NULL,"
    " cycles_other bigint NOT NULL, oil_ul bigint NOT NULL, baseline_ul bigint NOT NULL,"
    " run_ms bigint NOT NULL, cycles_no_baseline bigint NOT NULL, PRIMARY KEY (machine, day))",
    "CREATE INDEX guidelube_oil_daily_day ON guidelube_oil_daily (day)",
    "CREATE TABLE guidelube_telemetry (time timestamptz NOT NULL, machine text NOT NULL,"
    " site text NOT NULL, sample_time timestamptz NOT NULL, seq bigint NOT NULL,"
    " level smallint, pri_s double precision, im_a double precision, payload jsonb,"
    " PRIMARY KEY (machine, time, site)) PARTITION BY RANGE (time)",
    "CREATE TABLE guidelube_state (time timestamptz NOT NULL, machine text NOT NULL,"
    " site text NOT NULL, sample_time timestamptz NOT NULL, online boolean NOT NULL,"
    " payload jsonb NOT NULL, PRIMARY KEY (machine, time, site)) PARTITION BY RANGE (time)",
    "CREATE TABLE guidelube_state_last (site text NOT NULL, machine text NOT NULL,"
    " time timestamptz NOT NULL, online boolean NOT NULL, payload jsonb NOT NULL,"
    " PRIMARY KEY (site, machine))",
    "INSERT INTO guidelube_schema (version, note) VALUES (2, 'init')",
]


def test_migrate_gives_a_version_2_rollup_its_packed_rows_and_oil_answers_as_sqlite_does(
    pg_url: str, tmp_path: Path, capsys: Any
) -> None:
    """A store made by version 2 (the rollup without `oil_packed`) migrates in place, and
    `fleet oil --json` then prints, byte for byte, what the SQLite store fed the same events
    prints (SQLite computes its figures from the rollup's columns); an event recorded after
    the migration changes the day's packed row with its columns."""
    with psycopg.connect(pg_url, autocommit=True) as conn:
        for ddl in V2_SCHEMA:
            conn.execute(ddl)
    events = [lube(m, (d + 50) * 10 + i, DAY1 + d * DAY + i * 997.0, 9.0 + (i * 7 + d) % 40 / 3.0,
                   mode=("smart", "ordinary", "shadow", "manual")[(i + d) % 4],
                   baseline=(300.0 + i, 27.25) if i % 3 else None)
            for m in ("m10", "m2", "M1") for d in range(-40, 3, 7) for i in range(1, 6)]
    old = PostgresStore(pg_url, check=False)  # the writes are version 2's statements
    old.write(batch_of(events))
    old.close()
    laptop = str(tmp_path / "events.db")
    sqlite = open_store(laptop)
    sqlite.write(batch_of(events))
    sqlite.close()
    # a report on the version 2 store says what to do
    assert main(["fleet", "oil", "--db", pg_url, "--since", "2026-10-01"]) == 2
    assert ("schema version 2, this tool needs 3: run `guidelube fleet db migrate --db URL`"
            in capsys.readouterr().err)
    assert main(["fleet", "db", "migrate", "--db", pg_url]) == 0
    assert "migrated from 2 to schema version 3" in capsys.readouterr().out

    def report(db: str, since: str, *more: str) -> str:
        assert main(["fleet", "oil", "--db", db, "--since", since, "--json", *more]) == 0
        return str(capsys.readouterr().out)

    # whole days, a partial first day (a quarter past eight is after some events), a machine
    for args in (("2026-10-01",), ("2026-11-10T08:15:00",), ("2026-10-01", "--machine", "m2")):
        assert report(pg_url, *args) == report(laptop, *args), args
    assert len(json.loads(report(pg_url, "2026-10-01"))) == 3 * 7
    late = [lube("m2", 999, DAY1 + 2 * DAY + 600.0, 12.5, baseline=(600.0, 54.0))]
    store = PostgresStore(pg_url)
    store.write(batch_of(late))
    store.close()
    sqlite = open_store(laptop)
    sqlite.write(batch_of(late))
    sqlite.close()
    after = report(pg_url, "2026-12-01", "--machine", "m2")
    assert after == report(laptop, "2026-12-01", "--machine", "m2")
    assert json.loads(after)[0]["cycles"] == 6
    with psycopg.connect(pg_url) as conn:
        key = conn.execute(
            "SELECT pg_get_constraintdef(oid) FROM pg_constraint WHERE conrelid ="
            " 'guidelube_oil_daily'::regclass AND contype = 'p'").fetchone()
    assert key == ("PRIMARY KEY (machine, day) INCLUDE (oil_packed)",)


def test_packed_rollup_rows_out_of_day_order_are_unpacked_in_day_order() -> None:
    """The server aggregates a machine's packed days in the order of a sorted subquery,
    which PostgreSQL does not promise; days that come otherwise are sorted on unpacking,
    every column with them."""
    import struct

    from guidelube_tools.fleet.machine_days import MachineDays

    def day(n: int, cycles: int) -> bytes:  # days since 1970-01-01, as PG_OIL_PACK sends it
        return struct.pack(">6q3dq", n, cycles, cycles, 0, 0, 0, 1.5 * cycles, 2.25, 60.0,
                           cycles % 2)

    dec1 = 20788  # 2026-12-01
    m2 = MachineDays.from_packed("m2", day(dec1 + 1, 4) + day(dec1, 3))
    m1 = MachineDays.from_packed("m1", day(dec1 - 40, 1) + day(dec1, 2))
    assert [(m, d, c, oil, no_base) for days in (m1, m2)
            for m, d, c, *_x, oil, _b, _r, no_base in days.rows()] == [
        ("m1", "2026-10-22", 1, 1.5, 1), ("m1", "2026-12-01", 2, 3.0, 0),
        ("m2", "2026-12-01", 3, 4.5, 1), ("m2", "2026-12-02", 4, 6.0, 0)]
    assert (list(m2.days), list(m2.smart)) == ([dec1, dec1 + 1], [3, 4])
    # a row cut short is an error, not a shifted report
    with pytest.raises(ValueError, match="m1: 72 bytes of packed days is not a whole"):
        MachineDays.from_packed("m1", day(dec1, 2)[:-8])


def test_both_stores_answer_the_same_machine_days_column_wise(
    pg_url: str, tmp_path: Path
) -> None:
    """oil_days of PostgreSQL (packed bytes cut by array) and of SQLite (rows grouped by
    machine) give equal MachineDays: a partial first day from the events, whole days from
    the rollup, the modes, a cycle without a baseline."""
    events = [lube("m2", 1, DAY1, 10.0), lube("m2", 2, DAY1 + 3600, 11.5, "ordinary"),
              lube("m2", 3, DAY1 + DAY, 12.25, "shadow", (300.0, 29.5)),
              lube("m1", 1, DAY1 + 2 * DAY, 13.0, "odd"), lube("m1", 2, DAY1 + 40 * DAY, 9.0)]
    stores = [PostgresStore(pg_url), open_store(str(tmp_path / "laptop.db"))]
    for store in stores:
        store.write(batch_of(events))
    since = DAY1 + 1800  # after m2-1, the same day
    pg, sqlite = (store.oil_days(since) for store in stores)
    one = [store.oil_days(since, "m2") for store in stores]
    for store in stores:
        store.close()
    # equal exactly: both divide the same integer microlitres by 1000 (the output of `fleet
    # oil` is byte for byte the same from either store, which the migration test checks)
    assert pg == sqlite
    assert one[0] == one[1] == [pg[1]]
    assert [d.machine for d in pg] == ["m1", "m2"]
    assert pg[1].day_names() == ["2026-12-01", "2026-12-02"]
    assert (list(pg[1].cycles), list(pg[1].ordinary), list(pg[1].shadow)) == (
        [1, 1], [1, 0], [0, 1])
    assert (list(pg[0].other), list(pg[0].no_baseline)) == ([1, 0], [1, 1])
    assert pg[1].baseline_ml[1] == pytest.approx(29.5)


def test_the_stores_hand_the_shadow_figures_only_shadow_events_and_agree_on_them(
    pg_url: str, tmp_path: Path, capsys: Any
) -> None:
    """`fleet oil` asks the store for the shadow lube events of its shadow days only (it
    read every lube event since the first shadow day and skipped the others); both stores
    choose the same events, and the report's shadow figures are the same from either."""
    events = []
    for d in range(3):
        for i in range(4):
            e = lube("m1", d * 10 + i, DAY1 + d * DAY + i * 600.0, 54.0,
                     "smart" if i % 2 else "ordinary")
            if not i % 2 and d != 1:  # days 0 and 2: shadow cycles, smart would pump less
                e.update(run_mode="shadow", shadow={"level": 1, "oil_ml": 20.0 + i + d})
            events.append(e)
    stores = [PostgresStore(pg_url), open_store(str(tmp_path / "laptop.db"))]
    for store in stores:
        store.write(batch_of(events))
    chosen = [[(r[2], r[4], r[6]) for r in store.events(DAY1, None, None, "lube", "shadow")]
              for store in stores]
    every = [len(list(store.events(DAY1, None, None, "lube"))) for store in stores]
    for store in stores:
        store.close()
    assert chosen[0] == chosen[1] == [("m1", 0, "shadow"), ("m1", 2, "shadow"),
                                      ("m1", 20, "shadow"), ("m1", 22, "shadow")]
    assert every == [12, 12]
    out = []
    for db in (pg_url, str(tmp_path / "laptop.db")):
        assert main(["fleet", "oil", "--db", db, "--since", "2026-12-01", "--json"]) == 0
        out.append(capsys.readouterr().out)
    assert out[0] == out[1]
    rows = json.loads(out[0])
    assert [(r["shadow_cycles"], r["shadow_pumped_ml"], r["shadow_smart_ml"]) for r in rows] == [
        (2, 108.0, 42.0), (0, 0.0, 0.0), (2, 108.0, 46.0)]


def test_oil_reads_whole_days_from_the_rollup_and_a_partial_first_day_from_the_events(
    pg_url: str, capsys: Any
) -> None:
    store = PostgresStore(pg_url)
    store.write(batch_of([lube("m1", 1, DAY1, 10.0), lube("m1", 2, DAY1 + 3600, 11.0),
                          lube("m1", 3, DAY1 + DAY, 12.0), lube("m2", 1, DAY1 + DAY, 13.0)]))
    store.close()
    since = datetime.fromtimestamp(DAY1 + 1800, UTC).isoformat()  # after m1-1, same day
    assert main(["fleet", "oil", "--db", pg_url, "--since", since, "--json"]) == 0
    out = capsys.readouterr().out
    got = {(r["machine"], r["day"]): (r["cycles"], r["oil_ml"]) for r in json.loads(out)}
    # one row a line between the brackets (jq and grep both read it)
    lines = out.splitlines()
    assert lines[0] == "[" and lines[-1] == "]"
    assert [json.loads(ln.rstrip(","))["machine"] for ln in lines[1:-1]] == ["m1", "m1", "m2"]
    assert got == {("m1", "2026-12-01"): (1, 11.0), ("m1", "2026-12-02"): (1, 12.0),
                   ("m2", "2026-12-02"): (1, 13.0)}
    assert main(["fleet", "oil", "--db", pg_url, "--since", "2026-12-01", "--machine", "m2",
                 "--json"]) == 0
    assert [r["machine"] for r in json.loads(capsys.readouterr().out)] == ["m2"]
    assert main(["fleet", "oil", "--db", pg_url, "--since", "2026-12-01", "--machine", "none",
                 "--json"]) == 0
    assert json.loads(capsys.readouterr().out) == []


def test_reports_refuse_a_database_without_a_store_and_an_unreachable_server(
    pg_url: str, pg_cluster: Any, capsys: Any
) -> None:
    assert main(["fleet", "oil", "--db", pg_url]) == 2
    assert "no fleet store here: run `guidelube fleet db init --db URL`" in (
        capsys.readouterr().err)
    from mqtt_helpers import free_port

    dead = f"postgresql://{pg_cluster.user}:secret@127.0.0.1:{free_port()}/x"
    assert main(["fleet", "oil", "--db", dead]) == 2
    err = capsys.readouterr().err
    assert "cannot use PostgreSQL at postgresql://" in err and "secret" not in err
    assert err.count("\n") == 1


def test_export_writes_the_events_as_csv(pg_url: str, tmp_path: Path, capsys: Any) -> None:
    store = PostgresStore(pg_url)
    store.write(batch_of([lube("m1", 1, DAY1, 10.0, baseline=(330.0, 54.0)),
                          lube("m2", 1, DAY1 + 5, 12.5)]))
    store.close()
    out = tmp_path / "events.csv"
    assert main(["fleet", "export", "--db", pg_url, "--since", "2026-12-01",
                 "--output", str(out)]) == 0
    assert "wrote 2 event(s)" in capsys.readouterr().err
    rows = list(csv.DictReader(io.StringIO(out.read_text())))
    assert [(r["machine"], r["oil_ml"], r["baseline_ml"]) for r in rows] == [
        ("m1", "10.0", "54.0"), ("m2", "12.5", "")]
    assert rows[0]["time_utc"] == "2026-12-01T08:00:00.000Z"
    assert json.loads(rows[0]["payload"]) == {"pri_s": 10.0, "reasons": ["r1"]}
    assert main(["fleet", "export", "--db", pg_url, "--since", "2026-12-01",
                 "--machine", "m2"]) == 0
    assert capsys.readouterr().out.count("m2-1") == 1


@pytest.fixture()
def broker(tmp_path: Path) -> Iterator[Broker]:
    with Broker(tmp_path / "broker") as b:
        yield b


def test_status_reads_the_last_recorded_state_when_the_broker_is_unreachable(
    broker: Broker, pg_url: str, capsys: Any
) -> None:
    store = open_store(pg_url)
    stop, ready = threading.Event(), threading.Event()
    got = threading.Semaphore(0)
    opts = BrokerOptions(url=f"mqtt://127.0.0.1:{broker.port}",
                         client_id=f"rec-{uuid.uuid4().hex[:6]}")
    t = threading.Thread(target=record, args=(opts, store), kwargs=dict(
        stop=stop, ready=ready, batch_s=0.05, on_batch=lambda n: got.release()))
    t.start()
    try:
        assert ready.wait(20)
        for m, online in (("m1", True), ("m2", False)):
            publish_once(broker.port, f"guidelube/v1/s1/{m}/state", json.dumps(
                {"machine": m, "site": "s1", "online": online,
                 "status": "online" if online else "offline", "time": DAY1,
                 "mode": "smart", "oil_today_ml": 12.5, "alarms": ["low_level"]}), retain=True)
        assert got.acquire(timeout=20)
        with psycopg.connect(pg_url) as conn:  # not the recorder's busy connection
            states = conn.execute("SELECT count(*) FROM guidelube_state_last").fetchone()
        if states != (2,):
            assert got.acquire(timeout=20)
    finally:
        stop.set()
        t.join(20)
        store.close()
    broker.stop()
    assert main(["fleet", "status", "--broker", f"mqtt://127.0.0.1:{broker.port}",
                 "--db", pg_url, "--json"]) == 0
    captured = capsys.readouterr()
    rows = json.loads(captured.out)
    assert [(r["machine"], r["online"], r["source"], r["alarms"]) for r in rows] == [
        ("m1", True, "store", ["low_level"]), ("m2", False, "store", ["low_level"])]
    assert "the last recorded state from" in captured.err
    # without --db an unreachable broker stays an error
    assert main(["fleet", "status", "--broker", f"mqtt://127.0.0.1:{broker.port}"]) == 2


def stored(url: str) -> int:
    with psycopg.connect(url) as conn:
        row = conn.execute("SELECT count(*) FROM guidelube_events").fetchone()
    return int(row[0]) if row else 0


def test_messages_the_database_would_refuse_are_ignored_and_the_recorder_goes_on(
    broker: Broker, pg_url: str
) -> None:
    store = open_store(pg_url)
    stop, ready = threading.Event(), threading.Event()
    result: dict[str, int] = {}
    opts = BrokerOptions(url=f"mqtt://127.0.0.1:{broker.port}",
                         client_id=f"rec-{uuid.uuid4().hex[:6]}")

    def go() -> None:
        result.update(record(opts, store, stop=stop, ready=ready, batch_s=2.0))

    t = threading.Thread(target=go)
    t.start()
    good = [lube("m1", i, DAY1 + i, 10.0) for i in (1, 2, 3)]
    bad = [
        {**lube("m1", 4, DAY1 + 4, 10.0), "x": 1e999},  # Infinity: not JSON for jsonb
        {**lube("m1", 5, DAY1 + 5, 10.0), "reasons": ["a\u0000b"]},  # NUL: not text
        {**lube("m1", 6, DAY1 + 6, 10.0), "machine": "\ud800"},  # a lone surrogate
        lube("m1", 7, DAY1 + 7, 1e300),  # no pump pumps that
    ]
    try:
        assert ready.wait(20)
        # one batch (batch_s 2 s) holds the good and the bad ones
        for e in [good[0], *bad, good[1]]:
            publish_once(broker.port, "guidelube/v1/s1/m1/event/lube",
                         json.dumps(e, allow_nan=True))
        deadline = time.monotonic() + 30
        while stored(pg_url) < 2:  # the test's own connection: the recorder's is busy
            assert time.monotonic() < deadline, "the batch was never stored"
            time.sleep(0.05)
        # and the recorder is still there for the next one
        publish_once(broker.port, "guidelube/v1/s1/m1/event/lube", json.dumps(good[2]))
        while stored(pg_url) < 3:
            assert time.monotonic() < deadline and t.is_alive(), "the recorder stopped"
            time.sleep(0.05)
    finally:
        stop.set()
        t.join(20)
    ids = sorted(r[0] for r in store.query("SELECT event_id FROM guidelube_events"))
    store.close()
    assert ids == ["m1-1", "m1-2", "m1-3"]
    assert (result["stored"], result["ignored"]) == (3, 4)
    assert rollup(pg_url)[("m1", "2026-12-01")][:2] == (3, 30.0)
