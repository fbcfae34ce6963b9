"""The outbox: sequence numbers that survive restarts, order, ack, and the budget policy."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import pytest
from guidelube.errors import InputError
from guidelube.state.outbox import Outbox, create_schema, enqueue


def _conn(path: Path) -> sqlite3.Connection:
    conn = sqlite3.connect(path)
    create_schema(conn)
    return conn


def test_enqueue_is_part_of_the_callers_transaction_and_rollback_removes_it(tmp_path: Path) -> None:
    db = tmp_path / "state.db"
    conn = _conn(db)
    enqueue(conn, "lube", {"time": 1.0, "pri_s": 10}, machine="m1")
    conn.rollback()
    enqueue(conn, "lube", {"time": 2.0, "pri_s": 10}, machine="m1")
    conn.commit()
    box = Outbox(db)
    rows = box.pending()
    assert [r.seq for r in rows] == [1]
    assert rows[0].payload_dict()["time"] == 2.0
    box.close()
    conn.close()


def test_sequence_survives_restart_and_ack_without_gaps(tmp_path: Path) -> None:
    db = tmp_path / "state.db"
    box = Outbox(db)
    seqs = [box.enqueue("lube", {"time": float(i)}, machine="m1") for i in range(3)]
    for row in box.pending():
        box.ack(row.row_id)
    box.close()
    box = Outbox(db)
    seqs += [box.enqueue("alarm", {"time": 9.0}, machine="m1")]
    assert seqs == [1, 2, 3, 4]
    box.close()


def test_telemetry_has_its_own_stream_so_events_stay_gapless(tmp_path: Path) -> None:
    box = Outbox(tmp_path / "s.db")
    assert box.enqueue("lube", {"time": 1.0}, machine="m") == 1
    assert box.enqueue("telemetry", {"time": 1.0}, machine="m") == 1
    assert box.enqueue("alarm", {"time": 1.0}, machine="m") == 2
    rows = box.pending()
    assert [(r.kind, r.seq) for r in rows] == [("lube", 1), ("telemetry", 1), ("alarm", 2)]
    assert len({r.event_id for r in rows}) == 3
    box.close()


def test_over_budget_drops_oldest_telemetry_never_lube_and_raises_fill_alarms(
    tmp_path: Path,
) -> None:
    edges = []
    box = Outbox(tmp_path / "s.db", budget_bytes=3000, on_fill=edges.append)
    for i in range(10):
        box.enqueue("lube", {"time": float(i), "pad": "x" * 100}, machine="m")
    for i in range(30):
        box.enqueue("telemetry", {"time": 100.0 + i, "pad": "y" * 50}, machine="m")
    box.check_fill()
    assert box.count("lube") == 10
    assert box.used_bytes() <= 3000
    tele = [r.payload_dict()["time"] for r in box.pending(1000) if r.kind == "telemetry"]
    assert tele == sorted(tele) and tele[-1] == 129.0  # the newest kept, oldest dropped
    assert box.stats()["telemetry_dropped"] > 0
    assert [e.code for e in edges if e.raised] == ["outbox_80pct"]
    for i in range(10):
        box.enqueue("alarm", {"time": 200.0 + i, "pad": "z" * 100}, machine="m")
    assert box.count("alarm") == 10  # stored over budget: never dropped
    box.check_fill()
    assert [e.code for e in edges if e.raised] == ["outbox_80pct", "outbox_full"]
    for row in box.pending(1000):
        box.ack(row.row_id)
    box.check_fill()
    assert sorted(e.code for e in edges if not e.raised) == ["outbox_80pct", "outbox_full"]
    box.close()


def test_bad_events_are_refused_with_a_reason_and_nothing_stored(tmp_path: Path) -> None:
    box = Outbox(tmp_path / "s.db")
    with pytest.raises(InputError, match="kind = 'oil'"):
        box.enqueue("oil", {"time": 1.0}, machine="m")
    with pytest.raises(InputError, match="'time' = nan"):
        box.enqueue("lube", {"time": float("nan")}, machine="m")
    with pytest.raises(InputError, match="no machine"):
        box.enqueue("lube", {"time": 1.0})
    with pytest.raises(InputError, match="not JSON-serialisable"):
        box.enqueue("lube", {"time": 1.0, "x": object()}, machine="m")
    assert box.count() == 0
    assert box.enqueue("lube", {"time": 1.0}, machine="m") == 1
    box.close()


def test_non_finite_values_are_stored_as_null_not_refused(tmp_path: Path) -> None:
    """A NaN input must not fail the event and with it the controller's cycle record."""
    box = Outbox(tmp_path / "s.db")
    box.enqueue("lube", {"time": 1.0, "im_a": float("nan"), "x": [float("inf"), 2.0]}, machine="m")
    (row,) = box.pending()
    assert row.payload_dict()["im_a"] is None and row.payload_dict()["x"] == [None, 2.0]
    box.close()


def test_a_new_state_database_starts_a_later_epoch_so_epoch_and_seq_stay_unique(
        tmp_path: Path) -> None:
    """After `uninstall --purge` and a reinstall the state database is new and seq starts at
    1 again; the events carry the epoch of their database, so (epoch, seq) never repeats."""
    first = Outbox(tmp_path / "old.db")
    first.enqueue("lube", {"time": 1_800_000_000.7}, machine="m1")
    first.enqueue("lube", {"time": 1_800_000_900.0}, machine="m1")
    first.close()
    again = Outbox(tmp_path / "old.db")  # a restart keeps the epoch
    again.enqueue("alarm", {"time": 1_800_001_000.0}, machine="m1")
    old = [(r.payload_dict()["epoch"], r.seq) for r in again.pending()]
    again.close()
    assert old == [(1_800_000_000, 1), (1_800_000_000, 2), (1_800_000_000, 3)]
    new = Outbox(tmp_path / "new.db")  # reinstalled a day later
    new.enqueue("lube", {"time": 1_800_086_400.0}, machine="m1")
    (row,) = new.pending()
    new.close()
    assert row.seq == 1 and row.payload_dict()["epoch"] == 1_800_086_400
    assert (row.payload_dict()["epoch"], row.seq) not in old
