"""The MQTT link against a real Mosquitto, checked by an independent subscriber: state birth
and Last Will, payloads as their schemas say, MQTT 3.1.1, a long outage drained in order,
and kill -9 of a publishing box many times without losing an event."""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import jsonschema
import pytest
from guidelube.clock import SimulatedClock
from guidelube.config.mqtt import MqttConfig
from guidelube.mqtt.link import Backoff, MqttLink
from guidelube.state.outbox import Outbox
from mqtt_helpers import Broker, Subscriber

ROOT = Path(__file__).resolve().parents[1]
SCHEMAS = ROOT / "schemas" / "mqtt"
HELPERS = Path(__file__).resolve().parent / "mqtt_helpers.py"


def schema(name: str) -> dict[str, Any]:
    return json.loads((SCHEMAS / f"{name}.schema.json").read_text())


def lube(t: float, level: int = 2) -> dict[str, Any]:
    return {
        "time": t,
        "mode": "smart",
        "level": level,
        "pri_s": 15.0,
        "oil_ml": 27.0,
        "base_pri_s": 15.0,
        "ratio": 0.98,
        "speed_rpm": 625.0,
        "doc_mm": 1.0,
        "feed_mm_rev": 0.3,
        "im_a": 2.58,
        "dry_current_a": 2.62,
        "dry_friction_n": 521.3,
        "models": {"friction_z": "faithful", "current_z": "faithful"},
    }


@pytest.fixture()
def broker(tmp_path: Path) -> Iterator[Broker]:
    b = Broker(tmp_path / "broker")
    b.start()
    yield b
    b.stop()


@pytest.fixture(autouse=True)
def no_leaked_threads() -> Iterator[None]:
    before = {t.ident for t in threading.enumerate()}
    yield
    for link in LINKS:
        link.close()
    LINKS.clear()
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline:
        left = [
            t
            for t in threading.enumerate()
            if t.ident not in before and t.name.startswith("guidelube-mqtt")
        ]
        if not left:
            return
        time.sleep(0.05)
    raise AssertionError(f"link threads leaked: {left}")


LINKS: list[MqttLink] = []


def new_link(*args: Any, **kw: Any) -> MqttLink:
    """A link that the autouse fixture closes even when the test fails."""
    link = MqttLink(*args, **kw)
    LINKS.append(link)
    return link


def cfg(port: int, **kw: Any) -> MqttConfig:
    return MqttConfig(host="127.0.0.1", port=port, reconnect_min_s=0.05, reconnect_max_s=0.2, **kw)


def test_state_telemetry_and_lube_events_arrive_as_their_schemas_say(
    broker: Broker, tmp_path: Path
) -> None:
    sub = Subscriber(broker.port, ["guidelube/#"]).start()
    link = new_link(cfg(broker.port), site="s1", machine="m1", outbox_path=tmp_path / "o.db")
    link.publish_state({"mode": "smart", "models": {"friction_z": {"version": 3}}})
    link.start()
    link.publish_telemetry({"time": 100.0, "z_current_a": 2.4, "temp_tc_c": None})
    link.outbox.enqueue("lube", lube(101.0), machine="m1")
    link.wake()
    sub.wait_for(lambda ms: any(m.topic.endswith("event/lube") for m in ms))
    sub.wait_for(lambda ms: any(m.topic.endswith("/telemetry") for m in ms))
    link.close()
    sub.wait_for(
        lambda ms: any(
            m.json().get("status") == "offline" for m in ms if m.topic.endswith("/state")
        )
    )
    sub.stop()

    states = [m.json() for m in sub.on("guidelube/v1/s1/m1/state")]
    assert states[0]["status"] == "online" and states[0]["online"] is True
    assert states[0]["models"] == {"friction_z": {"version": 3}}
    assert states[-1]["status"] == "offline" and states[-1]["reason"] == "shutdown"
    for s in states:
        jsonschema.validate(s, schema("state"))
    (event,) = [m.json() for m in sub.on("event/lube")]
    jsonschema.validate(event, schema("event-lube"))
    for key in ("event_id", "seq", "time", "mode", "level", "pri_s", "oil_ml"):
        assert key in event
    assert event["machine"] == "m1" and event["seq"] == 1
    (tele,) = [m.json() for m in sub.on("/telemetry")]
    jsonschema.validate(tele, schema("telemetry"))
    assert tele["signals"] == {"z_current_a": 2.4, "temp_tc_c": None}
    # the outbox is empty: every row was deleted on its PUBACK
    box = Outbox(tmp_path / "o.db")
    assert box.count() == 0
    box.close()


