"""The opt-in soak tier (GUIDELUBE_LONG=1): the kill -9 loops of the default run, longer.
`./scripts/test` kills the controller (`guidelube run`, with and without MQTT) 50 times and
the MQTT box harness 50 times; here 250 and 500 times, with no per-test timeout, and the
same assertions (no event or cycle lost or doubled, counters never go backwards, the relay
OFF at every start). The randomised 24 h shift with faults of every kind runs ten seeds
instead of one (its per-poll invariants: tests/scenario_support.py). Prints each test's
outcome and wall time, and the run's CPU time.

    .venv/bin/python benchmarks/soak_long.py [-- extra pytest arguments]
"""

from __future__ import annotations

import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
SOAKS = [
    "tests/test_controller_kill.py",
    "tests/test_mqtt_run_process.py",
    "tests/test_mqtt_link.py::test_kill_minus_9_during_publishing_50_times_loses_no_event",
    "tests/test_scenarios.py",
]


def main(argv: list[str]) -> int:
    extra = argv[1:] if argv[:1] == ["--"] else argv
    env = dict(os.environ, GUIDELUBE_LONG="1")
    start = time.monotonic()
    proc = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-p", "no:xdist",
         "--timeout", "0", "--durations", "0", "-k", "kill or random_faults", *SOAKS, *extra],
        cwd=REPO, env=env, capture_output=True, text=True)
    wall = time.monotonic() - start
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    print(f"soak_long on {platform.node()} ({os.cpu_count()} CPUs, load {os.getloadavg()[0]:.1f}"
          f" at the end): {wall:.0f} s wall, {usage.ru_utime + usage.ru_stime:.0f} CPU s")
    for line in proc.stdout.splitlines():
        if " call " in line or line.startswith(("FAILED", "ERROR")) or "passed" in line:
            print(line)
    if proc.returncode != 0:
        print(proc.stdout[-4000:], proc.stderr[-2000:], sep="\n")
    return proc.returncode


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
