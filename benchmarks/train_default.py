"""CPU time of the default `guidelube train` on the source's 48 rows (issue 11: under 2 CPU s),
for one or more installs side by side, runs interleaved so that a load spike hits all.

    .venv/bin/python benchmarks/train_default.py [--runs 7] [--install LABEL=PYTHON ...]

Each run is a fresh process: `PYTHON -m guidelube.cli train --data table_4_6_friction.csv
--inputs speed_rpm,doc_mm,feed_mm_rev --target FKZ_N --output OUT --no-progress` (and the
same for the dry current, table_5_1_current.csv / IZ_A), as a user types it: no thread
variables set. CPU = user + system of the child (os.wait4), so it counts every thread;
the machine's other jobs change it less than wall time, but not nothing: the minimum and
the median of the runs are given. Without --install, the current interpreter is measured.
`--floor` also runs benchmarks/train_floor.py (numpy least squares + 8-fold CV over the four
regression shapes: issue 29.6's floor) with each install's interpreter, in the same turns,
and gives each install's median CPU as a ratio to the floor's. The load average is read at
every run. Prints a markdown table and JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
DATA = REPO / "tools" / "guidelube_tools" / "sim" / "data"
TARGETS = {"friction": ("table_4_6_friction.csv", "FKZ_N"), "current": ("table_5_1_current.csv", "IZ_A")}


FLOOR = Path(__file__).resolve().parent / "train_floor.py"


def one_run(python: str, csv: str, target: str, out: Path,
            floor: bool = False) -> tuple[float, float]:
    env = {k: v for k, v in os.environ.items() if not k.endswith("_NUM_THREADS")}
    t0 = time.monotonic()
    argv = ([python, str(FLOOR), str(DATA / csv), target, str(out)] if floor else
            [python, "-m", "guidelube.cli", "train", "--data", str(DATA / csv),
             "--inputs", "speed_rpm,doc_mm,feed_mm_rev", "--target", target,
             "--output", str(out), "--no-progress"])
    proc = subprocess.Popen(argv, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    assert proc.stderr is not None
    err = proc.stderr.read()
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        raise SystemExit(f"{python}: train failed: {err.decode()[-500:]}")
    return usage.ru_utime + usage.ru_stime, time.monotonic() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=7)
    ap.add_argument("--install", action="append", default=[],
                    help="LABEL=PYTHON: an interpreter with guidelube and guidelube-tools")
    ap.add_argument("--floor", action="store_true",
                    help="also the least-squares floor (train_floor.py), in the same turns")
    args = ap.parse_args()
    installs = dict(i.split("=", 1) for i in args.install) or {"this": sys.executable}
    loads: list[float] = []
    tmp = Path(tempfile.mkdtemp(prefix="guidelube-train-bench-"))
    cpu: dict[tuple[str, str], list[float]] = {}
    wall: dict[tuple[str, str], list[float]] = {}
    for _ in range(args.runs):
        for label, python in installs.items():
            for name, (csv, target) in TARGETS.items():
                for floor in (False, True) if args.floor else (False,):
                    key = (f"{label} floor" if floor else label, name)
                    loads.append(os.getloadavg()[0])
                    c, w = one_run(python, csv, target, tmp / f"{key[0]}-{name}.json", floor)
                    cpu.setdefault(key, []).append(c)
                    wall.setdefault(key, []).append(w)
    rows = []
    for (label, name), values in cpu.items():
        rows.append({"install": label, "python": installs[label.removesuffix(" floor")],
                     "target": name,
                     "cpu_s_min": min(values), "cpu_s_median": statistics.median(values),
                     "wall_s_median": statistics.median(wall[(label, name)]), "cpu_s_all": values})
    print("| install | model | CPU s min | CPU s median | wall s median |")
    print("| --- | --- | --- | --- | --- |")
    for r in rows:
        print(f"| {r['install']} | {r['target']} | {r['cpu_s_min']:.2f} | {r['cpu_s_median']:.2f} "
              f"| {r['wall_s_median']:.2f} |")
    if args.floor:
        print()
        print("| install | model | CPU s median | floor CPU s median | ratio |")
        print("| --- | --- | --- | --- | --- |")
        for label in installs:
            for name in TARGETS:
                a = statistics.median(cpu[(label, name)])
                b = statistics.median(cpu[(f"{label} floor", name)])
                print(f"| {label} | {name} | {a:.2f} | {b:.2f} | {a / b:.1f} |")
    print(f"\nload average (1 min) at the runs: {min(loads):.1f}-{max(loads):.1f}")
    print(json.dumps({"python": platform.python_version(), "machine": platform.machine(),
                      "load_average": os.getloadavg(), "load_at_runs": loads,
                      "runs": args.runs, "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
