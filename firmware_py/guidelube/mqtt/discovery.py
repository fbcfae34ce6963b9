"""Home Assistant MQTT discovery: the retained config messages that make the box's main
values appear in Home Assistant as one device, without YAML.

With `[mqtt] homeassistant_discovery = true` the link publishes, retained, at every
connect, one message per entity on

    {discovery_prefix}/{component}/{node_id}/{object_id}/config

(component `sensor`, `binary_sensor`, and with `[mqtt] homeassistant_commands = true`
`select` and `button`; node_id the machine id, object_id the value). Each names its state
topic (the box's `telemetry`, or its retained `state`), a value_template into the JSON
payload, a unique_id, the device (one per box, with the web page as its configuration_url
when the box serves one), the origin (guidelube and its version), and the availability from
the box's retained state (`status` online/offline, the offline one being the Last Will).

The offline state (the Last Will, and the one sent at a clean shutdown) carries only
`status`, `reason`, `time`, the mode and the models: every template that reads the retained
state guards each field with `is defined` or `| default(...)`, so that Home Assistant,
which renders the templates of every entity on every message of the topic, renders no
undefined variable (a warning each, or a TypeError in `tojson`) while the box is away; such
an entity reads "None" (unknown) and is shown unavailable.
Keys and device/state classes are those Home Assistant documents for MQTT sensors and
binary sensors (integrations sensor.mqtt and binary_sensor.mqtt; the sensor device classes
and their allowed state classes of homeassistant/components/sensor/const.py). Home Assistant
renders a template's None as "None", which it reads as unknown: a value the box did not
read is unknown there too, never the last one.

Pure: builds the messages from the config; the link publishes them.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from typing import Any

from guidelube.mqtt import topics

# alarm codes shown as their own binary sensor; every other code still shows in "alarm"
ALARM_SENSORS: tuple[tuple[str, str], ...] = (
    ("low_level", "Low oil level"),
    ("pressure_not_reached", "Pressure not reached"),
    ("relay_stuck", "Pump relay stuck"),
    ("over_temperature", "Guideway over-temperature"),
    ("untrusted_inputs", "Inputs not trusted (ordinary fallback)"),
    ("model_invalid", "Model invalid"),
)

_NODE_CHARS = re.compile(r"[^a-zA-Z0-9_-]")


@dataclass(frozen=True)
class Announcement:
    topic: str
    payload: dict[str, Any]

    def text(self) -> str:
        return json.dumps(self.payload, sort_keys=True)


def node_id(machine: str) -> str:
    """Home Assistant takes [a-zA-Z0-9_-] in a discovery topic's node and object ids."""
    return _NODE_CHARS.sub("_", machine)


def _signal(name: str) -> str:
    return "{{ value_json.signals[" + json.dumps(name) + "] }}"


def _field(name: str) -> str:
    """A field of the retained state, "None" (unknown) when the payload lacks it."""
    return "{{ value_json." + name + " | default(none) }}"


def _when_alarms(expr: str) -> str:
    """A binary sensor over the state's alarm list: unknown in a payload without one."""
    return ("{{ none if value_json.alarms is not defined else ('ON' if " + expr
            + " else 'OFF') }}")


