"""Issue 21: the controller's memory under a flood of MQTT commands. `guidelube run` (a real
process, against the simulator over loopback, with a real Mosquitto) is sent 1000 messages
a second for 60 s of one kind; its RSS (VmRSS, /proc) is read before the flood, at its end
and 10 s after it. The promise: within 10 MiB of before, whatever arrives.

    .venv/bin/python benchmarks/flood_memory.py [SECONDS] [RATE]   # default 60 1000

Kinds: accepted `mode` commands (alternating ordinary/smart), refused 60 kB payloads, a
command name the box does not know, and `status`-like cheap commands (alarm-ack). Prints a
Markdown table (benchmarks/RESULTS-flood.md holds a run). Not run by the tests.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

import paho.mqtt.client as mqtt  # noqa: E402
from controller_support import sim_controller_data, toml_dumps  # noqa: E402
from guidelube.clock import RealClock  # noqa: E402
from guidelube.config import parse_config  # noqa: E402
from guidelube_tools.sim.server import SimServer  # noqa: E402
from mqtt_helpers import Broker  # noqa: E402
from paho.mqtt.enums import CallbackAPIVersion, MQTTProtocolVersion  # noqa: E402
from procstat import mem_kib  # noqa: E402

BASE = "guidelube/v1/test/lathe-1"
BIG = json.dumps({"mode": "x" * 60_000})


def kinds() -> dict[str, list[tuple[str, str]]]:
    return {
        "mode accepted": [(f"{BASE}/cmd/mode", json.dumps({"mode": "ordinary"})),
                          (f"{BASE}/cmd/mode", json.dumps({"mode": "smart"}))],
        "refused 60 kB": [(f"{BASE}/cmd/mode", BIG)],
        "unknown command": [(f"{BASE}/cmd/no-such-command", "{}")],
        "alarm-ack": [(f"{BASE}/cmd/alarm-ack", "{}")],
    }


def rss_mib(pid: int) -> float:
    return mem_kib(pid)["VmRSS"] / 1024.0


def flood(port: int, messages: list[tuple[str, str]], seconds: float, rate: float) -> int:
    c = mqtt.Client(CallbackAPIVersion.VERSION2, protocol=MQTTProtocolVersion.MQTTv5)
    c.connect("127.0.0.1", port)
    c.loop_start()
    sent = 0
    t0 = time.monotonic()
    try:
        while (now := time.monotonic()) - t0 < seconds:
            due = int((now - t0) * rate)
            while sent < due:
                topic, payload = messages[sent % len(messages)]
                c.publish(topic, payload, qos=0)
                sent += 1
            time.sleep(0.005)
    finally:
        c.loop_stop()
        c.disconnect()
    return sent


def one(kind: str, messages: list[tuple[str, str]], seconds: float, rate: float,
        d: Path) -> dict[str, float | str | int]:
    broker = Broker(d / "broker")
    broker.start()
    sim = SimServer(parse_config(sim_controller_data(d, 1)).io, clock=RealClock())
    sim.start()
    data = sim_controller_data(d, sim.port, controller={"poll_period_s": 1.0},
                               mqtt={"host": "127.0.0.1", "port": broker.port})
    cfg = d / "lathe.toml"
    cfg.write_text(toml_dumps(data))
    proc = subprocess.Popen([sys.executable, "-m", "guidelube.cli", "run", "--config",
                             str(cfg)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        time.sleep(10.0)  # started, connected, a few polls
        before = rss_mib(proc.pid)
        sent = flood(broker.port, messages, seconds, rate)
        at_end = rss_mib(proc.pid)
        time.sleep(10.0)
        after = rss_mib(proc.pid)
        alive = proc.poll() is None
    finally:
        proc.terminate()
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
        sim.stop()
        broker.stop()
    return {"kind": kind, "sent": sent, "before": before, "end": at_end, "after": after,
            "growth": max(at_end, after) - before, "alive": "yes" if alive else "NO"}


def main() -> None:
    seconds = float(sys.argv[1]) if len(sys.argv) > 1 else 60.0
    rate = float(sys.argv[2]) if len(sys.argv) > 2 else 1000.0
    rows = []
    for kind, messages in kinds().items():
        with tempfile.TemporaryDirectory() as tmp:
            rows.append(one(kind, messages, seconds, rate, Path(tmp)))
            print(f"# {rows[-1]}", file=sys.stderr, flush=True)
    load = os.getloadavg()
    print(f"Machine: {platform.machine()}, {os.cpu_count()} CPUs, Python "
          f"{platform.python_version()}, load {load[0]:.1f} {load[1]:.1f} {load[2]:.1f}; "
          f"{seconds:g} s at {rate:g} msgs/s (QoS 0), `guidelube run` with MQTT against "
          "the simulator")
    print()
    print("| kind | sent | RSS before MiB | at end | 10 s after | growth MiB | within 10 MiB "
          "| alive |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        ok = "yes" if float(r["growth"]) <= 10.0 else "NO"
        print(f"| {r['kind']} | {r['sent']} | {float(r['before']):.1f} | "
              f"{float(r['end']):.1f} | {float(r['after']):.1f} | {float(r['growth']):+.1f} | "
              f"{ok} | {r['alive']} |")


if __name__ == "__main__":
    main()
