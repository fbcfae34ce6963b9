"""The web page's read-only view of the state database (alarms, cycles, counters, oil).

Its own SQLite connection, opened read-only (mode=ro): the database is in WAL mode, so a
reader never blocks the control loop's writes, and nothing here can change a record. One
connection shared by the server's threads under a lock (queries take milliseconds).
"""

from __future__ import annotations

import json
import sqlite3
import threading
from datetime import date, timedelta
from pathlib import Path
from typing import Any


class HistoryReader:
    def __init__(self, db_path: Path) -> None:
        self.path = db_path
        self._conn: sqlite3.Connection | None = None
        self._lock = threading.Lock()
        self._shadow_cache: tuple[Any, tuple[dict[str, Any],
                                             list[tuple[float, float, float]]]] | None = None

    def _c(self) -> sqlite3.Connection:
        if self._conn is None:
            conn = sqlite3.connect(f"file:{self.path}?mode=ro", uri=True, timeout=1.0,
                                   check_same_thread=False)
            conn.row_factory = sqlite3.Row
            self._conn = conn
        return self._conn

    def close(self) -> None:
        with self._lock:
            if self._conn is not None:
                self._conn.close()
                self._conn = None

    def _rows(self, sql: str, args: tuple[Any, ...] = ()) -> list[dict[str, Any]]:
        with self._lock:
            return [dict(r) for r in self._c().execute(sql, args).fetchall()]

    def active_alarms(self) -> list[dict[str, Any]]:
        return self._rows("SELECT code, message, raised_at, acked_at FROM alarms"
                          " WHERE cleared_at IS NULL ORDER BY raised_at")

    def cycles(self, limit: int = 20) -> list[dict[str, Any]]:
        out = self._rows("SELECT * FROM cycles ORDER BY cycle_no DESC LIMIT ?", (limit,))
        for d in out:
            for k in ("inputs", "reasons", "shadow"):
                if d.get(k) is not None:
                    try:
                        d[k] = json.loads(d[k])
                    except ValueError:
                        d[k] = None
        return out

    def counters(self, days: int = 8) -> dict[str, dict[str, dict[str, float]]]:
        """The oil counters: total, per mode, per level, and the newest `days` local days
        (the page shows today, this week and the last 7 days): two index searches, the same
        cost after a year of days as after one."""
        out: dict[str, dict[str, dict[str, float]]] = {}
        for r in self._rows(
                "SELECT * FROM counters WHERE scope IN ('total', 'mode', 'level')"
                " UNION ALL SELECT * FROM (SELECT * FROM counters WHERE scope = 'day'"
                " ORDER BY key DESC LIMIT ?)", (days,)):
            out.setdefault(r["scope"], {})[r["key"]] = {
                "oil_ml": r["oil_ml"], "on_s": r["on_s"], "cycles": r["cycles"]}
        return out

    def reservoir(self) -> dict[str, Any]:
        rows = self._rows("SELECT * FROM reservoir WHERE id = 1")
        if not rows:
            return {}
        r = rows[0]
        return {"capacity_ml": r["capacity_ml"], "used_ml": r["used_ml"],
                "remaining_ml": max(0.0, r["capacity_ml"] - r["used_ml"]),
                "refilled_at": r["refilled_at"]}

    def oil_since(self, since: float) -> list[tuple[float, float]]:
        """(end time, oil ml) of every cycle that ended after `since`, in order."""
        rows = self._rows("SELECT ended_at, oil_ml FROM cycles WHERE ended_at >= ?"
                          " AND oil_ml IS NOT NULL ORDER BY ended_at", (since,))
        return [(float(r["ended_at"]), float(r["oil_ml"])) for r in rows]

    def shadow(self, now: float) -> dict[str, Any]:
        """The shadow ledger (guidelube.state.shadow), as `guidelube status` gives it."""
        return self._shadow(now)[0]

    def shadow_curve(self, now: float | None = None) -> list[tuple[float, float, float]]:
        """Cumulative pumped and would-have oil of the shadow cycles, for the chart."""
        import time

        return self._shadow(time.time() if now is None else now)[1]

    def _shadow(self, now: float) -> tuple[dict[str, Any], list[tuple[float, float, float]]]:
        """Ledger and curve, read again only when a cycle was recorded or ended, or the
        local day changed, since the last reading (two index look-ups tell): a page load
        then costs the same on a year of records as on a day (a long shadow trial costs
        its read once per cycle, not once per request)."""
        from guidelube.state import local_day
        from guidelube.state.shadow import shadow_curve, shadow_ledger

        with self._lock:
            c = self._c()
            key = (tuple(c.execute("SELECT (SELECT MAX(cycle_no) FROM cycles),"
                                   " (SELECT MAX(ended_at) FROM cycles)").fetchone()),
                   local_day(now))
            if self._shadow_cache is None or self._shadow_cache[0] != key:
                self._shadow_cache = (key, (shadow_ledger(c, now, recent=20),
                                            shadow_curve(c)))
            return self._shadow_cache[1]


def oil_summary(counters: dict[str, dict[str, dict[str, float]]], today: str,
                ordinary_oil_ml: float) -> list[dict[str, Any]]:
    """Rows of oil used against what the maker's timer would have used for as many cycles
    (the same pause: one ordinary cycle per cycle run)."""
    days = counters.get("day", {})
    d0 = date.fromisoformat(today)
    week_days = {(d0 - timedelta(days=i)).isoformat() for i in range(7)}
    since_monday = {(d0 - timedelta(days=i)).isoformat() for i in range(d0.weekday() + 1)}

    def _sum(keys: set[str]) -> dict[str, float]:
        oil = sum(days[k]["oil_ml"] for k in keys if k in days)
        cycles = sum(days[k]["cycles"] for k in keys if k in days)
        return {"oil_ml": oil, "cycles": cycles}

    rows: list[tuple[str, dict[str, float]]] = [
        ("today", _sum({today})), ("this week (since Monday)", _sum(since_monday)),
        ("last 7 days", _sum(week_days)),
        ("total", counters.get("total", {}).get("all", {"oil_ml": 0.0, "cycles": 0})),
    ]
    for k, v in sorted(counters.get("level", {}).items()):
        rows.append((f"level {k}", v))
    for k, v in sorted(counters.get("mode", {}).items()):
        rows.append((f"mode {k}", v))
    out = []
    for label, v in rows:
        timer = float(v.get("cycles", 0)) * ordinary_oil_ml
        oil = float(v.get("oil_ml", 0.0))
        out.append({"what": label, "cycles": int(v.get("cycles", 0)), "oil_ml": oil,
                    "timer_ml": timer,
                    "saving_pct": (100.0 * (1 - oil / timer)) if timer > 0 else None})
    return out
