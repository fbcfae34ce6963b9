"""`fleet record` and `fleet oil` on a real Mosquitto: two recorders share the events
through an MQTT 5 shared subscription, duplicates are dropped by event id, and the oil
report and plot give the per-machine per-day table against the ordinary baseline (SQLite,
one engineer's laptop; PostgreSQL in test_fleet_store_pg.py)."""

from __future__ import annotations

import json
import sqlite3
import threading
import uuid
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import pytest
from guidelube.cli import main
from guidelube_tools.fleet.connection import BrokerOptions
from guidelube_tools.fleet.record import SqliteStore, record
from mqtt_helpers import Broker, publish_once

DAY1 = datetime(2026, 12, 1, 8, 0, tzinfo=UTC).timestamp()
DAY = 86400.0


def lube(machine: str, seq: int, t: float, oil_ml: float, mode: str = "smart") -> dict[str, Any]:
    return {
        "machine": machine,
        "event_id": f"{machine}-{seq}",
        "seq": seq,
        "time": t,
        "mode": mode,
        "level": 1 if mode == "smart" else None,
        "pri_s": oil_ml / 1.8,
        "oil_ml": oil_ml,
    }


# m1: day 1 three smart cycles at 18 ml, day 2 two ordinary at 54 ml; m2: day 1 one at 43.2
EVENTS = [
    lube("m1", 1, DAY1, 18.0),
    lube("m1", 2, DAY1 + 330, 18.0),
    lube("m1", 3, DAY1 + 660, 18.0),
    lube("m1", 4, DAY1 + DAY, 54.0, "ordinary"),
    lube("m1", 5, DAY1 + DAY + 330, 54.0, "ordinary"),
    lube("m2", 1, DAY1 + 100, 43.2),
]


@pytest.fixture()
def broker(tmp_path: Path) -> Iterator[Broker]:
    b = Broker(tmp_path / "broker")
    b.start()
    yield b
    b.stop()


def run_recorders(
    broker: Broker, stores: list[Any], publish: Any, expect: int
) -> list[dict[str, int]]:
    stop = threading.Event()
    results: list[dict[str, int]] = [{} for _ in stores]
    seen = threading.Semaphore(0)
    threads = []
    readies = [threading.Event() for _ in stores]
    for i, store in enumerate(stores):
        opts = BrokerOptions(
            url=f"mqtt://127.0.0.1:{broker.port}", client_id=f"rec-{i}-{uuid.uuid4().hex[:6]}"
        )

        def go(i: int = i, store: Any = store, opts: BrokerOptions = opts) -> None:
            results[i] = record(
                opts,
                store,
                group="g1",
                stop=stop,
                ready=readies[i],
                on_event=lambda row, new: seen.release(),
            )

        t = threading.Thread(target=go)
        t.start()
        threads.append(t)
    try:
        for r in readies:
            assert r.wait(20), "a recorder did not subscribe"
        publish()
        for _ in range(expect):
            assert seen.acquire(timeout=20)
    finally:
        stop.set()
        for t in threads:
            t.join(10)
    return results


def publish_events(port: int, events: list[dict[str, Any]]) -> None:
    for e in events:
        publish_once(port, f"guidelube/v1/s1/{e['machine']}/event/lube", json.dumps(e))


def test_two_recorders_share_the_events_and_duplicates_are_stored_once(
    broker: Broker, tmp_path: Path
) -> None:
    db = str(tmp_path / "events.db")
    stores = [SqliteStore(db), SqliteStore(db)]
    dup = EVENTS[:2]
    res = run_recorders(
        broker, stores, lambda: publish_events(broker.port, EVENTS + dup), len(EVENTS) + 2
    )
    for s in stores:
        s.close()
    assert sum(r["stored"] for r in res) == len(EVENTS)
    assert sum(r["duplicates"] for r in res) == 2
    assert all(r["stored"] + r["duplicates"] > 0 for r in res), res  # both took a share
    conn = sqlite3.connect(db)
    rows = conn.execute("SELECT event_id FROM guidelube_events ORDER BY event_id").fetchall()
    cycles = conn.execute("SELECT sum(cycles) FROM guidelube_oil_daily").fetchone()[0]
    conn.close()
    assert [r[0] for r in rows] == sorted(e["event_id"] for e in EVENTS)
    assert cycles == len(EVENTS)  # the rollup counted each event once


