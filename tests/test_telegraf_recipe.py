"""deploy/telegraf/guidelube.conf as Telegraf would read it: it loads (TOML, no secret store
it does not define, every ${VAR} documented), and its rules, applied to the payloads a real
box sent through a real Mosquitto (state, telemetry, the lube and alarm events, the Last Will
of a killed box), give the metrics the docs promise: measurements per topic with site and
machine tags, every lube event's oil_ml, telemetry at the box's sample time, and the state
stamped when it arrives, with the box's own time as last_seen.

Telegraf itself is not packaged for Debian 12; the interpreter below implements the parts
of `inputs.mqtt_consumer` (topics, topic_parsing, name_prefix), the `json` data format
(nested objects and arrays flattened with "_", numbers as floats, strings and booleans only
when json_string_fields names them, json_time_key as the metric time) and
`processors.rename` that the recipe uses, as Telegraf's documentation describes them."""

from __future__ import annotations

import fnmatch
import json
import re
import tomllib
from pathlib import Path
from typing import Any

import pytest
from mqtt_helpers import Broker, Subscriber
from test_mqtt_controller import BASE, Rig

RECIPE = Path(__file__).resolve().parents[1] / "deploy" / "telegraf" / "guidelube.conf"


def _topic_matches(pattern: str, topic: str) -> bool:
    p, t = pattern.split("/"), topic.split("/")
    for i, part in enumerate(p):
        if part == "#":
            return True
        if i >= len(t) or (part != "+" and part != t[i]):
            return False
    return len(p) == len(t)


def _flatten(obj: Any, prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    items = obj.items() if isinstance(obj, dict) else enumerate(obj)
    for k, v in items:
        key = f"{prefix}_{k}" if prefix else str(k)
        if isinstance(v, (dict, list)):
            out.update(_flatten(v, key))
        else:
            out[key] = v
    return out


def _metrics(recipe: dict[str, Any], topic: str, payload: bytes) -> list[dict[str, Any]]:
    out = []
    for consumer in recipe["inputs"]["mqtt_consumer"]:
        if not any(_topic_matches(t, topic) for t in consumer["topics"]):
            continue
        assert consumer["data_format"] == "json"
        rule = next(r for r in consumer.get("topic_parsing", [])
                    if _topic_matches(r["topic"], topic))
        parts = topic.split("/")
        name = next(parts[i] for i, w in enumerate(rule["measurement"].split("/"))
                    if w == "measurement")
        tags = {w: parts[i] for i, w in enumerate(rule["tags"].split("/")) if w != "_"}
        doc = json.loads(payload)
        metric_time = None
        if "json_time_key" in consumer:
            assert consumer["json_time_format"] == "unix"
            metric_time = float(doc.pop(consumer["json_time_key"]))
        fields: dict[str, Any] = {}
        strings = consumer.get("json_string_fields", [])
        for key, value in _flatten(doc).items():
            if isinstance(value, bool) or isinstance(value, str):
                if any(fnmatch.fnmatchcase(key, g) for g in strings):
                    fields[key] = str(value).lower() if isinstance(value, bool) else value
            elif isinstance(value, (int, float)):
                fields[key] = float(value)
        metric = {"name": consumer.get("name_prefix", "") + name, "tags": tags,
                  "fields": fields, "time": metric_time}
        for proc in recipe.get("processors", {}).get("rename", []):
            if metric["name"] in proc.get("namepass", [metric["name"]]):
                for r in proc["replace"]:
                    if r.get("field") in fields:
                        fields[r["dest"]] = fields.pop(r["field"])
        out.append(metric)
    return out


def test_the_recipe_loads_without_an_undefined_secret_store() -> None:
    text = RECIPE.read_text()
    recipe = tomllib.loads(text)
    assert "@{" not in text or "secretstores" in recipe  # a secret store it uses is defined
    for var in set(re.findall(r"\$\{(\w+)\}", text)):
        assert f"Environment={var}=" in text, f"${{{var}}} is not documented in the recipe"
    consumers = recipe["inputs"]["mqtt_consumer"]
    topics = [t for c in consumers for t in c["topics"]]
    assert "guidelube/v1/+/+/event/+" in topics  # oil per cycle
    # every consumer's topics are parsed by one of its own rules (a 6-level topic is not
    # missed by a 5-level rule)
    for c in consumers:
        for t in c["topics"]:
            concrete = t.replace("+", "x")
            assert any(_topic_matches(r["topic"], concrete) for r in c["topic_parsing"]), t
        assert len({c["client_id"] for c in consumers}) == len(consumers)


@pytest.fixture(scope="module")
def captured(tmp_path_factory: pytest.TempPathFactory) -> list[Any]:
    tmp = tmp_path_factory.mktemp("telegraf")
    broker = Broker(tmp / "broker")
    broker.start()
    sub = Subscriber(broker.port, [f"{BASE}/#"]).start()
    r = Rig(tmp / "box", broker)
    try:
        r.step_until(lambda: bool(sub.on("/state")))
        r.run_for(900)
        r.store.raise_alarm("low_level", "low oil level", r.clock.time())
        n = len(r.store.cycles(limit=1000))
        sub.wait_for(lambda ms: len([m for m in ms if m.topic.endswith("event/lube")]) >= n - 1
                     and any(m.topic.endswith("event/alarm") and m.json()["code"] == "low_level"
                             for m in ms)
                     and any(m.topic.endswith("/telemetry") for m in ms))
    finally:
        r.close()
        sub.wait_for(lambda ms: any(m.topic.endswith("/state") and not m.json()["online"]
                                    for m in ms))
        sub.stop()
        broker.stop()
    return list(sub.messages)


def test_captured_payloads_become_the_documented_metrics(captured: list[Any]) -> None:
    recipe = tomllib.loads(RECIPE.read_text())
    by_name: dict[str, list[dict[str, Any]]] = {}
    for m in captured:
        if "/reply/" in m.topic:
            continue
        metrics = _metrics(recipe, m.topic, m.payload)
        assert len(metrics) == 1, (m.topic, metrics)  # every box topic parsed, once
        for metric in metrics:
            assert metric["tags"] == {"site": "test", "machine": "lathe-1"}
            by_name.setdefault(metric["name"], []).append(metric)
    lube = by_name["guidelube_event_lube"]
    published = [m.json() for m in captured if m.topic.endswith("event/lube")]
    assert len(lube) == len(published) >= 3
    total = sum(e["oil_ml"] for e in published)
    assert sum(x["fields"]["oil_ml"] for x in lube) == pytest.approx(total, rel=1e-12)
    assert all(x["time"] == pytest.approx(e["time"]) for x, e in zip(lube, published, strict=True))
    assert all(x["fields"]["mode"] in ("smart", "ordinary", "shadow") for x in lube)
    alarm = next(a for a in by_name["guidelube_event_alarm"]
                 if a["fields"]["code"] == "low_level")
    assert alarm["fields"]["code"] == "low_level" and alarm["fields"]["state"] == "raised"
    telemetry = by_name["guidelube_telemetry"]
    assert all(x["time"] is not None and "signals_z_current" in x["fields"] or
               "signals_z_current" not in x["fields"] for x in telemetry)
    states = by_name["guidelube_state"]
    assert all(x["time"] is None for x in states)  # stamped on arrival
    assert all("last_seen" in x["fields"] and "time" not in x["fields"] for x in states)
    offline = [x for x in states if x["fields"].get("online") == "false"]
    assert offline and offline[-1]["fields"]["status"] == "offline"
    assert "oil_today_ml" in states[0]["fields"] or any(
        "oil_today_ml" in x["fields"] for x in states)
