"""The durable state store: atomic cycle records, monotonic counters, alarms, schema."""

from __future__ import annotations

import json
import sqlite3

import pytest
from guidelube.errors import DataFileError
from guidelube.state import CycleEnd, StateStore, open_readonly

DECISION = {"mode": "smart", "level": 3, "base_pri_s": 20.0, "ratio": 1.0, "pri_s": 20.0}


def _begin(store: StateStore, n: int, at: float) -> None:
    store.begin_cycle(
        cycle_no=n, started_at=at, decision=DECISION, run_mode="smart", shadow=None,
        inputs={"im_a": 2.47}, reasons=[], cycle_state={"phase": "pumping", "cycle_no": n},
    )


def _end(store: StateStore, n: int, at: float, oil: float = 36.0) -> bool:
    return store.end_cycle(
        CycleEnd(n, at, "completed", 20.0, oil, "smart", 3, "2027-01-15"),
        {"phase": "pausing", "cycle_no": n},
    )


def test_store_uses_wal_and_synchronous_full(tmp_path):
    store = StateStore(tmp_path / "s.db")
    assert store.conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert store.conn.execute("PRAGMA synchronous").fetchone()[0] == 2  # FULL
    store.close()
    store.close()  # twice is safe


def test_cycle_end_updates_record_counters_reservoir_state_together(tmp_path):
    store = StateStore(tmp_path / "s.db", reservoir_ml=1000)
    _begin(store, 1, 100.0)
    assert store.open_cycle()["cycle_no"] == 1
    assert _end(store, 1, 120.0)
    c = store.counters()
    assert c["total"]["all"] == {"oil_ml": 36.0, "on_s": 20.0, "cycles": 1}
    assert c["level"]["3"]["cycles"] == 1 and c["mode"]["smart"]["oil_ml"] == 36.0
    assert c["day"]["2027-01-15"]["oil_ml"] == 36.0
    assert store.reservoir()["remaining_ml"] == pytest.approx(964.0)
    assert store.load_cycle_state() == {"phase": "pausing", "cycle_no": 1}
    assert store.open_cycle() is None


def test_cycle_resumed_after_restart_is_neither_doubled_nor_counted_twice(tmp_path):
    store = StateStore(tmp_path / "s.db")
    _begin(store, 1, 100.0)
    store.close()
    store = StateStore(tmp_path / "s.db")
    _begin(store, 1, 100.0)  # the restarted loop records the same cycle again
    assert _end(store, 1, 120.0)
    assert not _end(store, 1, 121.0)  # closing it again changes nothing
    assert len(store.cycles()) == 1
    assert store.counters()["total"]["all"]["cycles"] == 1


def test_negative_oil_is_refused_so_counters_never_go_backwards(tmp_path):
    store = StateStore(tmp_path / "s.db")
    _begin(store, 1, 100.0)
    with pytest.raises(ValueError, match="negative"):
        _end(store, 1, 120.0, oil=-5.0)
    with pytest.raises(sqlite3.IntegrityError):
        with store.transaction() as c:
            c.execute("INSERT INTO counters VALUES ('total', 'x', -1, 0, 0)")
    assert store.counters() == {}


def test_alarm_raised_once_cleared_and_acked(tmp_path):
    store = StateStore(tmp_path / "s.db")
    assert store.raise_alarm("pressure", "pressure not reached", 10.0)
    assert not store.raise_alarm("pressure", "again", 11.0)
    assert [a["code"] for a in store.active_alarms()] == ["pressure"]
    assert store.ack_alarm("pressure", 12.0)
    assert store.clear_alarm("pressure", 13.0)
    assert not store.clear_alarm("pressure", 14.0)
    assert store.active_alarms() == []
    assert store.raise_alarm("pressure", "a new episode", 15.0)


def test_alarm_and_lube_events_land_in_the_mqtt_outbox_in_the_same_commit(tmp_path):
    pytest.importorskip("guidelube.state.outbox")
    store = StateStore(tmp_path / "s.db", machine="lathe-1")
    store.raise_alarm("low_level", "reservoir low", 10.0)
    _begin(store, 1, 100.0)
    store.end_cycle(
        CycleEnd(1, 120.0, "completed", 20.0, 36.0, "smart", 3, "2027-01-15"),
        {"phase": "pausing"},
        event={"time": 120.0, "mode": "smart", "level": 3, "pri_s": 20.0, "oil_ml": 36.0},
    )
    store.ack_alarm("low_level", 130.0)
    kinds = [r[0] for r in store.conn.execute("SELECT kind FROM outbox ORDER BY row_id")]
    assert kinds == ["alarm", "lube", "alarm"]
    states = [json.loads(p)["state"] for (p,) in store.conn.execute(
        "SELECT payload FROM outbox WHERE kind = 'alarm' ORDER BY row_id")]
    assert states == ["raised", "acknowledged"]


