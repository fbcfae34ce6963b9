"""History that does not grow with time (issue 29 item 4): `GET /history`, the controller's
start-up and `guidelube status --json` on a year of 24/7 history against the same on a day
of it (the floor), in one run, interleaved.

    .venv/bin/python benchmarks/history_bench.py [--rounds 15] [--year-db FILE] [--keep DIR]

The databases come from benchmarks/history_db.py (a year: ~98.5k cycles, ~300k cutting
windows; a day: ~270 cycles). Both end now, so "today" and the last 7 days hold records.
- GET /history: the web page's real server (guidelube.hmi.server, as `guidelube run` starts
  it) on the database, a keep-alive-free urllib GET, wall time of the whole answer, median.
- start-up: Controller.start() in process (the tests' scripted machine, no Modbus): the
  stored state restored, the open cycles repaired, the last lubrication found, the
  retention prune, the models recorded, the first state document (the shadow summary
  included); on a fresh copy of the file each round, median.
- start-up with the quick_check deferred: the same as `guidelube run` opens the store
  (`open_for_controller(defer_check=True)`): the integrity check (PRAGMA quick_check,
  which reads every page of the file: issue 21's damaged-file detection) runs after the
  first poll, beside the loop, so this is what READY and the first poll wait for; "start-up"
  is the check inside the open, as before.
- status: `guidelube status --json --db FILE` as a process, wall time, median.
- start-up with the quick_check deferred on a third file: the year with the day's half-day
  shadow trial instead of 7 days (the shadow ledger the first state document carries
  reads the trial's cycles: it grows with the trial, not with the year).
Each ratio is year / day, measured in the same run; the target is <= 1.2.
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "tests"))
sys.path.insert(0, str(REPO / "benchmarks"))
from history_db import make_history_db  # noqa: E402


def _hmi(db: Path, tmp: Path):  # type: ignore[no-untyped-def]
    from controller_support import base_config
    from guidelube.controller.api import CommandQueue
    from guidelube.hmi.server import make_hmi

    cfg = base_config(tmp, state={"db_path": str(db)}, hmi={"listen": "127.0.0.1:0"})
    hmi = make_hmi(cfg, CommandQueue(), db_path=db, config_dir=tmp, on_problem=lambda p: None)
    hmi.start()
    return hmi


def get_history_s(base: str) -> float:
    t = time.perf_counter()
    with urllib.request.urlopen(base + "/history", timeout=30) as r:
        body = r.read()
    dt = time.perf_counter() - t
    assert b"Oil against" in body
    return dt


def start_up_s(db: Path, tmp: Path, integrity: bool = True) -> float:
    from controller_support import ScriptedMachine, base_config
    from guidelube.clock import SimulatedClock
    from guidelube.controller.loop import Controller
    from guidelube.controller.models import ModelSet
    from guidelube.state import StateStore

    copy = tmp / f"start-{time.monotonic_ns()}.db"
    shutil.copyfile(db, copy)
    cfg = base_config(tmp, state={"db_path": str(copy)})
    clock = SimulatedClock(time.time())
    models = ModelSet.load(cfg.models)
    t = time.perf_counter()
    # integrity False: the quick check deferred to after the first poll, as run does
    store = StateStore(copy, machine="m1", check_integrity=integrity)
    ctl = Controller(cfg, ScriptedMachine(clock), clock, store, models, mode="shadow")
    ctl.start()
    ctl.state_doc()
    dt = time.perf_counter() - t
    store.check_integrity_later()  # what the first poll starts: done before the next round
    store.wait_integrity(120.0)
    ctl.close()
    for p in tmp.glob(copy.name + "*"):
        p.unlink()
    return dt


def status_s(db: Path) -> float:
    t = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "guidelube.cli", "status", "--json", "--db",
                        str(db)], capture_output=True, timeout=120)
    dt = time.perf_counter() - t
    assert r.returncode == 0, r.stderr
    return dt


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=15)
    ap.add_argument("--year-db", default=None, help="reuse a year database made before")
    ap.add_argument("--keep", default=None, help="keep the databases in this folder")
    a = ap.parse_args()
    tmp = Path(a.keep or tempfile.mkdtemp(prefix="history-bench-"))
    tmp.mkdir(parents=True, exist_ok=True)
    end = time.time()
    day, year = tmp / "day.db", Path(a.year_db) if a.year_db else tmp / "year.db"
    if not day.exists():
        make_history_db(day, 1.0, end=end, shadow_days=0.5)
    if not year.exists():
        t = time.perf_counter()
        counts = make_history_db(year, 365.0, end=end)
        print(f"year database: {counts} in {time.perf_counter() - t:.0f} s", file=sys.stderr)
    # the year with the day's half-day shadow trial: what start-up reads of the shadow
    # ledger grows with the trial (7 days in the year), not with the year
    year_trial = tmp / "year-half-day-trial.db"
    if not year_trial.exists():
        make_history_db(year_trial, 365.0, end=end, shadow_days=0.5)
    dbs = {"day": day, "year": year}
    servers = {k: _hmi(v, tmp) for k, v in dbs.items()}
    bases = {k: "http://{}:{}".format(*s.address) for k, s in servers.items()}
    results: dict[str, dict[str, list[float]]] = {
        m: {"day": [], "year": []} for m in ("GET /history", "start-up",
                                            "start-up, quick_check deferred",
                                            "status --json")}
    trial: list[float] = []
    try:
        for k in dbs:  # warm: the page's first read opens its connection
            get_history_s(bases[k])
        for _ in range(a.rounds):
            for k, db in dbs.items():  # interleaved: the same load on both
                for _ in range(5):
                    results["GET /history"][k].append(get_history_s(bases[k]))
                results["start-up"][k].append(start_up_s(db, tmp))
                results["start-up, quick_check deferred"][k].append(
                    start_up_s(db, tmp, integrity=False))
                results["status --json"][k].append(status_s(db))
            trial.append(start_up_s(year_trial, tmp, integrity=False))
    finally:
        for s in servers.values():
            s.close()
    load = os.getloadavg()[0]
    sizes = {k: v.stat().st_size / 1e6 for k, v in dbs.items()}
    print(f"machine: {platform.node()} {platform.machine()} {os.cpu_count()} CPU, Python "
          f"{platform.python_version()}, load average {load:.1f}; rounds {a.rounds}; "
          f"databases: day {sizes['day']:.1f} MB, year {sizes['year']:.1f} MB")
    print("| measure | a day (floor) | a year | ratio |")
    print("|---|---:|---:|---:|")
    for m, r in results.items():
        d, y = statistics.median(r["day"]), statistics.median(r["year"])
        print(f"| {m} (median) | {d * 1000:.1f} ms | {y * 1000:.1f} ms | {y / d:.2f} |")
    d = statistics.median(results["start-up, quick_check deferred"]["day"])
    y = statistics.median(trial)
    print(f"| start-up, quick_check deferred, the year with the day's half-day shadow trial"
          f" (median) | {d * 1000:.1f} ms | {y * 1000:.1f} ms | {y / d:.2f} |")
    if not a.keep:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
