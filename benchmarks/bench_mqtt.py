"""MQTT part: how fast the outbox takes events and the link drains them through a real
Mosquitto, against a plain paho-mqtt QoS 1 publisher (no outbox) in the same run.

    .venv/bin/python benchmarks/bench_mqtt.py [N]

Prints a Markdown table (benchmarks/RESULTS-mqtt.md holds a run). Not run by the tests.
"""

from __future__ import annotations

import json
import platform
import sqlite3
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

import paho.mqtt.client as mqtt  # noqa: E402
from guidelube.config.mqtt import MqttConfig  # noqa: E402
from guidelube.mqtt.link import MqttLink  # noqa: E402
from guidelube.state.outbox import create_schema, enqueue  # noqa: E402
from mqtt_helpers import Broker, Subscriber  # noqa: E402
from paho.mqtt.enums import CallbackAPIVersion, MQTTProtocolVersion  # noqa: E402

EVENT = {
    "mode": "smart",
    "level": 3,
    "pri_s": 20.0,
    "oil_ml": 36.0,
    "base_pri_s": 20.0,
    "ratio": 0.98,
    "speed_rpm": 500.0,
    "doc_mm": 1.0,
    "feed_mm_rev": 0.25,
}


def bench_enqueue(d: Path, n: int, synchronous: str) -> float:
    conn = sqlite3.connect(d / f"enq-{synchronous}.db", isolation_level=None)
    conn.execute("PRAGMA journal_mode=WAL")
    conn.execute(f"PRAGMA synchronous={synchronous}")
    create_schema(conn)
    t0 = time.perf_counter()
    for i in range(n):
        conn.execute("BEGIN IMMEDIATE")
        enqueue(conn, "lube", dict(EVENT, time=1.8e9 + i), machine="m1")
        conn.execute("COMMIT")
    dt = time.perf_counter() - t0
    conn.close()
    return n / dt


def bench_link_drain(d: Path, broker: Broker, n: int, window: int) -> float:
    db = d / f"drain-{window}.db"
    conn = sqlite3.connect(db, isolation_level=None)
    conn.execute("PRAGMA journal_mode=WAL")
    create_schema(conn)
    conn.execute("BEGIN")
    for i in range(n):
        enqueue(conn, "lube", dict(EVENT, time=1.8e9 + i), machine=f"d{window}")
    conn.execute("COMMIT")
    conn.close()
    sub = Subscriber(broker.port, [f"guidelube/v1/s/d{window}/event/lube"]).start()
    cfg = MqttConfig(host="127.0.0.1", port=broker.port, inflight_window=window)
    link = MqttLink(cfg, site="s", machine=f"d{window}", outbox_path=db)
    t0 = time.perf_counter()
    link.start()
    sub.wait_for(lambda ms: len(ms) >= n, timeout_s=600)
    while link.outbox.count():
        time.sleep(0.005)
    dt = time.perf_counter() - t0
    link.close()
    sub.stop()
    return n / dt


def bench_plain_paho(broker: Broker, n: int, window: int) -> float:
    sub = Subscriber(broker.port, ["bench/plain"]).start()
    c = mqtt.Client(CallbackAPIVersion.VERSION2, protocol=MQTTProtocolVersion.MQTTv5)
    c.max_inflight_messages_set(window)
    c.max_queued_messages_set(0)
    acked = threading.Semaphore(0)
    c.on_publish = lambda *a: acked.release()
    c.connect("127.0.0.1", broker.port)
    c.loop_start()
    payload = json.dumps(dict(EVENT, time=1.8e9, machine="p", seq=1, event_id="x" * 32))
    t0 = time.perf_counter()
    for _ in range(n):
        c.publish("bench/plain", payload, qos=1)
    for _ in range(n):
        acked.acquire()
    sub.wait_for(lambda ms: len(ms) >= n, timeout_s=600)
    dt = time.perf_counter() - t0
    c.disconnect()
    c.loop_stop()
    sub.stop()
    return n / dt


def main() -> None:
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 5000
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        broker = Broker(d / "broker")
        broker.start()
        try:
            rows = []
            rows.append(
                ("outbox enqueue+commit, synchronous=FULL", bench_enqueue(d, n // 5, "FULL"), None)
            )
            rows.append(
                ("outbox enqueue+commit, synchronous=NORMAL", bench_enqueue(d, n, "NORMAL"), None)
            )
            plain = {w: bench_plain_paho(broker, n, w) for w in (1, 20)}
            for w in (1, 20):
                rows.append((f"plain paho QoS 1 publisher, in-flight {w} (peer)", plain[w], None))
                rate = bench_link_drain(d, broker, n, w)
                rows.append((f"MqttLink outbox drain, in-flight {w}", rate, rate / plain[w]))
        finally:
            broker.stop()
    lscpu = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
    model = next(
        (ln.split(":", 1)[1].strip() for ln in lscpu.splitlines() if ln.startswith("Model name")),
        "?",
    )
    cpus = next(
        (ln.split(":", 1)[1].strip() for ln in lscpu.splitlines() if ln.startswith("CPU(s)")), "?"
    )
    mosq = subprocess.run(
        ["/usr/sbin/mosquitto", "-h"], capture_output=True, text=True
    ).stdout.splitlines()[0]
    print(
        f"Machine: {model}, {cpus} CPUs; Python {platform.python_version()}; {mosq}; "
        f"paho-mqtt {mqtt.__version__ if hasattr(mqtt, '__version__') else '2.x'}; N = {n} events of "
        f"{len(json.dumps(EVENT)) + 80} bytes\n"
    )
    print("| what | events/s | ratio to the plain paho peer |")
    print("|---|---:|---:|")
    for name, rate, ratio in rows:
        print(f"| {name} | {rate:,.0f} | {'' if ratio is None else f'{ratio:.2f}'} |")


if __name__ == "__main__":
    main()
