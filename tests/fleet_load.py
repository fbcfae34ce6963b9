"""An independent publisher for the fleet store's load tests and benchmark: N simulated
machines lubricating for D days, published through a real broker at-least-once (a share of
the events sent twice, as a box resends after an outage), with what was published written
down per machine and UTC day so that the store's numbers can be checked against it.

    python tests/fleet_load.py --port P --machines 500 --days 30 --truth truth.json

It is plain paho-mqtt and the standard library: nothing of guidelube's recorder or store.
The events are those of a box (`event/lube` with oil_ml, run_s, baseline_ml, mode, level),
one in ten machines an older box without `baseline_ml`; each machine also publishes its
retained state once a day and telemetry once an hour (once a day below 24 cycles a day). The oil is in 0.1 ml steps, so the
truth is exact in decimal.
"""

from __future__ import annotations

import argparse
import json
import random
import sys
import time
from collections.abc import Iterator
from datetime import UTC, datetime
from decimal import Decimal
from typing import Any

START = datetime(2026, 11, 1, tzinfo=UTC).timestamp()
DAY = 86400


def machines(n: int) -> list[tuple[str, str]]:
    """(site, machine): four sites, machine ids unique across the fleet."""
    return [(f"site{i % 4}", f"m{i:03d}") for i in range(n)]


def messages(n_machines: int, days: int, per_day: int, dup_every: int,
             seed: int) -> Iterator[tuple[str, bytes, bool, dict[str, Any] | None]]:
    """(topic, payload, retain, the lube event or None) in time order; a duplicate is the
    same payload again, a little later (the box resent it)."""
    rnd = random.Random(seed)
    fleet = machines(n_machines)
    step = DAY / per_day
    seqs = {m: 0 for _s, m in fleet}
    resend: list[tuple[str, bytes]] = []
    count = 0
    for day in range(days):
        for slot in range(per_day):
            for k, (site, m) in enumerate(fleet):
                t = START + day * DAY + slot * step + (k % 97) * 1.7 + 0.25
                seqs[m] += 1
                smart = rnd.random() < 0.8
                level = rnd.randint(1, 5) if smart else None
                oil = Decimal(rnd.randint(90, 540)) / 10 if smart else Decimal("54.0")
                run_s = Decimal(rnd.randint(1500, 3300)) / 10
                body: dict[str, Any] = {
                    "machine": m, "event_id": f"{m}-{seqs[m]}", "seq": seqs[m], "time": t,
                    "mode": "smart" if smart else "ordinary", "level": level,
                    "pri_s": float(oil) / 1.8, "oil_ml": float(oil), "on_s": float(oil) / 1.8,
                    "cycle_no": seqs[m], "speed_rpm": 800.0, "doc_mm": 1.0,
                    "feed_mm_rev": 0.2, "reasons": ["level from friction"],
                    "status": "completed",
                }
                if k % 10 != 9:  # one box in ten is older: no machine-time baseline
                    body["run_s"] = float(run_s)
                    body["baseline_ml"] = float(
                        (run_s * 30 / 330 * Decimal(108) / 60).quantize(Decimal("0.1")))
                topic = f"guidelube/v1/{site}/{m}/event/lube"
                payload = json.dumps(body).encode()
                yield topic, payload, False, body
                count += 1
                if dup_every and count % dup_every == 0:
                    resend.append((topic, payload))
                if slot % max(1, per_day // 24) == 0 and (per_day >= 24 or slot == 0):
                    tele = {"machine": m, "event_id": f"{m}-t{seqs[m]}", "seq": seqs[m],
                            "time": t + 1, "mode": body["mode"], "level": level,
                            "pri_s": body["pri_s"], "im_a": 1.25, "signals": {"iz_a": 1.3}}
                    yield f"guidelube/v1/{site}/{m}/telemetry", json.dumps(tele).encode(), \
                        False, None
            while len(resend) > 50:  # duplicates arrive later than the originals
                topic, payload = resend.pop(0)
                yield topic, payload, False, None
        for site, m in fleet:
            state = {"machine": m, "site": site, "online": True, "status": "online",
                     "time": START + (day + 1) * DAY - 10, "mode": "smart",
                     "oil_today_ml": 100.0 + day}
            yield f"guidelube/v1/{site}/{m}/state", json.dumps(state).encode(), True, None
    for topic, payload in resend:
        yield topic, payload, False, None


class Truth:
    """Per "machine day": cycles, oil_ml, baseline_ml (machine-time baselines only) and the
    count of cycles without one, exact decimals. Given each original event once (the
    generator yields a resent one without its body)."""

    def __init__(self) -> None:
        self.days: dict[str, dict[str, Any]] = {}

    def add(self, b: dict[str, Any]) -> None:
        day = datetime.fromtimestamp(b["time"], UTC).date().isoformat()
        r = self.days.setdefault(f"{b['machine']} {day}", {
            "cycles": 0, "oil_ml": Decimal(0), "baseline_ml": Decimal(0), "no_base": 0})
        r["cycles"] += 1
        r["oil_ml"] += Decimal(str(b["oil_ml"]))
        if "baseline_ml" in b:
            r["baseline_ml"] += Decimal(str(b["baseline_ml"]))
        else:
            r["no_base"] += 1

    def to_json(self) -> dict[str, Any]:
        return {k: {**v, "oil_ml": str(v["oil_ml"]), "baseline_ml": str(v["baseline_ml"])}
                for k, v in self.days.items()}


def publish(port: int, n_machines: int, days: int, per_day: int, dup_every: int,
            seed: int) -> dict[str, Any]:
    """Publish everything at QoS 1 and wait for every PUBACK; the truth and the counts."""
    import paho.mqtt.client as mqtt
    from paho.mqtt.enums import CallbackAPIVersion, MQTTProtocolVersion

    client = mqtt.Client(CallbackAPIVersion.VERSION2, client_id=f"load-{seed}-{time.time_ns()}",
                         protocol=MQTTProtocolVersion.MQTTv5)
    client.max_inflight_messages_set(500)
    client.max_queued_messages_set(0)
    client.connect("127.0.0.1", port)
    client.loop_start()
    truth = Truth()
    sent = lube = dups = 0
    t0 = time.monotonic()
    last = None
    for topic, payload, retain, body in messages(n_machines, days, per_day, dup_every, seed):
        last = client.publish(topic, payload, qos=1, retain=retain)
        sent += 1
        if body is not None:
            truth.add(body)
            lube += 1
        elif topic.endswith("/event/lube"):
            dups += 1
        if sent % 2000 == 0:  # keep paho's queue short
            last.wait_for_publish(60)
    if last is not None:
        last.wait_for_publish(120)
    elapsed = time.monotonic() - t0
    client.disconnect()
    client.loop_stop()
    return {"messages": sent, "events": lube, "duplicates": dups, "publish_s": elapsed,
            "truth": truth.to_json()}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--port", type=int, required=True)
    p.add_argument("--machines", type=int, default=500)
    p.add_argument("--days", type=int, default=30)
    p.add_argument("--per-day", type=int, default=288, help="lube events per machine per day")
    p.add_argument("--dup-every", type=int, default=20, help="resend one event in N (0: none)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--truth", required=True, help="write what was published here (JSON)")
    a = p.parse_args(argv)
    out = publish(a.port, a.machines, a.days, a.per_day, a.dup_every, a.seed)
    with open(a.truth, "w", encoding="utf-8") as f:
        json.dump(out, f)
    print(json.dumps({k: v for k, v in out.items() if k != "truth"}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
