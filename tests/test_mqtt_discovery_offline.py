"""Home Assistant renders every entity's templates on every message of the entity's topic,
online or not. These tests capture the three kinds of retained `state` a box sends through a
real Mosquitto (online; the Last Will of a box killed with SIGKILL; the offline state of a
clean shutdown) and render every discovery template against each, the way Home Assistant's
template engine does: an immutable sandbox whose `Undefined` logs a "Template variable
warning" when an undefined value is printed, iterated, tested or compared, and raises for
anything else (HA's `LoggingUndefined`); `tojson` as Jinja's own. A warning, an exception
or a value outside the entity's payloads is a failure."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
from typing import Any

import pytest
from controller_support import SIM_SIGNALS
from guidelube.clock import SimulatedClock
from guidelube.config import parse_config
from guidelube.mqtt.discovery import announcements_for, configuration_url
from guidelube.mqtt.link import MqttLink
from mqtt_helpers import Broker, Subscriber

jinja2 = pytest.importorskip("jinja2")
from jinja2.sandbox import ImmutableSandboxedEnvironment  # noqa: E402

STATE_TOPIC = "guidelube/v1/plant-1/lathe-7/state"


def _ha_environment(warnings: list[str]) -> Any:
    """Home Assistant's template environment, as far as these templates can tell."""

    class LoggingUndefined(jinja2.Undefined):
        def _log(self) -> None:
            warnings.append(f"Template variable warning: {self._undefined_message}")

        def __str__(self) -> str:
            self._log()
            return super().__str__()

        def __iter__(self):  # type: ignore[no-untyped-def]
            self._log()
            return super().__iter__()

        def __bool__(self) -> bool:
            self._log()
            return super().__bool__()

        def __eq__(self, other: object) -> bool:
            self._log()
            return super().__eq__(other)

        __hash__ = jinja2.Undefined.__hash__

    return ImmutableSandboxedEnvironment(undefined=LoggingUndefined)


def _render(template: str, payload: bytes) -> tuple[str, list[str]]:
    warnings: list[str] = []
    env = _ha_environment(warnings)
    text = env.from_string(template).render(value_json=json.loads(payload), value=payload)
    return text, warnings


def _config(port: int, **mqtt: Any) -> Any:
    return parse_config({
        "machine": {"site": "plant-1", "machine_id": "lathe-7"},
        "mqtt": {"host": "127.0.0.1", "port": port, "homeassistant_discovery": True,
                 "homeassistant_commands": True,
                 "reconnect_min_s": 0.05, "reconnect_max_s": 0.2, **mqtt},
        "controller": {"telemetry_period_s": 10.0, "signals": dict(SIM_SIGNALS)},
        "hmi": {"listen": "127.0.0.1:8080"},
    }, "box.toml")


# a box that publishes its online state and is then killed: the broker sends its Will
_KILLED_BOX = """
import sys, time
from guidelube.clock import SimulatedClock
from guidelube.config import parse_config
from guidelube.mqtt.link import MqttLink
cfg = parse_config({"machine": {"site": "plant-1", "machine_id": "lathe-7"},
                    "mqtt": {"host": "127.0.0.1", "port": int(sys.argv[1]),
                             "keepalive_s": 5, "reconnect_min_s": 0.05,
                             "reconnect_max_s": 0.5}}, "box.toml")
link = MqttLink(cfg.mqtt, site="plant-1", machine="lathe-7", outbox_path=sys.argv[2],
                clock=SimulatedClock(1_760_000_000.0))
link.start()
link.publish_state({"mode": "smart", "effective_mode": "smart", "alarms": [],
                    "oil_today_ml": 1.0, "models": {}})
print("up", flush=True)
time.sleep(60)
"""


@pytest.fixture(scope="module")
def payloads(tmp_path_factory: pytest.TempPathFactory) -> dict[str, bytes]:
    """The retained states a Home Assistant sees: online, Will (SIGKILL), shutdown."""
    tmp = tmp_path_factory.mktemp("ha")
    broker = Broker(tmp / "broker")
    broker.start()
    sub = Subscriber(broker.port, [STATE_TOPIC]).start()
    found: dict[str, bytes] = {}
    try:
        cfg = _config(broker.port)
        link = MqttLink(cfg.mqtt, site="plant-1", machine="lathe-7",
                        outbox_path=tmp / "o.db", clock=SimulatedClock(1_760_000_000.0),
                        announcements=announcements_for(cfg))
        link.start()
        link.publish_state({"mode": "smart", "effective_mode": "smart",
                            "alarms": ["low_level"], "oil_today_ml": 136.8,
                            "reservoir_ml": 3120.5, "refill_days": 12.4, "models": {}})
        sub.wait_for(lambda ms: any(m.json().get("status") == "online" for m in ms))
        link.close()
        sub.wait_for(lambda ms: any(m.json().get("reason") == "shutdown" for m in ms))
        # (on a loaded CI machine its first connect may fail: it retries within 0.5 s; its
        # log is kept to say why if its online state never comes)
        log = (tmp / "box.log").open("w+")
        box = subprocess.Popen([sys.executable, "-c", _KILLED_BOX, str(broker.port),
                                str(tmp / "k.db")], stdout=subprocess.PIPE, stderr=log,
                               text=True)
        try:
            assert box.stdout is not None and box.stdout.readline().strip() == "up"
            n = len(sub.messages)
            try:
                sub.wait_for(lambda ms: len(ms) > n, timeout_s=60)  # its online state
            except AssertionError:
                log.seek(0)
                raise AssertionError(f"the box's online state never came: {log.read()}") from None
            os.kill(box.pid, signal.SIGKILL)
        finally:
            if box.poll() is None:
                box.kill()
            box.wait(timeout=30)
            log.close()
        sub.wait_for(lambda ms: any(m.json().get("reason") == "lost" for m in ms), timeout_s=60)
    finally:
        sub.stop()
        broker.stop()
    for m in sub.messages:
        doc = m.json()
        kind = "online" if doc["status"] == "online" else doc.get("reason")
        found.setdefault(kind, m.payload)
    assert {"online", "shutdown", "lost"} <= set(found), set(found)
    return found


