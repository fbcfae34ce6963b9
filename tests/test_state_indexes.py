"""History that does not grow with time: every query that the controller's start-up, a few
polls, `guidelube status` (text, --json, --shadow-report), `guidelube export cuts` and the
web page's History make is caught as it runs (a trace on every SQLite connection they
open), and its EXPLAIN QUERY PLAN shows no full scan of `cycles` or `cuts`. A scan that
walks an index under a LIMIT (the last N cycles) stops after N rows and is allowed, and so
is a walk of a partial index (cycles_open holds the cycles still pumping, at most one).

The database is benchmarks/history_db.py's (the generator of the year-long benchmark file),
two days of it: a query plan does not depend on the size of the tables."""

from __future__ import annotations

import contextlib
import io
import re
import sqlite3
import sys
from pathlib import Path

import pytest
from controller_support import ScriptedMachine, base_config
from guidelube.clock import SimulatedClock
from guidelube.controller.loop import Controller
from guidelube.controller.models import ModelSet
from guidelube.hmi.history import HistoryReader
from guidelube.state import StateStore

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
from history_db import make_history_db  # noqa: E402

FULL_SCAN = re.compile(r"\bSCAN (cycles|cuts)\b")
BIG = ("cycles", "cuts")


@pytest.fixture
def traced(monkeypatch):
    """Every statement run on any SQLite connection opened while the test runs."""
    seen: list[str] = []
    real = sqlite3.connect

    def connect(*args, **kwargs):
        conn = real(*args, **kwargs)
        conn.set_trace_callback(seen.append)
        return conn

    monkeypatch.setattr(sqlite3, "connect", connect)
    return seen


def _plan_problems(db: Path, statements: list[str]) -> list[str]:
    conn = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    # a partial index holds only its rows (cycles_open: the cycles still pumping): walking
    # it is no scan of the table
    partial = {r[1] for t in BIG for r in conn.execute(f"PRAGMA index_list({t})") if r[4]}
    problems = []
    checked = 0
    for sql in dict.fromkeys(statements):
        words = sql.strip().split(None, 1)
        if not words or words[0].upper() not in ("SELECT", "DELETE", "UPDATE", "WITH"):
            continue
        if not any(re.search(rf"\b{t}\b", sql) for t in BIG):
            continue
        checked += 1
        plan = [r[3] for r in conn.execute("EXPLAIN QUERY PLAN " + sql)]
        for line in plan:
            bounded = "USING" in line and "LIMIT" in sql.upper()
            if FULL_SCAN.search(line) and not bounded and not any(
                    line.endswith(f"INDEX {name}") for name in partial):
                problems.append(f"{sql}\n    -> {line}")
    conn.close()
    assert checked >= 5, statements  # the trace did catch the queries
    return problems


@pytest.fixture
def history(tmp_path):
    db = tmp_path / "state.db"
    make_history_db(db, days=2.0, shadow_days=1.0, end=1_800_000_000.0)
    return db


def test_start_up_and_polls_scan_no_cycles_or_cuts(history, tmp_path, traced):
    cfg = base_config(tmp_path, state={"db_path": str(history)})
    clock = SimulatedClock(1_800_000_100.0)
    store = StateStore(history, machine="m1")
    ctl = Controller(cfg, ScriptedMachine(clock), clock, store, ModelSet.load(cfg.models),
                     mode="shadow")
    ctl.start()
    assert ctl.handle_command("job", {"speed_rpm": 1000, "doc_mm": 0.5,
                                      "feed_mm_rev": 0.1})["ok"]
    for _ in range(400):  # a cycle or two: decisions, cycle records, cuts, the state doc
        ctl.step()
        clock.advance(cfg.controller.poll_period_s)
    ctl.close()
    assert any("INSERT INTO cuts" in s for s in traced)
    assert any("INSERT OR IGNORE INTO cycles" in s for s in traced)
    assert _plan_problems(history, traced) == []


def test_status_export_and_report_scan_no_cycles_or_cuts(history, tmp_path, traced):
    from guidelube.cli import main

    out = io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(io.StringIO()):
        assert main(["status", "--db", str(history)]) == 0
        assert main(["status", "--db", str(history), "--json"]) == 0
        assert main(["status", "--db", str(history), "--shadow-report",
                     str(tmp_path / "r.md")]) == 0
        assert main(["export", "cuts", "--db", str(history), "--since",
                     str(1_800_000_000.0 - 3600), str(tmp_path / "cuts.csv")]) == 0
    assert "shadow:" in out.getvalue()
    assert _plan_problems(history, traced) == []


def test_history_page_queries_scan_no_cycles_or_cuts(history, traced):
    reader = HistoryReader(history)
    end = 1_800_000_000.0
    reader.cycles(20)
    reader.counters()
    reader.reservoir()
    reader.active_alarms()
    assert reader.oil_since(end - 3600)
    assert reader.shadow(end)["cycles"] > 0
    assert reader.shadow_curve()
    reader.close()
    assert _plan_problems(history, traced) == []


def test_the_plan_check_catches_a_full_scan(history):
    """The checks above can fail: a filter no index serves is caught, an indexed one not."""
    scans = ["SELECT * FROM cycles WHERE oil_ml > 1", "SELECT COUNT(*) FROM cuts"]
    problems = _plan_problems(history, scans + [
        "SELECT * FROM cycles WHERE cycle_no = 3",
        "SELECT * FROM cycles WHERE status = 'pumping' ORDER BY cycle_no DESC LIMIT 1",
        "SELECT ended_at, oil_ml FROM cycles WHERE ended_at >= 0 ORDER BY ended_at",
        "SELECT * FROM cuts WHERE started_at >= 0 ORDER BY started_at"])
    assert [p.split("\n")[0] for p in problems] == scans


def test_history_counters_read_the_newest_days_only(tmp_path):
    """The page shows today, this week and the last 7 days: it reads the newest 8 day
    counters (and every total, mode and level one), not a row per day since the start."""
    db = tmp_path / "month.db"
    make_history_db(db, days=30.0, shadow_days=0.0, end=1_800_000_000.0)
    reader = HistoryReader(db)
    got = reader.counters()
    reader.close()
    conn = sqlite3.connect(db)
    days = sorted(r[0] for r in conn.execute("SELECT key FROM counters WHERE scope = 'day'"))
    total = conn.execute("SELECT oil_ml FROM counters WHERE scope = 'total'").fetchone()[0]
    conn.close()
    assert len(days) >= 30 and sorted(got["day"]) == days[-8:]
    assert got["total"]["all"]["oil_ml"] == total and set(got["level"]) == set("12345")


def test_the_shadow_ledger_sums_its_trial_through_its_expression_index(history, traced):
    # the first state document carries the ledger: its whole-trial level mix and sums go
    # through cycles_shadow (the ledger's json_extract expressions, indexed)
    from guidelube.state.shadow import shadow_ledger

    conn = sqlite3.connect(str(history))
    doc = shadow_ledger(conn, 1_800_000_100.0)
    conn.close()
    assert doc["cycles"] > 0 and doc["levels"]
    ro = sqlite3.connect(f"file:{history}?mode=ro", uri=True)
    plans = [" / ".join(r[3] for r in ro.execute("EXPLAIN QUERY PLAN " + sql))
             for sql in dict.fromkeys(traced) if "GROUP BY lvl" in sql]
    ro.close()
    assert plans and all("INDEX cycles_shadow" in p for p in plans), plans
