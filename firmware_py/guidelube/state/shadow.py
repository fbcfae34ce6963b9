"""The shadow ledger: what the timer pumped in shadow mode beside what smart mode would have
pumped, read from the cycle records. It keeps no counter of its own, so it cannot drift from
them, and it survives a restart because the records do.

A shadow cycle is a cycle record with run_mode 'shadow' that has ended (completed or
aborted). It is *decided* when the record carries smart mode's would-be decision (its
`shadow` column): those cycles make the comparison (pumped = the confirmed oil, smart = the
decision's planned oil). An undecided one (smart could not decide: it would have fallen
back to the timer and pumped the same) is counted apart, with why: untrusted input,
extrapolated (far outside a model's training range), no model, or other (no cut seen yet).

Periods run from local midnights, by the cycle's start, as the day counters do: today,
this week (since Monday), the last 7 days (today and the 6 days before) and the total
(the kept cycle records: [state] keep_cycles_days). Every query goes through the
`cycles_run_mode` index (run_mode, started_at): the ledger costs the shadow cycles only,
never a scan of every cycle.

It takes a connection (the store's or the web page's read-only one) and `now`, and reads
no clock.
"""

from __future__ import annotations

import json
import sqlite3
from datetime import datetime, timedelta
from typing import Any

UNDECIDED_REASONS = ("untrusted_input", "extrapolated", "no_model", "other")
PERIODS = ("today", "this_week", "last_7_days", "total")
PERIOD_LABELS = {"today": "today", "this_week": "this week (since Monday)",
                 "last_7_days": "last 7 days", "total": "total"}
_ENDED = "run_mode = 'shadow' AND status != 'pumping'"
_DECIDED = f"{_ENDED} AND shadow IS NOT NULL"


def undecided_reason(reasons: list[str]) -> str:
    """Why smart mode could not decide a cycle, from the cycle's recorded reasons."""
    text = " | ".join(str(r) for r in reasons)
    if "no valid " in text or "model configured" in text:
        return "no_model"
    if "far outside the trained range" in text or "extrapolat" in text:
        return "extrapolated"
    if "ordinary fallback" in text or "ordinary: state storage" in text:
        return "untrusted_input"
    return "other"


def period_starts(now: float) -> dict[str, float | None]:
    """Epoch seconds where each period starts (local midnights); None: no bound."""
    midnight = datetime.fromtimestamp(now).replace(hour=0, minute=0, second=0, microsecond=0)
    return {
        "today": midnight.timestamp(),
        "this_week": (midnight - timedelta(days=midnight.weekday())).timestamp(),
        "last_7_days": (midnight - timedelta(days=6)).timestamp(),
        "total": None,
    }


def saving_pct(pumped_ml: float, smart_ml: float) -> float | None:
    """100 x (1 - smart/pumped): how much less smart mode would have pumped."""
    return 100.0 * (1.0 - smart_ml / pumped_ml) if pumped_ml > 0 else None


def _figures(cycles: int, pumped: float | None, smart: float | None) -> dict[str, Any]:
    # the percentage is that of the rounded figures shown beside it, so that a reader who
    # recomputes it from them gets the same number
    p, s = round(float(pumped or 0.0), 1), round(float(smart or 0.0), 1)
    return {"cycles": int(cycles), "pumped_ml": p, "smart_ml": s, "saving_ml": round(p - s, 1),
            "saving_pct": saving_pct(p, s)}


def shadow_ledger(conn: sqlite3.Connection, now: float, *, recent: int = 5) -> dict[str, Any]:
    """The ledger (status --json's `shadow`): totals, per period, per would-be level, the
    undecided cycles by reason and the last `recent` shadow cycles side by side."""
    oil = "SUM(oil_ml), SUM(json_extract(shadow, '$.oil_ml'))"
    # one pass over the decided cycles (each record's JSON read once): the level mix, and
    # the totals as its sum; the periods read only their own days through the index
    levels: dict[str, Any] = {}
    n, pumped, smart = 0, 0.0, 0.0
    first: float | None = None
    last_at: float | None = None
    for r in conn.execute(
            f"SELECT json_extract(shadow, '$.level') AS lvl, COUNT(*), {oil},"
            f" MIN(started_at), MAX(started_at) FROM cycles WHERE {_DECIDED}"
            " GROUP BY lvl ORDER BY lvl"):
        levels["-" if r[0] is None else str(r[0])] = _figures(r[1], r[2], r[3])
        n += int(r[1])
        pumped += float(r[2] or 0.0)
        smart += float(r[3] or 0.0)
        first = r[4] if first is None else min(first, r[4])
        last_at = r[5] if last_at is None else max(last_at, r[5])
    doc = _figures(n, pumped, smart)
    doc.update({"first_at": first, "last_at": last_at})
    periods: dict[str, Any] = {}
    for name, since in period_starts(now).items():
        if since is None:
            periods[name] = _figures(n, pumped, smart)
            continue
        r = conn.execute(f"SELECT COUNT(*), {oil} FROM cycles WHERE {_DECIDED}"
                         " AND started_at >= ?", (since,)).fetchone()
        periods[name] = _figures(r[0], r[1], r[2])
    doc["periods"] = periods
    doc["levels"] = levels
    by_reason = dict.fromkeys(UNDECIDED_REASONS, 0)
    undecided_ml = 0.0
    for r in conn.execute(f"SELECT reasons, oil_ml FROM cycles WHERE {_ENDED}"
                          " AND shadow IS NULL"):
        by_reason[undecided_reason(_json_list(r[0]))] += 1
        undecided_ml += float(r[1] or 0.0)
    doc["undecided"] = sum(by_reason.values())
    doc["undecided_reasons"] = by_reason
    doc["undecided_pumped_ml"] = round(undecided_ml, 1)
    last = []
    for r in conn.execute(
            f"SELECT cycle_no, started_at, level, pri_s, oil_ml, shadow, reasons FROM cycles"
            f" WHERE {_ENDED} ORDER BY started_at DESC LIMIT ?", (max(0, recent),)):
        would = _json_dict(r[5])
        last.append({
            "cycle_no": r[0], "started_at": r[1], "pri_s": r[3], "oil_ml": r[4],
            "smart_level": would.get("level") if would else None,
            "smart_pri_s": would.get("pri_s") if would else None,
            "smart_oil_ml": would.get("oil_ml") if would else None,
            "undecided": None if would else undecided_reason(_json_list(r[6])),
        })
    doc["last_cycles"] = last
    return doc