def _configs() -> list[dict[str, Any]]:
    cfg = _config(1883)
    return [json.loads(text) for _, text in announcements_for(cfg)]


@pytest.mark.parametrize("kind", ["online", "shutdown", "lost"])
def test_every_home_assistant_template_renders_without_warning_on_each_state(
        payloads: dict[str, bytes], kind: str) -> None:
    payload = payloads[kind]
    checked = 0
    for doc in _configs():
        if doc.get("state_topic") != STATE_TOPIC:
            continue
        value, warnings = _render(doc["value_template"], payload)
        assert not warnings, (doc["unique_id"], kind, warnings)
        if kind != "online":
            # unknown, never a stale OFF: only what the offline state carries (mode) shows
            field = re.search(r"value_json\.(\w+)", doc["value_template"]).group(1)
            assert value == "None" or field in json.loads(payload), (doc["unique_id"], value)
        elif "payload_on" in doc:
            assert value in (doc["payload_on"], doc["payload_off"]), (doc["unique_id"], value)
        if "json_attributes_template" in doc:
            attrs, warnings = _render(doc["json_attributes_template"], payload)
            assert not warnings and isinstance(json.loads(attrs), dict)
        for a in doc["availability"]:
            status, warnings = _render(a["value_template"], payload)
            assert not warnings
            assert status == ("online" if kind == "online" else "offline")
        checked += 1
    assert checked >= 9  # the state-topic entities: oil, reservoir, modes, alarms, select


def test_offline_state_alarm_sensors_read_unknown_not_off(payloads: dict[str, bytes]) -> None:
    alarm = next(d for d in _configs() if d["unique_id"].endswith("_alarm_low_level"))
    assert _render(alarm["value_template"], payloads["online"])[0] == "ON"
    assert _render(alarm["value_template"], payloads["lost"])[0] == "None"


def test_command_entities_publish_commands_the_box_accepts() -> None:
    from guidelube.controller.commands import parse_args

    docs = {d["unique_id"].rsplit("_", 2)[-2] + "_" + d["unique_id"].rsplit("_", 1)[-1]: d
            for d in _configs()}
    select = docs["mode_select"]
    for option in select["options"]:
        body = jinja2.Environment().from_string(select["command_template"]).render(value=option)
        assert parse_args("mode", json.loads(body)) == {"mode": option}
    for key, name in (("alarm_ack", "alarm-ack"), ("lube_now", "lube-now")):
        doc = docs[key]
        assert doc["command_topic"] == f"guidelube/v1/plant-1/lathe-7/cmd/{name}"
        parse_args(name, json.loads(doc["payload_press"]))
        assert "state_topic" not in doc


def test_commands_are_off_unless_asked_for_and_origin_and_page_are_named() -> None:
    cfg = parse_config({
        "machine": {"site": "plant-1", "machine_id": "lathe-7"},
        "mqtt": {"host": "127.0.0.1", "homeassistant_discovery": True},
        "hmi": {"listen": "0.0.0.0:8080"},
    }, "box.toml")
    topics = [t for t, _ in announcements_for(cfg)]
    assert not any(t.startswith(("homeassistant/select/", "homeassistant/button/"))
                   for t in topics)
    doc = json.loads(announcements_for(cfg)[0][1])
    assert doc["origin"]["name"] == "guidelube" and doc["origin"]["sw_version"]
    assert doc["device"]["configuration_url"].startswith("http://")
    assert doc["device"]["configuration_url"].endswith(":8080/")
    assert "0.0.0.0" not in doc["device"]["configuration_url"]
    assert configuration_url("127.0.0.1:9000") == "http://127.0.0.1:9000/"
    assert configuration_url("[::1]:9000") == "http://[::1]:9000/"
