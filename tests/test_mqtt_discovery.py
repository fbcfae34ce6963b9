"""Home Assistant MQTT discovery, through a real Mosquitto, checked by an independent
subscriber against what Home Assistant documents: topic form, the keys of the MQTT sensor
and binary sensor (integrations sensor.mqtt / binary_sensor.mqtt), device and availability
keys, device classes with their units and state classes (sensor/const.py), and every
value_template rendered with Jinja2 (Home Assistant's template engine) against the payloads
the box really sent. Also: MQTT 5 content type and payload format indicator on every
message, and the expiry of replayed telemetry."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import pytest
from controller_support import SIM_SIGNALS
from guidelube.clock import SimulatedClock
from guidelube.config import parse_config
from guidelube.mqtt.discovery import announcements_for
from guidelube.mqtt.link import MqttLink
from mqtt_helpers import Broker, Subscriber

jinja2 = pytest.importorskip("jinja2")

# -- what Home Assistant documents (written down here, independently of the box's code) --
COMMON_KEYS = {
    "availability", "availability_mode", "availability_template", "availability_topic",
    "device", "device_class", "enabled_by_default", "encoding", "entity_category",
    "expire_after", "force_update", "icon", "json_attributes_template",
    "json_attributes_topic", "name", "object_id", "payload_available",
    "origin", "payload_not_available", "qos", "state_topic", "unique_id", "value_template",
}
DOCUMENTED_KEYS = {
    "sensor": COMMON_KEYS | {"last_reset_value_template", "state_class",
                             "unit_of_measurement", "suggested_display_precision"},
    "binary_sensor": COMMON_KEYS | {"off_delay", "payload_off", "payload_on"},
}
DEVICE_KEYS = {"configuration_url", "connections", "hw_version", "identifiers",
               "manufacturer", "model", "name", "suggested_area", "sw_version", "via_device"}
AVAILABILITY_KEYS = {"payload_available", "payload_not_available", "topic", "value_template"}
# sensor device classes used here: the units and state classes Home Assistant accepts
SENSOR_CLASSES = {
    "current": ({"A", "mA"}, {"measurement"}),
    "temperature": ({"°C", "°F", "K"}, {"measurement"}),
    "duration": ({"d", "h", "min", "s", "ms"}, {"measurement", "total", "total_increasing"}),
    "volume": ({"L", "mL", "gal", "fl. oz.", "m³", "ft³", "CCF"},
               {"total", "total_increasing"}),
    "volume_storage": ({"L", "mL", "gal", "fl. oz.", "m³", "ft³", "CCF"}, {"measurement"}),
}
STATE_CLASSES = {"measurement", "total", "total_increasing"}
BINARY_CLASSES = {"problem", "running", "power", "safety", "moving", "battery"}
TOPIC = re.compile(r"^homeassistant/(sensor|binary_sensor)/[a-zA-Z0-9_-]+/[a-zA-Z0-9_-]+/config$")


def _config(port: int, **mqtt: Any) -> Any:
    return parse_config({
        "machine": {"site": "plant-1", "machine_id": "lathe-7"},
        "mqtt": {"host": "127.0.0.1", "port": port, "homeassistant_discovery": True,
                 "reconnect_min_s": 0.05, "reconnect_max_s": 0.2, **mqtt},
        "controller": {"telemetry_period_s": 10.0, "signals": dict(SIM_SIGNALS)},
    }, "box.toml")


def _render(template: str, payload: bytes) -> str:
    env = jinja2.Environment()
    return env.from_string(template).render(value_json=json.loads(payload), value=payload)


def test_discovery_is_off_unless_asked_for() -> None:
    cfg = parse_config({"mqtt": {"host": "x"}}, "box.toml")
    assert cfg.mqtt is not None and not cfg.mqtt.homeassistant_discovery
    assert announcements_for(cfg) == []


def test_discovery_messages_are_what_home_assistant_documents(tmp_path: Path) -> None:
    broker = Broker(tmp_path / "broker")
    broker.start()
    sub = Subscriber(broker.port, ["homeassistant/#", "guidelube/v1/#"]).start()
    cfg = _config(broker.port)
    clock = SimulatedClock(1_760_000_000.0)
    link = MqttLink(cfg.mqtt, site="plant-1", machine="lathe-7",
                    outbox_path=tmp_path / "o.db", clock=clock,
                    announcements=announcements_for(cfg))
    link.start()
    try:
        link.publish_state({"mode": "smart", "effective_mode": "smart", "alarms": ["low_level"],
                            "oil_today_ml": 136.8, "reservoir_ml": 3120.5, "refill_days": 12.4,
                            "models": {}, "shadow": {
                                "cycles": 6, "pumped_ml": 108.0, "smart_ml": 64.8,
                                "saving_pct": 40.0, "undecided": 1,
                                "undecided_reasons": {"untrusted_input": 1}, "periods": {}}})
        signals = {name: 1.5 for name in ("z_current", "x_current", "spindle_current")}
        signals.update({n: 31.2 for n in ("temp_ta", "temp_tb", "temp_tc", "temp_td",
                                          "ambient_temp")})
        link.publish_telemetry({"signals": signals, "mode": "smart", "effective_mode": "smart",
                                "phase": "pausing", "pump_on": False, "cutting": True,
                                "im_a": 2.45, "f_dry_n": 533.2, "i_dry_a": 2.3, "level": 3,
                                "pri_s": 21.0, "conditions": None})
        n = len(announcements_for(cfg))
        sub.wait_for(lambda ms: sum(m.topic.startswith("homeassistant/") for m in ms) >= n
                     and any(m.topic.endswith("/telemetry") for m in ms)
                     and any(m.topic.endswith("/state") for m in ms))
        # what a Home Assistant started later finds: the retained configs
        late = Subscriber(broker.port, ["homeassistant/#"]).start()
        late.wait_for(lambda ms: len(ms) >= n)
        late.stop()
    finally:
        link.close()
        sub.stop()
        broker.stop()

    configs = late.messages
    assert len(configs) == n
    payload_of = {m.topic: m.payload for m in sub.messages if m.topic.startswith("guidelube/")}
    state_topic = "guidelube/v1/plant-1/lathe-7/state"
    online_state = next(m.payload for m in sub.messages
                        if m.topic == state_topic and m.json()["status"] == "online")
    payload_of[state_topic] = online_state
    objects = set()
    unique_ids = set()
    devices = set()
    for m in configs:
        assert TOPIC.match(m.topic), m.topic
        assert m.retain, f"{m.topic}: not retained"
        component, node, obj = m.topic.split("/")[1:4]
        doc = m.json()
        assert set(doc) <= DOCUMENTED_KEYS[component], (m.topic, set(doc) - DOCUMENTED_KEYS[component])
        assert node == "lathe-7"
        objects.add((component, obj))
        unique_ids.add(doc["unique_id"])
        device = doc["device"]
        assert set(device) <= DEVICE_KEYS and device["identifiers"]
        devices.add(json.dumps(device, sort_keys=True))
        assert "availability_topic" not in doc  # never both forms
        for a in doc["availability"]:
            assert set(a) <= AVAILABILITY_KEYS and a["topic"] == state_topic
            assert _render(a["value_template"], online_state) == a.get("payload_available",
                                                                        "online")
        assert doc["state_topic"] in payload_of, doc["state_topic"]
        value = _render(doc["value_template"], payload_of[doc["state_topic"]])
        if component == "sensor":
            cls = doc.get("device_class")
            if cls is not None:
                units, states = SENSOR_CLASSES[cls]
                assert doc["unit_of_measurement"] in units, m.topic
                assert doc["state_class"] in states, m.topic
            if "state_class" in doc:
                assert doc["state_class"] in STATE_CLASSES
            if "unit_of_measurement" in doc or "state_class" in doc:
                float(value)  # a numeric sensor gets a number from the real payload
        else:
            assert doc["device_class"] in BINARY_CLASSES
            assert value in (doc.get("payload_on", "ON"), doc.get("payload_off", "OFF")), value
        if "json_attributes_template" in doc:
            json.loads(_render(doc["json_attributes_template"],
                               payload_of[doc["json_attributes_topic"]]))
        if doc["state_topic"].endswith("/telemetry"):
            assert isinstance(doc["expire_after"], int) and doc["expire_after"] >= 30
    assert len(unique_ids) == len(configs) and len(devices) == 1
    # the main values of the box, as the issue lists them
    shadow = next(m.json() for m in configs if m.topic.endswith("/shadow_saving/config"))
    assert _render(shadow["value_template"], payload_of[state_topic]) == "40.0"
    # before a shadow cycle the state has no shadow: Home Assistant reads "None" as unknown
    assert _render(shadow["value_template"], b'{"status": "online"}') == "None"
    for wanted in [("sensor", "shadow_saving"), ("sensor", "z_current"), ("sensor", "x_current"), ("sensor", "im_a"),
                   ("sensor", "temperature_temp_ta"), ("sensor", "ambient_temperature"),
                   ("sensor", "oil_today"), ("sensor", "reservoir"), ("sensor", "level"),
                   ("sensor", "pri_s"), ("sensor", "mode"), ("binary_sensor", "pump"),
                   ("binary_sensor", "alarm"), ("binary_sensor", "alarm_low_level")]:
        assert wanted in objects, wanted
    by_obj = {m.topic.split("/")[3]: m for m in configs}
    state = payload_of[state_topic]
    assert _render(by_obj["alarm_low_level"].json()["value_template"], state) == "ON"
    assert _render(by_obj["alarm_pressure_not_reached"].json()["value_template"], state) == "OFF"
    assert _render(by_obj["reservoir"].json()["value_template"], state) == "3120.5"
    telemetry = payload_of["guidelube/v1/plant-1/lathe-7/telemetry"]
    assert _render(by_obj["z_current"].json()["value_template"], telemetry) == "1.5"
    assert _render(by_obj["pump"].json()["value_template"], telemetry) == "OFF"


def test_every_message_says_json_and_replayed_telemetry_expires(tmp_path: Path) -> None:
    broker = Broker(tmp_path / "broker")
    broker.start()
    sub = Subscriber(broker.port, ["homeassistant/#", "guidelube/v1/#"]).start()
    cfg = _config(broker.port, telemetry_expiry_s=3600)
    clock = SimulatedClock(1_760_000_000.0)
    link = MqttLink(cfg.mqtt, site="plant-1", machine="lathe-7",
                    outbox_path=tmp_path / "o.db", clock=clock,
                    announcements=announcements_for(cfg))
    # stored during an outage 50 minutes ago, sent now
    link.outbox.enqueue("telemetry", {"time": clock.time() - 3000.0, "signals": {}},
                        machine="lathe-7")
    link.outbox.enqueue("lube", {"time": clock.time() - 3000.0, "mode": "ordinary",
                                 "level": None, "pri_s": 30.0, "oil_ml": 54.0},
                        machine="lathe-7")
    link.start()
    try:
        link.publish_state({"mode": "smart", "alarms": []})
        sub.wait_for(lambda ms: any(m.topic.endswith("/telemetry") for m in ms)
                     and any(m.topic.endswith("/event/lube") for m in ms)
                     and any(m.topic.endswith("/state") for m in ms)
                     and any(m.topic.startswith("homeassistant/") for m in ms))
    finally:
        link.close()
        sub.stop()
        broker.stop()
    for m in sub.messages:
        props = m.properties
        assert getattr(props, "ContentType", None) == "application/json", m.topic
        assert getattr(props, "PayloadFormatIndicator", None) == 1, m.topic
    telemetry = next(m for m in sub.messages if m.topic.endswith("/telemetry"))
    assert 595 <= telemetry.properties.MessageExpiryInterval <= 600
    lube = next(m for m in sub.messages if m.topic.endswith("/event/lube"))
    assert not hasattr(lube.properties, "MessageExpiryInterval")  # events never expire