def discovery_messages(
    *,
    site: str,
    machine: str,
    machine_type: str,
    software: str,
    signals: Any,
    telemetry_period_s: float,
    prefix: str = "homeassistant",
    configuration_url: str | None = None,
    commands: bool = False,
) -> list[Announcement]:
    """The config messages for one box. `signals` is [controller.signals] (SignalNames);
    `configuration_url` the box's web page; `commands` adds the mode select and the
    alarm-acknowledge and lube-now buttons (they publish on the box's cmd/ topics, which
    the broker's ACL must allow Home Assistant's user to write)."""
    node = node_id(machine)
    ident = f"guidelube_{node_id(site)}_{node}"
    state_topic = topics.state(site, machine)
    telemetry_topic = topics.telemetry(site, machine)
    device = {
        "identifiers": [ident],
        "name": machine,
        "manufacturer": "guidelube",
        "model": f"guidelube lubrication controller ({machine_type})",
        "sw_version": software,
    }
    if configuration_url:
        device["configuration_url"] = configuration_url
    origin = {"name": "guidelube", "sw_version": software}
    availability = [{
        "topic": state_topic,
        "value_template": "{{ value_json.status }}",
        "payload_available": "online",
        "payload_not_available": "offline",
    }]
    # a telemetry value older than three periods is shown as unavailable, not as current
    expire_after = max(1, round(3 * telemetry_period_s))
    out: list[Announcement] = []

    def add(component: str, obj: str, name: str, topic: str | None, template: str,
            **extra: Any) -> None:
        payload: dict[str, Any] = {
            "name": name,
            "unique_id": f"{ident}_{obj}",
            "state_topic": topic,
            "value_template": template,
            "availability": availability,
            "availability_mode": "latest",
            "device": device,
            "origin": origin,
        }
        if topic is None:
            del payload["state_topic"], payload["value_template"]
        if topic == telemetry_topic:
            payload["expire_after"] = expire_after
        payload.update(extra)
        out.append(Announcement(f"{prefix}/{component}/{node}/{obj}/config", payload))

    def current(role: str, label: str) -> None:
        name = getattr(signals, role, "")
        if name:
            add("sensor", role, label, telemetry_topic, _signal(name),
                unit_of_measurement="A", device_class="current", state_class="measurement")

    current("z_current", "Z axis current")
    current("x_current", "X axis current")
    current("spindle_current", "Spindle current")
    add("sensor", "im_a", "Z current while cutting (IM)", telemetry_topic,
        "{{ value_json.im_a }}", unit_of_measurement="A", device_class="current",
        state_class="measurement")
    for i, name in enumerate(getattr(signals, "temperatures", ()) or ()):
        add("sensor", f"temperature_{node_id(name)}", f"Guideway temperature {i + 1} ({name})",
            telemetry_topic, _signal(name), unit_of_measurement="°C",
            device_class="temperature", state_class="measurement")
    ambient = getattr(signals, "ambient_temperature", "")
    if ambient:
        add("sensor", "ambient_temperature", "Ambient temperature", telemetry_topic,
            _signal(ambient), unit_of_measurement="°C", device_class="temperature",
            state_class="measurement")
    add("sensor", "f_dry_n", "Dry friction (predicted)", telemetry_topic,
        "{{ value_json.f_dry_n }}", unit_of_measurement="N", state_class="measurement",
        icon="mdi:arrow-collapse-horizontal")
    add("sensor", "level", "Lubrication level", telemetry_topic, "{{ value_json.level }}",
        state_class="measurement", icon="mdi:stairs")
    add("sensor", "pri_s", "Pump response interval (PRI)", telemetry_topic,
        "{{ value_json.pri_s }}", unit_of_measurement="s", device_class="duration",
        state_class="measurement")
    add("sensor", "phase", "Pump cycle phase", telemetry_topic, "{{ value_json.phase }}",
        icon="mdi:state-machine")
    add("sensor", "oil_today", "Oil today", state_topic, _field("oil_today_ml"),
        unit_of_measurement="mL", device_class="volume", state_class="total_increasing")
    add("sensor", "reservoir", "Oil in the reservoir (estimate)", state_topic,
        _field("reservoir_ml"), unit_of_measurement="mL",
        device_class="volume_storage", state_class="measurement")
    add("sensor", "refill_days", "Days until the low level", state_topic,
        _field("refill_days"), unit_of_measurement="d", device_class="duration",
        state_class="measurement")
    # shadow mode: how much less oil smart mode would have pumped (unknown until a shadow
    # cycle is recorded: the state carries no `shadow` before)
    add("sensor", "shadow_saving", "Shadow saving (smart would have pumped less)",
        state_topic, "{{ (value_json.shadow | default({}, true)).saving_pct | default(none) }}",
        unit_of_measurement="%", state_class="measurement", icon="mdi:oil",
        json_attributes_topic=state_topic,
        json_attributes_template="{{ value_json.shadow | default({}, true) | tojson }}")
    add("sensor", "mode", "Mode", state_topic, _field("mode"), icon="mdi:cog")
    add("sensor", "effective_mode", "Effective mode", state_topic,
        _field("effective_mode"), icon="mdi:cog-outline")
    add("binary_sensor", "pump", "Pump", telemetry_topic,
        "{{ 'ON' if value_json.pump_on else 'OFF' }}", device_class="running",
        payload_on="ON", payload_off="OFF")
    add("binary_sensor", "cutting", "Cutting", telemetry_topic,
        "{{ 'ON' if value_json.cutting else 'OFF' }}", device_class="running",
        payload_on="ON", payload_off="OFF")
    add("binary_sensor", "alarm", "Alarm", state_topic,
        _when_alarms("value_json.alarms"), device_class="problem",
        payload_on="ON", payload_off="OFF", json_attributes_topic=state_topic,
        json_attributes_template="{{ {'alarms': value_json.alarms | default([])} | tojson }}")
    for code, label in ALARM_SENSORS:
        add("binary_sensor", f"alarm_{code}", label, state_topic,
            _when_alarms(json.dumps(code) + " in value_json.alarms"),
            device_class="problem", payload_on="ON", payload_off="OFF")
    if commands:
        # the same commands as cmd/ on MQTT, through the box's one command path
        add("select", "mode_select", "Mode (set)", state_topic, _field("mode"),
            command_topic=topics.command(site, machine, "mode"),
            command_template='{"mode": "{{ value }}"}',
            options=["smart", "shadow", "ordinary"], icon="mdi:cog")
        add("button", "alarm_ack", "Acknowledge alarms", None, "",
            command_topic=topics.command(site, machine, "alarm-ack"), payload_press="{}",
            icon="mdi:bell-check")
        add("button", "lube_now", "Lubricate now", None, "",
            command_topic=topics.command(site, machine, "lube-now"), payload_press="{}",
            icon="mdi:oil")
    return out


def configuration_url(listen: str) -> str:
    """The web page's address for Home Assistant's device page: the listen address, or
    the box's host name when the page listens on every address."""
    import socket

    host, _, port = listen.rpartition(":")
    host = host.strip("[]")
    if host in ("0.0.0.0", "::", ""):
        host = socket.gethostname()
    elif ":" in host:
        host = f"[{host}]"
    return f"http://{host}:{port}/"


def announcements_for(cfg: Any) -> list[tuple[str, str]]:
    """(topic, JSON text) of the discovery messages of a box's config; none unless
    `[mqtt] homeassistant_discovery = true`."""
    if cfg.mqtt is None or not cfg.mqtt.homeassistant_discovery:
        return []
    from guidelube import __version__

    return [(a.topic, a.text()) for a in discovery_messages(
        site=cfg.machine.site, machine=cfg.machine.machine_id,
        machine_type=cfg.machine.machine_type, software=__version__,
        signals=cfg.controller.signals, telemetry_period_s=cfg.controller.telemetry_period_s,
        prefix=cfg.mqtt.homeassistant_prefix,
        configuration_url=configuration_url(cfg.hmi.listen) if cfg.hmi is not None else None,
        commands=cfg.mqtt.homeassistant_commands)]