def test_mqtt_311_option_publishes_and_retains_state(broker: Broker, tmp_path: Path) -> None:
    sub = Subscriber(broker.port, ["guidelube/#"]).start()
    link = new_link(
        cfg(broker.port, protocol="3.1.1"), site="s1", machine="m2", outbox_path=tmp_path / "o.db"
    )
    link.start()
    link.outbox.enqueue(
        "alarm", {"time": 5.0, "code": "low_level", "state": "raised"}, machine="m2"
    )
    link.wake()
    sub.wait_for(lambda ms: any(m.topic.endswith("event/alarm") for m in ms))
    link.close()
    sub.stop()
    (alarm,) = [m.json() for m in sub.on("event/alarm")]
    jsonschema.validate(alarm, schema("event-alarm"))
    # a late subscriber gets the retained state
    late = Subscriber(broker.port, ["guidelube/v1/s1/m2/state"]).start()
    late.wait_for(lambda ms: len(ms) >= 1)
    late.stop()
    assert late.messages[0].retain and late.messages[0].json()["status"] == "offline"


def test_last_will_says_offline_when_the_box_is_killed(broker: Broker, tmp_path: Path) -> None:
    sub = Subscriber(broker.port, ["guidelube/v1/s1/mk/state"]).start()
    args = [
        sys.executable,
        str(HELPERS),
        "box",
        str(broker.port),
        str(tmp_path / "o.db"),
        "mk",
        "1",
        "0",
    ]
    with subprocess.Popen(args, stdout=subprocess.PIPE) as proc:
        assert proc.stdout is not None
        assert proc.stdout.readline().strip() == b"1"
        sub.wait_for(lambda ms: any(m.json()["status"] == "online" for m in ms))
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    sub.wait_for(lambda ms: any(m.json()["status"] == "offline" for m in ms), timeout_s=30)
    sub.stop()
    last = sub.messages[-1].json()
    assert last["reason"] == "lost" and last["online"] is False
    jsonschema.validate(last, schema("state"))
    # the Last Will says it is JSON too (MQTT 5 will properties)
    assert sub.messages[-1].properties.ContentType == "application/json"
    assert sub.messages[-1].properties.PayloadFormatIndicator == 1


def test_long_outage_hours_of_cycles_drain_in_order_without_gaps(tmp_path: Path) -> None:
    broker = Broker(tmp_path / "broker", persist=True)
    broker.start()
    clock = SimulatedClock(1_800_000_000.0)
    sub = Subscriber(
        broker.port, ["guidelube/v1/s1/m3/event/#"], client_id="outage-sub", persistent=True
    ).start()
    link = new_link(
        cfg(broker.port, inflight_window=10),
        site="s1",
        machine="m3",
        outbox_path=tmp_path / "o.db",
        clock=clock,
    )
    link.start()
    link.outbox.enqueue("lube", lube(clock.time()), machine="m3")
    link.wake()
    sub.wait_for(lambda ms: len(ms) == 1)
    broker.stop()
    # eight hours of ordinary cycles (30 s on, 300 s off) and 10 s telemetry while down
    cycles = 0
    end = clock.time() + 8 * 3600
    while clock.time() < end:
        for _ in range(33):
            clock.advance(10.0)
            link.publish_telemetry({"z_current_a": 2.0})
        link.outbox.enqueue("lube", lube(clock.time()), machine="m3")
        cycles += 1
        if cycles % 20 == 0:
            link.outbox.enqueue(
                "alarm", {"time": clock.time(), "code": "c", "state": "raised"}, machine="m3"
            )
    expected = 1 + cycles + cycles // 20
    assert link.outbox.count("lube") == cycles
    broker.start()
    sub.wait_for(lambda ms: len({m.json()["seq"] for m in ms}) >= expected, timeout_s=60)
    link.close()
    sub.stop()
    broker.stop()
    seqs = [m.json()["seq"] for m in sub.messages]
    # in order, no gaps; a message resent after the outage appears only with its own id
    assert sorted(set(seqs)) == list(range(1, expected + 1))
    firsts = list(dict.fromkeys(seqs))
    assert firsts == sorted(firsts)
    ids: dict[int, str] = {}
    for m in sub.messages:
        body = m.json()
        assert ids.setdefault(body["seq"], body["event_id"]) == body["event_id"]


