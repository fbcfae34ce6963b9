"""What Sparkplug B costs the controller: resident memory (VmRSS, VmHWM) and CPU of a real
`guidelube run` connected to a Mosquitto of its own, without and with `[mqtt] sparkplug =
true`, in one run, each against the simulator on loopback (x20 clock, 0.5 s polls), with
a Sparkplug host subscribed so that the node really publishes.

    .venv/bin/python benchmarks/sparkplug_rss.py [--seconds 30] [--rounds 2]
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "tests"))
from mqtt_helpers import Broker  # noqa: E402
from process_box import ProcessBox  # noqa: E402
from procstat import cpu_s, mem_kib  # noqa: E402
from sparkplug_host import SparkplugHost  # noqa: E402


def measure(sparkplug: bool, seconds: float) -> dict[str, float]:
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        broker = Broker(tmp / "broker")
        broker.start()
        host = SparkplugHost(broker.port, "bench").start()
        box = ProcessBox(tmp, machine={"site": "bench", "machine_id": "m1"},
                         mqtt={"host": "127.0.0.1", "port": broker.port,
                               "sparkplug": sparkplug})
        try:
            proc = box.start()
            deadline = time.monotonic() + 60
            while "online" not in box.log() and "connected" not in box.log():
                if time.monotonic() > deadline:
                    break
                time.sleep(0.2)
            time.sleep(3.0)  # start-up done
            c0, t0 = cpu_s(proc.pid), time.monotonic()
            time.sleep(seconds)
            cpu = (cpu_s(proc.pid) - c0) / (time.monotonic() - t0) * 100
            mem = mem_kib(proc.pid)
            messages = len(host.seen)
        finally:
            host.stop()
            box.stop()
            broker.stop()
    return {"rss_mib": mem["VmRSS"] / 1024, "hwm_mib": mem["VmHWM"] / 1024, "cpu_pct": cpu,
            "sparkplug_messages": messages}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--rounds", type=int, default=2)
    args = ap.parse_args()
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, load "
          f"{os.getloadavg()[0]:.1f}, Python {platform.python_version()}")
    print("| round | configuration | VmRSS MiB | VmHWM MiB | CPU % of a core | Sparkplug messages |")
    print("| --- | --- | --- | --- | --- | --- |")
    for r in range(args.rounds):
        for sp in (False, True):  # interleaved: both see the same machine
            m = measure(sp, args.seconds)
            print(f"| {r + 1} | {'JSON + Sparkplug B' if sp else 'JSON only'} | "
                  f"{m['rss_mib']:.1f} | {m['hwm_mib']:.1f} | {m['cpu_pct']:.1f} | "
                  f"{m['sparkplug_messages']} |", flush=True)


if __name__ == "__main__":
    main()