def shadow_jobs(conn: sqlite3.Connection) -> list[dict[str, Any]]:
    """The decided shadow cycles grouped by job (their cutting conditions): per job, the
    would-be level mix and the oil pumped against would-have (the switch-over report)."""
    jobs: dict[tuple[Any, ...], dict[str, Any]] = {}
    for r in conn.execute(
            "SELECT json_extract(inputs, '$.conditions.speed_rpm'),"
            " json_extract(inputs, '$.conditions.doc_mm'),"
            " json_extract(inputs, '$.conditions.feed_mm_rev'),"
            " json_extract(shadow, '$.level'), COUNT(*), SUM(oil_ml),"
            " SUM(json_extract(shadow, '$.oil_ml')) FROM cycles"
            f" WHERE {_DECIDED} GROUP BY 1, 2, 3, 4 ORDER BY 1, 2, 3, 4"):
        key = (r[0], r[1], r[2])
        job = jobs.setdefault(key, {"speed_rpm": r[0], "doc_mm": r[1], "feed_mm_rev": r[2],
                                    "levels": {}, "cycles": 0, "pumped_ml": 0.0,
                                    "smart_ml": 0.0})
        job["levels"][str(r[3])] = int(r[4])
        job["cycles"] += int(r[4])
        job["pumped_ml"] += float(r[5] or 0.0)
        job["smart_ml"] += float(r[6] or 0.0)
    out = []
    for job in jobs.values():
        out.append(job | _figures(job["cycles"], job["pumped_ml"], job["smart_ml"]))
    return out


def shadow_curve(conn: sqlite3.Connection, since: float | None = None
                 ) -> list[tuple[float, float, float]]:
    """(end time, cumulative pumped ml, cumulative would-have ml) of every decided shadow
    cycle: the curves end at the ledger's pumped_ml and smart_ml."""
    q = (f"SELECT ended_at, oil_ml, json_extract(shadow, '$.oil_ml') FROM cycles"
         f" WHERE {_DECIDED}")
    args: tuple[Any, ...] = ()
    if since is not None:
        q += " AND started_at >= ?"
        args = (since,)
    pumped = smart = 0.0
    out = []
    for r in conn.execute(q + " ORDER BY started_at", args):
        pumped += float(r[1] or 0.0)
        smart += float(r[2] or 0.0)
        out.append((float(r[0]), pumped, smart))
    return out


def _json_list(text: Any) -> list[str]:
    try:
        v = json.loads(text) if text else []
    except ValueError:
        return []
    return [str(x) for x in v] if isinstance(v, list) else []


def _json_dict(text: Any) -> dict[str, Any] | None:
    try:
        v = json.loads(text) if text else None
    except ValueError:
        return None
    return v if isinstance(v, dict) else None


def shadow_state(ledger: dict[str, Any]) -> dict[str, Any] | None:
    """The ledger trimmed for the retained MQTT state (payloads.ShadowSummary); None before
    the first shadow cycle (the state then carries no `shadow`)."""
    if not ledger.get("cycles") and not ledger.get("undecided"):
        return None
    keys = ("cycles", "pumped_ml", "smart_ml", "saving_pct")
    return ({k: ledger[k] for k in keys}
            | {"undecided": ledger["undecided"],
               "undecided_reasons": dict(ledger["undecided_reasons"]),
               "periods": {p: {k: v[k] for k in keys}
                           for p, v in ledger["periods"].items()}})
