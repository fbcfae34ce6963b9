"""A state database with DAYS of 24/7 history, as `guidelube run` would have left it: the
controller's own schema (StateStore creates the file), cycle records with inputs, reasons
and (in the shadow weeks) the would-be decision, cutting windows, day/mode/level counters
that agree with the records, the reservoir and a cycle state. For the history benchmark
(benchmarks/history_bench.py) and for tests that need a big file (tests/test_state_indexes.py).

    .venv/bin/python benchmarks/history_db.py OUT.db [--days 365] [--seed 1]

The defaults give the machine of issue 29: one cycle every ~5.3 min (98.6k a year), ~3.7
cutting windows a cycle (362k), about 140 MB. The first 7 days are in shadow mode (the
plant's trial), the rest smart, with an ordinary fallback now and then. Timestamps end at
--end (default: now), so "today" and "the last 7 days" hold records.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import random
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "firmware_py"))

CYCLE_S = 320.0  # 98.6k cycles in 365 days
CUTS_PER_CYCLE = 3.67
FLOW_ML_MIN = 36.0
ORDINARY_PRI_S = 30.0
LEVELS = [(1, 10.0, 518.0, 1.21), (2, 14.0, 523.0, 1.30), (3, 18.0, 535.0, 1.38),
          (4, 22.0, 545.0, 1.44), (5, 26.0, 565.0, 1.52)]
JOBS = [(1000, 0.5, 0.1), (1400, 1.0, 0.15), (1800, 1.5, 0.2), (2200, 2.0, 0.25),
        (2600, 2.5, 0.3)]
MODELS = {slot: hashlib.sha256(slot.encode()).hexdigest()
          for slot in ("friction_z", "current_z")}


def _decision(level: int, rng: random.Random) -> tuple[dict, dict, list[str]]:
    lvl, pri, f_dry, i_dry = LEVELS[level - 1]
    im = round(i_dry * rng.uniform(0.95, 1.05), 4)
    ratio = min(1.0, im / i_dry)
    pri_s = round(pri * ratio, 2)
    decision = {"level": lvl, "base_pri_s": pri, "ratio": ratio, "pri_s": pri_s,
                "oil_ml": round(pri_s * FLOW_ML_MIN / 60.0, 3), "mode": "smart",
                "pause_s": 300.0, "unmargined_level": lvl, "friction_margin_n": 0.0,
                "margin_raised": False}
    speed, doc, feed = JOBS[level - 1]
    inputs = {"conditions": {"speed_rpm": speed, "doc_mm": doc, "feed_mm_rev": feed},
              "f_dry_z_n": f_dry + rng.uniform(-2, 2), "i_dry_z_a": i_dry, "im_z_a": im,
              "axis": "z", "unmargined_level": lvl, "friction_margin_n": 0.0,
              "margin_raised": False, "models": MODELS}
    return decision, inputs, []


def make_history_db(path: str | Path, days: float = 365.0, *, end: float | None = None,
                    shadow_days: float = 7.0, seed: int = 1) -> dict[str, int]:
    """Write the database at `path` (which must not exist); the counts written."""
    from guidelube.state import StateStore, local_day

    path = Path(path)
    if path.exists():
        raise FileExistsError(f"{path}: exists; give a new file")
    store = StateStore(path, reservoir_ml=4000.0, machine="lathe-1")
    store.close()
    import sqlite3

    conn = sqlite3.connect(str(path), isolation_level=None)
    conn.execute("PRAGMA journal_mode=WAL")
    rng = random.Random(seed)
    end = time.time() if end is None else end
    start = end - days * 86_400.0
    shadow_until = start + shadow_days * 86_400.0
    cycles, cuts = [], []
    counters: dict[tuple[str, str], list[float]] = {}
    t = start
    n = 0
    while t < end - CYCLE_S:
        n += 1
        level = 1 + (int((t - start) // 3600.0) % 5)  # a job an hour, the five levels
        smart, inputs, reasons = _decision(level, rng)
        run_mode = "shadow" if t < shadow_until else "smart"
        fallback = rng.random() < 0.02
        if run_mode == "shadow" or fallback:
            pri, mode, lvl = ORDINARY_PRI_S, "ordinary", None
            base, ratio = ORDINARY_PRI_S, 1.0
            if fallback:
                reasons = ["ordinary fallback: z_current: stale"]
        else:
            pri, mode, lvl = smart["pri_s"], "smart", smart["level"]
            base, ratio = smart["base_pri_s"], smart["ratio"]
        shadow = json.dumps(smart) if run_mode == "shadow" and not fallback else None
        on_s = pri
        oil = round(on_s * FLOW_ML_MIN / 60.0, 3)
        ended = t + on_s
        cycles.append((n, t, ended, "completed", mode, run_mode, lvl, base, ratio, pri, on_s,
                       oil, shadow, json.dumps(inputs), json.dumps(reasons)))
        day = local_day(t)
        keys = [("total", "all"), ("mode", mode), ("day", day)]
        if lvl is not None:
            keys.append(("level", str(lvl)))
        for k in keys:
            c = counters.setdefault(k, [0.0, 0.0, 0])
            c[0] += oil
            c[1] += on_s
            c[2] += 1
        w_start = ended + 5.0
        while rng.random() < CUTS_PER_CYCLE / (1 + CUTS_PER_CYCLE) and w_start < t + CYCLE_S:
            speed, doc, feed = JOBS[level - 1]
            length = rng.uniform(10.0, 40.0)
            cuts.append((w_start, w_start + length, speed, doc, feed,
                         round(LEVELS[level - 1][3] * rng.uniform(0.95, 1.05), 4), None,
                         round(rng.uniform(8, 14), 3), json.dumps({"guideway": 24.0}),
                         mode, w_start - ended))
            w_start += length + 10.0
        t += CYCLE_S
    conn.execute("BEGIN")
    conn.executemany(
        "INSERT INTO cycles (cycle_no, started_at, ended_at, status, mode, run_mode, level,"
        " base_pri_s, ratio, pri_s, on_s, oil_ml, shadow, inputs, reasons)"
        " VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?,?,?)", cycles)
    conn.executemany(
        "INSERT INTO cuts (started_at, ended_at, speed_rpm, doc_mm, feed_mm_rev, im_a,"
        " x_current_a, spindle_current_a, temperatures, mode, since_lube_s)"
        " VALUES (?,?,?,?,?,?,?,?,?,?,?)", cuts)
    conn.executemany(
        "INSERT INTO counters (scope, key, oil_ml, on_s, cycles) VALUES (?,?,?,?,?)",
        [(s, k, v[0], v[1], v[2]) for (s, k), v in counters.items()])
    conn.execute("UPDATE reservoir SET used_ml = 1200.0 WHERE id = 1")
    state = {"format": 2, "mode": "smart", "cycle": {"phase": "idle", "cycle_no": n}}
    conn.execute("INSERT OR REPLACE INTO cycle_state (id, state, updated_at) VALUES (1,?,?)",
                 (json.dumps(state), end))
    conn.execute("INSERT OR REPLACE INTO meta (key, value) VALUES ('mode', 'smart')")
    conn.execute("COMMIT")
    conn.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    conn.close()
    return {"cycles": len(cycles), "cuts": len(cuts)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", help="the new database file")
    ap.add_argument("--days", type=float, default=365.0)
    ap.add_argument("--shadow-days", type=float, default=7.0)
    ap.add_argument("--end", type=float, default=None, help="epoch of the last record")
    ap.add_argument("--seed", type=int, default=1)
    a = ap.parse_args()
    counts = make_history_db(a.out, a.days, end=a.end, shadow_days=a.shadow_days, seed=a.seed)
    size = Path(a.out).stat().st_size / 1e6
    print(f"{a.out}: {counts['cycles']} cycles, {counts['cuts']} cuts, {size:.1f} MB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