# 50 boxes killed in the default run, 500 in the opt-in soak (GUIDELUBE_LONG=1)
BOX_KILLS = 500 if os.environ.get("GUIDELUBE_LONG") == "1" else 50


def test_kill_minus_9_during_publishing_50_times_loses_no_event(
    broker: Broker, tmp_path: Path
) -> None:
    """Harness: the real outbox + link in a child process (tests/mqtt_helpers.py box), 50
    of them, each killed -9 while publishing; forked from one server that imported the
    code once (box-forker), so the 50 processes cost forks, not 50 interpreter starts."""
    sub = Subscriber(broker.port, ["guidelube/v1/s1/mkill/event/lube"]).start()
    db = tmp_path / "o.db"
    durable: set[int] = set()
    rng = random.Random(7)
    args = [sys.executable, str(HELPERS), "box-forker", str(broker.port), str(db), "mkill",
            "400", "0.002"]
    with subprocess.Popen(args, stdin=subprocess.PIPE, stdout=subprocess.PIPE) as server:
        assert server.stdin is not None and server.stdout is not None

        def ask(line: str) -> int:
            assert server.stdin is not None and server.stdout is not None
            server.stdin.write(line.encode() + b"\n")
            server.stdin.flush()
            return int(server.stdout.readline())

        for k in range(BOX_KILLS):
            fifo = tmp_path / f"box{k}.out"
            os.mkfifo(fifo)
            pid = ask(f"fork {fifo}")
            with fifo.open("rb") as out:
                # kill it after a random number of committed events, while it is publishing
                for _ in range(rng.randint(1, 12)):
                    line = out.readline().strip()
                    if line.isdigit():
                        durable.add(int(line))
                os.kill(pid, signal.SIGKILL)
                assert ask(f"reap {pid}") == signal.SIGKILL
                for line in out.read().split():
                    if line.isdigit():
                        durable.add(int(line))
        server.stdin.close()
        assert server.wait(10) == 0
    # a last run drains whatever the killed ones left in the outbox
    link = new_link(cfg(broker.port), site="s1", machine="mkill", outbox_path=db)
    link.start()
    sub.wait_for(lambda ms: durable <= {m.json()["seq"] for m in ms}, timeout_s=60)
    deadline = time.monotonic() + 20
    while link.outbox.count() and time.monotonic() < deadline:
        time.sleep(0.05)
    link.close()
    sub.stop()
    got: dict[int, list[dict[str, Any]]] = {}
    for m in sub.messages:
        body = m.json()
        got.setdefault(body["seq"], []).append(body)
    assert len(durable) >= BOX_KILLS
    assert durable <= set(got)  # no committed event lost
    assert sorted(got) == list(range(1, max(got) + 1))  # and no gap in what arrived
    for copies in got.values():
        assert len({json.dumps(c, sort_keys=True) for c in copies}) == 1  # duplicates identical


def test_backoff_grows_exponentially_with_jitter_between_1_and_120_s() -> None:
    b = Backoff(1.0, 120.0, random.Random(1))
    delays = [b.next_delay() for _ in range(12)]
    assert all(1.0 <= d <= 120.0 for d in delays)
    assert delays[0] <= 1.0 and 2.0 <= delays[3] * 2 <= 16.0
    assert min(delays[8:]) >= 60.0  # capped at 120, jittered down to no less than half
    assert len(set(delays)) == len(delays)  # jittered, not a fixed schedule
    b.reset()
    assert b.next_delay() == 1.0


def test_closing_while_waiting_for_connack_is_not_logged_as_a_refusal(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    import logging
    import socket

    # a "broker" that takes the TCP connection and never answers: the link waits for CONNACK
    silent = socket.socket()
    silent.bind(("127.0.0.1", 0))
    silent.listen(4)
    caplog.set_level(logging.WARNING, logger="guidelube.mqtt")
    accepted: list[socket.socket] = []
    try:
        link = new_link(cfg(silent.getsockname()[1]), site="s1", machine="m1",
                        outbox_path=tmp_path / "o.db")
        link.start()
        silent.settimeout(5)
        accepted.append(silent.accept()[0])  # the link is now waiting for CONNACK
        link.close()
    finally:
        for s in accepted:
            s.close()
        silent.close()
    assert not [r.getMessage() for r in caplog.records if "refused" in r.getMessage()]