def check_oil_table(rows: list[dict[str, Any]]) -> None:
    table = {(r["machine"], r["day"]): r for r in rows}
    assert set(table) == {("m1", "2026-12-01"), ("m1", "2026-12-02"), ("m2", "2026-12-01")}
    d1 = table[("m1", "2026-12-01")]
    assert (d1["cycles"], d1["oil_ml"], d1["baseline_ml"], d1["saved_pct"]) == (
        3,
        54.0,
        162.0,
        66.7,
    )
    d2 = table[("m1", "2026-12-02")]
    assert (d2["cycles"], d2["oil_ml"], d2["saved_ml"], d2["modes"]) == (
        2,
        108.0,
        0.0,
        {"ordinary": 2},
    )
    assert table[("m2", "2026-12-01")]["saved_pct"] == 20.0


def test_oil_report_per_machine_per_day_and_plot(
    broker: Broker, tmp_path: Path, capsys: Any
) -> None:
    db = str(tmp_path / "events.db")
    store = SqliteStore(db)
    run_recorders(broker, [store], lambda: publish_events(broker.port, EVENTS), len(EVENTS))
    store.close()
    png = tmp_path / "oil.png"
    assert (
        main(["fleet", "oil", "--db", db, "--since", "2026-11-30", "--json", "--plot", str(png)])
        == 0
    )
    check_oil_table(json.loads(capsys.readouterr().out))
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 5000
    assert main(["fleet", "oil", "--db", db, "--since", "2026-11-30"]) == 0
    text = capsys.readouterr().out
    assert "m1" in text and "66.7" in text
    assert main(["fleet", "oil", "--db", db, "--since", "2026-12-02", "--json"]) == 0
    assert {r["day"] for r in json.loads(capsys.readouterr().out)} == {"2026-12-02"}


def test_oil_refuses_bad_since_and_missing_database(tmp_path: Path, capsys: Any) -> None:
    assert main(["fleet", "oil", "--db", str(tmp_path / "none.db")]) == 2
    assert "no such file" in capsys.readouterr().err
    SqliteStore(str(tmp_path / "e.db")).close()
    assert main(["fleet", "oil", "--db", str(tmp_path / "e.db"), "--since", "last week"]) == 2
    assert "--since 'last week': give a duration like 7d" in capsys.readouterr().err


def test_oil_baseline_is_the_makers_timer_over_the_machine_time_not_54_ml_per_event(
    tmp_path: Path,
) -> None:
    from guidelube_tools.fleet.oil import oil_report
    from guidelube_tools.fleet.record import parse_message
    from guidelube_tools.fleet.store import Batch

    store = SqliteStore(str(tmp_path / "events.db"))
    # m3 ran 8 hours in smart mode with few, long-spaced cycles (an idle afternoon): the
    # maker's timer (30 s every 330 s at 108 ml/min) would have pumped 54 ml * 3600/330 an hour
    batch = Batch()
    for i in range(4):
        e = lube("m3", i + 1, DAY1 + i * 7200.0, 20.0)
        e.update(run_s=7200.0, baseline_ml=round(7200.0 * 30 / 330 * 108 / 60, 1))
        row = parse_message("guidelube/v1/s1/m3/event/lube", json.dumps(e).encode(), e["time"])
        batch.events.append(row)  # type: ignore[arg-type]
    store.write(batch)
    rows = oil_report(store, DAY1 - 1)
    store.close()
    (r,) = rows
    assert r["machine_h"] == 8.0 and r["baseline"] == "machine time"
    assert r["baseline_ml"] == pytest.approx(8 * 3600 / 330 * 54, abs=0.5)  # not 4 * 54
    assert r["saved_pct"] == pytest.approx(100 * (1 - 80 / r["baseline_ml"]), abs=0.1)


