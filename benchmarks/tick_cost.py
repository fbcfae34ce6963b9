"""CPU per controller tick, in process: the real Controller on a simulated clock with the
tests' scripted machine (no Modbus, no MQTT), smart mode with a job, N ticks of 1 s.

    .venv/bin/python benchmarks/tick_cost.py [--ticks 20000] [--repeat 5]

Prints the CPU time (process_time) per tick of each repeat and their median, in µs: the
controller's own work per poll (judging signals, supervisors, the decision at each cycle's
start, records), without the bus."""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "tests"))
from controller_support import LEVELS, ScriptedMachine, base_config  # noqa: E402
from guidelube.clock import SimulatedClock  # noqa: E402
from guidelube.controller.loop import Controller  # noqa: E402
from guidelube.controller.models import ModelSet  # noqa: E402
from guidelube.state import StateStore  # noqa: E402


def one(ticks: int) -> float:
    with tempfile.TemporaryDirectory() as d:
        cfg = base_config(Path(d))
        clock = SimulatedClock(1_800_000_000.0)
        io = ScriptedMachine(clock)
        store = StateStore(cfg.state.db_path, machine="m1")
        ctl = Controller(cfg, io, clock, store, ModelSet.load(cfg.models), mode="smart")
        ctl.start()
        s, dd, f = LEVELS[2]
        ctl.handle_command("job", {"speed_rpm": s, "doc_mm": dd, "feed_mm_rev": f})
        for _ in range(200):  # warm up: the first cycle, imports, caches
            ctl.step()
            clock.advance(1.0)
        c0 = time.process_time()
        for _ in range(ticks):
            ctl.step()
            clock.advance(1.0)
        spent = time.process_time() - c0
        ctl.close()
        return spent / ticks * 1e6


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--ticks", type=int, default=20_000)
    ap.add_argument("--repeat", type=int, default=5)
    a = ap.parse_args()
    runs = [one(a.ticks) for _ in range(a.repeat)]
    print(json.dumps({"ticks": a.ticks, "us_per_tick": [round(r, 1) for r in runs],
                      "median_us": round(statistics.median(runs), 1)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