def test_newer_schema_is_refused_without_touching_the_file(tmp_path):
    store = StateStore(tmp_path / "s.db")
    store.set_meta("schema_version", "99")
    store.close()
    with pytest.raises(DataFileError, match="schema version 99 is newer"):
        StateStore(tmp_path / "s.db")


def test_garbage_file_gives_one_line_error(tmp_path):
    p = tmp_path / "s.db"
    p.write_bytes(b"this is not sqlite" * 100)
    with pytest.raises(DataFileError, match="cannot open state database"):
        StateStore(p)


def test_status_never_creates_a_database(tmp_path):
    with pytest.raises(DataFileError, match="no state database"):
        open_readonly(tmp_path / "missing.db")
    assert not (tmp_path / "missing.db").exists()


def test_cuts_round_trip_in_time_order(tmp_path):
    store = StateStore(tmp_path / "s.db")
    for t in (200.0, 100.0):
        store.record_cut({
            "started_at": t, "ended_at": t + 30, "speed_rpm": 500.0, "doc_mm": 1.0,
            "feed_mm_rev": 0.25, "im_a": 2.47, "x_current_a": 0.8, "spindle_current_a": 5.0,
            "temperatures": {"TC": 24.0}, "mode": "smart", "since_lube_s": 12.0,
        })
    assert [c["started_at"] for c in store.cuts()] == [100.0, 200.0]
    assert [c["started_at"] for c in store.cuts(since=150.0)] == [200.0]
    assert store.cuts()[0]["temperatures"] == {"TC": 24.0}


def test_prune_drops_old_records_but_never_counters(tmp_path):
    store = StateStore(tmp_path / "s.db")
    _begin(store, 1, 100.0)
    _end(store, 1, 120.0)
    _begin(store, 2, 10_000.0)
    assert store.prune(before=5_000.0) == 1
    assert [c["cycle_no"] for c in store.cycles()] == [2]  # the open one stays
    assert store.counters()["total"]["all"]["oil_ml"] == 36.0


def _file_bytes(p) -> bytes:
    from pathlib import Path

    return b"".join(Path(str(p) + s).read_bytes() if Path(str(p) + s).exists() else b""
                    for s in ("", "-wal"))


def test_status_store_is_read_only_and_leaves_the_file_byte_identical(tmp_path):
    p = tmp_path / "s.db"
    store = StateStore(p)
    _begin(store, 1, 100.0)
    _end(store, 1, 120.0)
    store.conn.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    before = _file_bytes(p)
    ro = open_readonly(p)
    try:
        assert ro.counters()["total"]["all"]["cycles"] == 1
        assert ro.cycles()[0]["cycle_no"] == 1
        with pytest.raises(sqlite3.OperationalError, match="readonly"):
            ro.conn.execute("INSERT INTO meta (key, value) VALUES ('x', 'y')")
    finally:
        ro.close()
    assert _file_bytes(p) == before
    store.close()


def test_status_reads_while_the_controller_holds_its_write_transaction(tmp_path):
    """A controller in the middle of a commit (BEGIN IMMEDIATE held) does not make status
    wait, and status takes no lock the controller would wait for (it never writes)."""
    import subprocess
    import sys

    p = tmp_path / "s.db"
    controller = StateStore(p)
    _begin(controller, 1, 100.0)
    _end(controller, 1, 120.0)
    controller.conn.execute("BEGIN IMMEDIATE")
    try:
        controller.conn.execute("UPDATE reservoir SET used_ml = used_ml + 1 WHERE id = 1")
        proc = subprocess.run(
            [sys.executable, "-m", "guidelube.cli", "status", "--db", str(p), "--json"],
            capture_output=True, text=True, timeout=30)
        assert proc.returncode == 0, proc.stderr
        assert json.loads(proc.stdout)["counters"]["total"]["all"]["cycles"] == 1
        # status holds nothing: the controller's own commit goes through at once
        controller.conn.execute("COMMIT")
        ro = open_readonly(p)
        try:
            ro.conn.execute("BEGIN")  # a reader mid-read (status printing) ...
            ro.cycles()
            controller.conn.execute("PRAGMA busy_timeout = 0")
            _begin(controller, 2, 400.0)  # ... never blocks the controller's next commit
            ro.conn.execute("COMMIT")
        finally:
            ro.close()
    finally:
        if controller.conn.in_transaction:
            controller.conn.execute("ROLLBACK")
        controller.close()


