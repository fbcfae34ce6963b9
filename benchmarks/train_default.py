"""CPU time of the default `guidelube train` on the source's 48 rows (issue 11: under 2 CPU s),
for one or more installs side by side, runs interleaved so that a load spike hits all.

    .venv/bin/python benchmarks/train_default.py [--runs 7] [--install LABEL=PYTHON ...]

Each run is a fresh process: `PYTHON -m guidelube.cli train --data table_4_6_friction.csv
--inputs speed_rpm,doc_mm,feed_mm_rev --target FKZ_N --output OUT --no-progress` (and the
same for the dry current, table_5_1_current.csv / IZ_A), as a user types it: no thread
variables set. CPU = user + system of the child (os.wait4), so it counts every thread;
the machine's other jobs change it less than wall time, but not nothing: the minimum and
the median of the runs are given. Without --install, the current interpreter is measured.
Prints a markdown table and JSON.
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


def one_run(python: str, csv: str, target: str, out: Path) -> tuple[float, float]:
    env = {k: v for k, v in os.environ.items() if not k.endswith("_NUM_THREADS")}
    t0 = time.monotonic()
    proc = subprocess.Popen([python, "-m", "guidelube.cli", "train", "--data", str(DATA / csv),
                             "--inputs", "speed_rpm,doc_mm,feed_mm_rev", "--target", target,
                             "--output", str(out), "--no-progress"],
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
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
    args = ap.parse_args()
    installs = dict(i.split("=", 1) for i in args.install) or {"this": sys.executable}
    tmp = Path(tempfile.mkdtemp(prefix="guidelube-train-bench-"))
    cpu: dict[tuple[str, str], list[float]] = {}
    wall: dict[tuple[str, str], list[float]] = {}
    for _ in range(args.runs):
        for label, python in installs.items():
            for name, (csv, target) in TARGETS.items():
                c, w = one_run(python, csv, target, tmp / f"{label}-{name}.json")
                cpu.setdefault((label, name), []).append(c)
                wall.setdefault((label, name), []).append(w)
    rows = []
    for (label, name), values in cpu.items():
        rows.append({"install": label, "python": installs[label], "target": name,
                     "cpu_s_min": min(values), "cpu_s_median": statistics.median(values),
                     "wall_s_median": statistics.median(wall[(label, name)]), "cpu_s_all": values})
    print("| install | model | CPU s min | CPU s median | wall s median |")
    print("| --- | --- | --- | --- | --- |")
    for r in rows:
        print(f"| {r['install']} | {r['target']} | {r['cpu_s_min']:.2f} | {r['cpu_s_median']:.2f} "
              f"| {r['wall_s_median']:.2f} |")
    print(json.dumps({"python": platform.python_version(), "machine": platform.machine(),
                      "load_average": os.getloadavg(), "runs": args.runs, "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
