"""The state database's read-only queries (cycles, cuts, alarms, models, meta): a part of
`StateStore` kept beside it so that the store stays small; every query goes through the
store's own connection and the indexes its schema makes (tests/test_state_indexes.py)."""

from __future__ import annotations

import json
import sqlite3
from typing import Any


class StateReads:
    """Mixin of StateStore: reads only, through `self.conn`."""

    conn: sqlite3.Connection

    def open_cycle(self) -> dict[str, Any] | None:
        row = self.conn.execute(
            "SELECT * FROM cycles WHERE status = 'pumping' ORDER BY cycle_no DESC LIMIT 1"
        ).fetchone()
        return dict(row) if row else None

    def open_cycles(self) -> list[dict[str, Any]]:
        """Every cycle record still 'pumping' (at most one in normal running), oldest first:
        read through the cycles_open partial index, whatever the number of records."""
        rows = self.conn.execute(
            "SELECT * FROM cycles WHERE status = 'pumping' ORDER BY cycle_no").fetchall()
        return [dict(r) for r in rows]

    def cycles(self, limit: int = 10, since: float | None = None) -> list[dict[str, Any]]:
        q = "SELECT * FROM cycles"
        args: tuple[Any, ...] = ()
        if since is not None:
            q += " WHERE started_at >= ?"
            args = (since,)
        q += " ORDER BY cycle_no DESC LIMIT ?"
        rows = self.conn.execute(q, (*args, limit)).fetchall()
        out = []
        for r in rows:
            d = dict(r)
            for k in ("inputs", "reasons", "shadow"):
                if d.get(k) is not None:
                    d[k] = json.loads(d[k])
            out.append(d)
        return out

    def cycle(self, cycle_no: int) -> dict[str, Any] | None:
        row = self.conn.execute("SELECT * FROM cycles WHERE cycle_no = ?", (cycle_no,)).fetchone()
        if row is None:
            return None
        d = dict(row)
        for k in ("inputs", "reasons", "shadow"):
            if d.get(k) is not None:
                d[k] = json.loads(d[k])
        return d

    def last_lube_end(self) -> float | None:
        """The newest end (or start, of a cycle not ended) on record: MAX(COALESCE(ended_at,
        started_at)) as two index look-ups (cycles_ended) instead of a scan of every cycle."""
        ended = self.conn.execute("SELECT MAX(ended_at) FROM cycles").fetchone()[0]
        open_ = self.conn.execute(
            "SELECT MAX(started_at) FROM cycles WHERE ended_at IS NULL").fetchone()[0]
        values = [float(v) for v in (ended, open_) if v is not None]
        return max(values) if values else None

    def active_alarms(self) -> list[dict[str, Any]]:
        rows = self.conn.execute(
            "SELECT * FROM alarms WHERE cleared_at IS NULL ORDER BY raised_at"
        ).fetchall()
        return [dict(r) | {"details": json.loads(r["details"])} for r in rows]

    def alarms(self, limit: int = 100) -> list[dict[str, Any]]:
        rows = self.conn.execute(
            "SELECT * FROM alarms ORDER BY id DESC LIMIT ?", (limit,)
        ).fetchall()
        return [dict(r) | {"details": json.loads(r["details"])} for r in rows]

    def models(self) -> dict[str, dict[str, Any]]:
        return {r["role"]: dict(r) for r in self.conn.execute("SELECT * FROM models")}

    def meta(self, key: str) -> str | None:
        row = self.conn.execute("SELECT value FROM meta WHERE key = ?", (key,)).fetchone()
        return str(row[0]) if row else None

    def cuts(self, since: float = 0.0) -> list[dict[str, Any]]:
        rows = self.conn.execute(
            "SELECT * FROM cuts WHERE started_at >= ? ORDER BY started_at", (since,)
        ).fetchall()
        return [dict(r) | {"temperatures": json.loads(r["temperatures"])} for r in rows]