def test_status_refuses_a_file_that_is_not_a_guidelube_database_without_changing_it(tmp_path):
    p = tmp_path / "other.db"
    conn = sqlite3.connect(p)
    conn.execute("CREATE TABLE t (x)")
    conn.commit()
    conn.close()
    before = p.read_bytes()
    with pytest.raises(DataFileError, match="not a guidelube state database"):
        open_readonly(p)
    assert p.read_bytes() == before


def test_refill_forecast_is_days_to_the_low_level_at_the_recent_daily_use(tmp_path):
    from guidelube.state import local_day, reservoir_forecast

    store = StateStore(tmp_path / "s.db", reservoir_ml=4000)
    now = 1_800_000_000.0
    assert reservoir_forecast(store, now)["refill_days"] is None  # no use recorded yet
    # 300 ml a day on each of the three days before today, 999 ml today (not a full day)
    for k, oil in ((3, 300.0), (2, 300.0), (1, 300.0), (0, 999.0)):
        at = now - k * 86_400.0
        _begin(store, 4 - k, at)
        store.end_cycle(CycleEnd(4 - k, at + 20, "completed", 20.0, oil, "smart", 3,
                                 local_day(at)), {"phase": "pausing", "cycle_no": 4 - k})
    f = reservoir_forecast(store, now)
    assert f["reservoir_ml"] == 4000 - 1899.0
    assert f["daily_use_ml"] == 300.0  # the full days only, none before the first on record
    assert f["refill_days"] == round((2101.0 - 400.0) / 300.0, 1)  # low level: 10 % of 4000
    assert reservoir_forecast(store, now, low_ml=2200.0)["refill_days"] == 0.0


def test_model_files_are_written_world_readable_whatever_the_umask(tmp_path):
    import os

    from guidelube.atomic import atomic_write_bytes

    old = os.umask(0o077)
    try:
        atomic_write_bytes(tmp_path / "model.json", b"{}")
    finally:
        os.umask(old)
    # the service runs as its own user: a model written by root or a deploy user is 0644
    assert oct((tmp_path / "model.json").stat().st_mode & 0o777) == "0o644"


class _FullDisk(StateStore):
    """Every transaction fails as SQLite fails on a full disk, once `full` is set."""

    full = False

    def transaction(self):  # type: ignore[override]
        from contextlib import contextmanager

        if self.full:
            @contextmanager
            def failing():
                raise sqlite3.OperationalError("database or disk is full")
                yield  # pragma: no cover

            return failing()
        return super().transaction()


def test_a_close_that_cannot_write_kept_changes_logs_each_as_json_and_marks_its_reserved_room(
        tmp_path, caplog):
    import logging
    import os

    from guidelube.state import unwritten

    store = _FullDisk(tmp_path / "s.db")
    marker = tmp_path / "s.db.unwritten"
    room = os.stat(marker)
    assert room.st_size == unwritten.MARKER_BYTES and not marker.read_bytes().strip()
    _begin(store, 1, 100.0)
    store.full = True
    _end(store, 1, 120.0)
    _begin(store, 2, 150.0)
    with caplog.at_level(logging.ERROR, logger="guidelube.state.store"):
        store.close()
    assert store.lost == 2
    records = [json.loads(m) for m in caplog.messages if m.startswith("{")]
    assert [r["unwritten"] for r in records] == ["end_cycle", "begin_cycle"]
    assert records[0]["end"]["cycle_no"] == 1 and records[0]["end"]["on_s"] == 20.0
    assert records[1]["cycle_no"] == 2 and "cycle_state" not in records[1]
    after = os.stat(marker)  # written over its own bytes: no new room needed on a full disk
    assert (after.st_ino, after.st_size) == (room.st_ino, room.st_size)
    assert unwritten.read_marker(tmp_path / "s.db") == {
        "changes": 2, "cycles": [1, 2], "error": "end_cycle: database or disk is full"}
    unwritten.clear_marker(tmp_path / "s.db")
    assert unwritten.read_marker(tmp_path / "s.db") is None
    assert marker.stat().st_size == unwritten.MARKER_BYTES


def test_the_unwritten_marker_goes_to_the_runtime_directory_when_its_room_is_gone(
        tmp_path, monkeypatch):
    from guidelube.state import unwritten

    run_dir = tmp_path / "run"
    run_dir.mkdir()
    monkeypatch.setenv("RUNTIME_DIRECTORY", str(run_dir))
    db = tmp_path / "s.db"  # never reserved: the state directory gave no room at start
    assert unwritten.write_marker(db, {"changes": 3, "cycles": [7]}) == run_dir / "s.db.unwritten"
    assert unwritten.read_marker(db) == {"changes": 3, "cycles": [7]}
    unwritten.clear_marker(db)
    assert unwritten.read_marker(db) is None and not list(run_dir.iterdir())