def test_oil_reports_shadow_cycles_as_their_own_mode_with_the_would_be_saving(
    tmp_path: Path, capsys: Any
) -> None:
    """A shadow cycle is pumped as ordinary (its `mode`), but it is reported as `shadow`,
    with what smart would have pumped beside what the timer did, per machine per day."""
    from guidelube_tools.fleet.oil import oil_report
    from guidelube_tools.fleet.record import parse_message
    from guidelube_tools.fleet.store import Batch

    db = tmp_path / "events.db"
    store = SqliteStore(str(db))
    events = []
    for i, would in enumerate([18.0, 25.2, None]):  # the last: smart could not decide
        e = lube("m4", i + 1, DAY1 + i * 400.0, 54.0, "ordinary")
        e.update(run_mode="shadow", shadow=None if would is None else
                 {"level": 1, "pri_s": would / 1.8, "oil_ml": would})
        events.append(e)
    e = lube("m4", 4, DAY1 + DAY, 18.0)  # the next day in smart mode
    e["run_mode"] = "smart"
    events.append(e)
    batch = Batch()
    for e in events:  # as the recorder stores what it receives
        row = parse_message("guidelube/v1/s1/m4/event/lube", json.dumps(e).encode(), e["time"])
        batch.events.append(row)  # type: ignore[arg-type]
    store.write(batch)
    rows = oil_report(store, DAY1 - 1)
    store.close()
    day1, day2 = rows
    assert day1["modes"] == {"shadow": 3}
    assert (day1["shadow_cycles"], day1["shadow_pumped_ml"], day1["shadow_smart_ml"]) == \
        (2, 108.0, 43.2)
    assert day1["shadow_saving_pct"] == pytest.approx(60.0)
    assert day2["modes"] == {"smart": 1} and day2["shadow_saving_pct"] is None
    assert main(["fleet", "oil", "--db", str(db), "--since", "2026-11-30"]) == 0
    text = capsys.readouterr().out
    assert "shadow 3" in text
    assert "m4 2026-12-01: 64.8 ml of 108.0 ml (60.0 % less) in 2 decided shadow cycles" in text


def test_a_recorder_subscribes_again_after_the_broker_lost_its_session_and_acks_no_stale_ids(
    broker: Broker, tmp_path: Path
) -> None:
    """The broker restarts without its sessions (no persistence) while a batch is held: the
    held events are stored but not acknowledged on the new connection (their packet ids
    belong to the lost one), and the recorder subscribes again, so what is published after
    the restart is recorded too (before, it stayed connected and heard nothing)."""
    import time

    store = SqliteStore(str(tmp_path / "events.db"))
    stop, ready, seen = threading.Event(), threading.Event(), threading.Semaphore(0)
    result: dict[str, int] = {}
    opts = BrokerOptions(url=f"mqtt://127.0.0.1:{broker.port}", client_id="rec-restart")

    def go() -> None:
        result.update(record(opts, store, group="g1", stop=stop, ready=ready, batch_s=2.0,
                             on_event=lambda row, new: seen.release()))

    thread = threading.Thread(target=go)
    thread.start()
    try:
        assert ready.wait(20)
        publish_events(broker.port, EVENTS[:3])  # held: the batch waits 2 s
        broker.stop()
        broker.start()
        later = EVENTS[3:]
        deadline = time.monotonic() + 20
        got = 0
        while got < len(EVENTS) and time.monotonic() < deadline:
            if got >= 3:  # the held batch is in: publish the rest until it arrives
                publish_events(broker.port, later)
            got += seen.acquire(timeout=1.0)
            while seen.acquire(blocking=False):
                got += 1
        assert got >= len(EVENTS), f"{got} of {len(EVENTS)} recorded"
    finally:
        stop.set()
        thread.join(10)
        store.close()
    assert result["stored"] == len(EVENTS)
    assert result["stale"] == 3  # stored, not acknowledged on the new connection
