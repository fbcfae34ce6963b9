"""The box as a Sparkplug B edge node ([mqtt] sparkplug = true), on an MQTT connection of its
own beside the JSON link (an MQTT connection has one Will, and Sparkplug's is the NDEATH).

On every connect: the bdSeq is the previous one + 1 (0-255, kept in a file beside the state
database, so it advances across restarts), registered in the NDEATH Will, and the NBIRTH
carries the same bdSeq, every metric with its name, alias, datatype and unit, and `Node
Control/Rebirth`. Then NDATA, by alias only: a metric when it changes (a number beyond its
deadband at once, within it at the telemetry period). `seq` is 0 in the NBIRTH and counts
1..255, 0, ... per message of the session, without gaps. An NCMD `Node Control/Rebirth`
(true) gets a new NBIRTH (seq 0 again, same bdSeq); the writable `Commands/...` metrics are
the box's own commands (mode, lube-now, alarm-ack), validated and run by the one command
path (controller.commands), as from MQTT JSON or the web page. With `primary_host_id` the
node publishes births only while that host's STATE (`spBv1.0/STATE/<id>`, 3.0 JSON form)
says online; when the host goes offline the node sends its NDEATH, reconnects with the next
bdSeq, and births again when the host is back.

Sparkplug data is QoS 0 and not stored: a value missed during an outage is simply the next
one. Oil-use events stay on the JSON event topics (stored, acknowledged, resent; docs/mqtt.md),
which is why nothing here is replayed and no metric is sent `is_historical`.

All paho calls happen on the node's own thread; the control loop never waits for it (it
reads the web page's snapshot, swapped by reference each tick, and the stored counters
through a read-only connection at most once a second)."""

from __future__ import annotations

import json
import logging
import os
import threading
import time as _time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import paho.mqtt.client as mqtt
from paho.mqtt.enums import CallbackAPIVersion, MQTTErrorCode, MQTTProtocolVersion

from guidelube import __version__
from guidelube.controller.api import Command, CommandQueue
from guidelube.controller.commands import CommandRefused, parse_args
from guidelube.mqtt.link import Backoff, OnceLog, secure
from guidelube.scada.server import stored_state, values_document
from guidelube.sparkplug import metrics as spm

log = logging.getLogger("guidelube.sparkplug")

NAMESPACE = "spBv1.0"
SAMPLE_S = 0.5  # how often the node looks at the snapshot for changes


def topic(group: str, kind: str, node: str) -> str:
    return f"{NAMESPACE}/{group}/{kind}/{node}"


class BdSeq:
    """The birth/death sequence, 0-255, advanced at every connect and kept in a file (an
    unwritable place keeps it in memory and says so once)."""

    def __init__(self, path: Path | None) -> None:
        self.path = path
        self.value = -1
        if path is not None:
            try:
                text = path.read_text().strip()
                if text.isdigit():
                    self.value = int(text) % 256
            except OSError:
                pass
        self._warned = False

    def advance(self) -> int:
        self.value = (self.value + 1) % 256
        if self.path is not None:
            tmp = self.path.with_name(self.path.name + ".tmp")
            try:
                tmp.write_text(f"{self.value}\n")
                os.replace(tmp, self.path)
            except OSError as exc:
                if not self._warned:
                    log.warning("sparkplug: bdSeq not saved (%s): a restart may repeat it", exc)
                    self._warned = True
        return self.value


class SparkplugNode:
    def __init__(self, cfg: Any, *, site: str, machine: str, signals: Any,
                 snapshot: Callable[[], Mapping[str, Any] | None], db: Path,
                 commands: CommandQueue | None, period_s: float,
                 low_ml: float | None = None, config_dir: Path | None = None,
                 wall: Callable[[], float] = _time.time) -> None:
        self.cfg = cfg
        self.group = cfg.group_id or site
        self.node = cfg.edge_node_id or machine
        self.machine = machine
        self._roles = {role: getattr(signals, role, "") for role in
                       ("z_current", "x_current", "spindle_current")}
        self._temps = [*(getattr(signals, "temperatures", ()) or ()),
                       *([signals.ambient_temperature]
                         if getattr(signals, "ambient_temperature", "") else [])]
        self.table = spm.with_temperatures(getattr(signals, "temperatures", ()),
                                           getattr(signals, "ambient_temperature", ""))
        self._by_name = {m.name: m for m in self.table}
        self._by_alias = {m.alias: m for m in self.table}
        self._snapshot = snapshot
        self._db = Path(db)
        self._commands = commands
        self._period_s = period_s
        self._low_ml = low_ml
        self._wall = wall
        self._password = cfg.resolve_password(config_dir)
        parent = self._db.parent
        self.bdseq = BdSeq(parent / "sparkplug-bdseq" if parent.is_dir() else None)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._client: mqtt.Client | None = None
        self._connected = False
        self._connack_failed: str | None = None
        self._born = False
        self._rebirth = False
        self._host_online = cfg.primary_host_id is None
        self._host_ts = -1
        self._host_went_offline = False
        self._seq = 0
        self._last: dict[str, Any] = {}
        self._last_full = 0.0
        self._last_sample = 0.0
        self._state: dict[str, Any] = {}
        self._state_at = -float("inf")
        self._backoff = Backoff(cfg.reconnect_min_s, cfg.reconnect_max_s)
        self._errors = OnceLog(log)
        self.births = 0

    # -- values -----------------------------------------------------------------------
    def values(self) -> dict[str, Any]:
        now = _time.monotonic()
        if now - self._state_at >= 1.0:
            try:
                self._state = stored_state(self._db, self._low_ml, self._wall())
            except Exception as exc:  # a missing or locked database: keep the last
                log.debug("sparkplug: state not read: %s", exc)
            self._state_at = now
        snap = self._snapshot()
        doc = values_document(snap, self._state, now, now if snap else None)
        sigs = (snap or {}).get("signals") or {}
        doc["signals"] = {}
        for role, name in self._roles.items():
            s = sigs.get(name) if name else None
            doc["signals"][role] = (s.get("value") if isinstance(s, Mapping)
                                    and s.get("quality") == "good" else None)
        doc["temperatures"] = {}
        for name in self._temps:
            s = sigs.get(name)
            doc["temperatures"][name] = (s.get("value") if isinstance(s, Mapping)
                                         and s.get("quality") == "good" else None)
        doc["ratio"] = (snap or {}).get("ratio")
        doc["models"] = (snap or {}).get("models")
        doc["software"] = __version__
        doc["bdseq"] = self.bdseq.value
        return doc

    # -- lifecycle --------------------------------------------------------------------
    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="guidelube-sparkplug",
                                        daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Clean end: NDEATH published by the node itself, then DISCONNECT. Idempotent."""
        if self._stop.is_set():
            return
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=10)

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                if not self._connected:
                    if not self._connect():
                        self._stop.wait(self._backoff.next_delay())
                        continue
                self._step()
            except Exception as exc:  # never let the node die; log and reconnect
                self._errors.error("loop", f"sparkplug: {type(exc).__name__}: {exc}")
                self._drop()
                self._stop.wait(self._backoff.next_delay())
        self._goodbye()

    def _ms(self) -> int:
        return int(self._wall() * 1000)

    def _connect(self) -> bool:
        bdseq = self.bdseq.advance()
        v5 = self.cfg.protocol == "5"
        client_id = f"guidelube-spb-{self.group}-{self.node}"[:128]
        if v5:
            client = mqtt.Client(CallbackAPIVersion.VERSION2, client_id=client_id,
                                 protocol=MQTTProtocolVersion.MQTTv5, reconnect_on_failure=False)
        else:
            client = mqtt.Client(CallbackAPIVersion.VERSION2, client_id=client_id,
                                 clean_session=True, protocol=MQTTProtocolVersion.MQTTv311,
                                 reconnect_on_failure=False)
        secure(client, self.cfg, self._password)
        client.will_set(topic(self.group, "NDEATH", self.node),
                        spm.death(bdseq=bdseq, timestamp_ms=self._ms()), qos=1, retain=False)
        client.on_connect = self._on_connect
        client.on_disconnect = self._on_disconnect
        client.on_message = self._on_message
        self._connack_failed = None
        try:
            if v5:
                client.connect(self.cfg.broker_host, self.cfg.broker_port, self.cfg.keepalive_s,
                               clean_start=True)
            else:
                client.connect(self.cfg.broker_host, self.cfg.broker_port, self.cfg.keepalive_s)
        except (OSError, ValueError) as exc:
            self._errors.error("connect", f"sparkplug: cannot connect: {exc}")
            return False
        self._client = client
        deadline = _time.monotonic() + 10.0
        while not self._connected and self._connack_failed is None:
            if self._stop.is_set() or _time.monotonic() > deadline:
                break
            if client.loop(timeout=0.1) != MQTTErrorCode.MQTT_ERR_SUCCESS:
                self._connack_failed = self._connack_failed or "connection closed"
        if not self._connected:
            self._errors.error("connect", "sparkplug: broker refused: "
                               f"{self._connack_failed or 'no CONNACK within 10 s'}")
            self._drop()
            return False
        return True

    def _on_connect(self, client: mqtt.Client, userdata: Any, flags: Any, reason_code: Any,
                    properties: Any) -> None:
        if reason_code.is_failure:
            self._connack_failed = str(reason_code)
            return
        self._connected = True
        self._backoff.reset()
        self._errors.clear("connect")
        log.info("sparkplug: edge node %s/%s connected (bdSeq %d)%s", self.group, self.node,
                 self.bdseq.value, f", waiting for primary host {self.cfg.primary_host_id}"
                 if self.cfg.primary_host_id else "")
        self._born = False
        client.subscribe(topic(self.group, "NCMD", self.node), qos=1)
        if self.cfg.primary_host_id:
            self._host_online = False
            client.subscribe(f"{NAMESPACE}/STATE/{self.cfg.primary_host_id}", qos=1)

    def _on_disconnect(self, client: mqtt.Client, userdata: Any, flags: Any, reason_code: Any,
                       properties: Any) -> None:
        if self._connected and not self._stop.is_set():
            self._errors.error("disconnect", f"sparkplug: connection lost: {reason_code}")
        self._connected = False

    def _drop(self) -> None:
        client, self._client = self._client, None
        self._connected = False
        self._born = False
        if client is not None:
            try:
                client.disconnect()
                client.loop(timeout=0.1)
            except Exception:  # noqa: BLE001 - a dead socket: nothing to say
                pass

    def _goodbye(self) -> None:
        client = self._client
        if client is not None and self._connected:
            info = client.publish(topic(self.group, "NDEATH", self.node),
                                  spm.death(bdseq=self.bdseq.value, timestamp_ms=self._ms()),
                                  qos=1, retain=False)
            deadline = _time.monotonic() + 3.0
            while not info.is_published() and _time.monotonic() < deadline:
                client.loop(timeout=0.05)
        self._drop()

    # -- the session ------------------------------------------------------------------
    def _step(self) -> None:
        assert self._client is not None
        self._client.loop(timeout=0.1)
        if not self._connected:
            return
        if self._host_went_offline:
            # the primary host left: NDEATH, and a new session (next bdSeq) that births
            # when it is back
            self._host_went_offline = False
            self._goodbye()
            return
        if not self._host_online:
            return
        now = _time.monotonic()
        if self._snapshot() is None:
            return  # no tick yet: a birth of nulls would tell a host nothing
        if not self._born or self._rebirth:
            self._publish_birth(now)
            return
        if now - self._last_sample < SAMPLE_S:
            return
        self._last_sample = now
        vals = self.values()
        cur = spm.current_values(vals, self.table)
        due = now - self._last_full >= self._period_s
        names = spm.changed(self._last, cur, period_due=due, table=self.table)
        if due:
            self._last_full = now
        if names:
            self._seq = (self._seq + 1) % 256
            self._client.publish(topic(self.group, "NDATA", self.node),
                                 spm.data(vals, names, seq=self._seq,
                                          timestamp_ms=self._ms(), table=self.table),
                                 qos=0, retain=False)
            for n in names:
                self._last[n] = cur[n]

    def _publish_birth(self, now: float) -> None:
        assert self._client is not None
        values = self.values()
        self._seq = 0
        self._client.publish(topic(self.group, "NBIRTH", self.node),
                             spm.birth(values, seq=0, bdseq=self.bdseq.value,
                                       timestamp_ms=self._ms(), table=self.table),
                             qos=0, retain=False)
        self._last = spm.current_values(values, self.table)
        self._last_full = self._last_sample = now
        self._born, self._rebirth = True, False
        self.births += 1

    def _on_message(self, client: mqtt.Client, userdata: Any, msg: mqtt.MQTTMessage) -> None:
        if msg.topic.startswith(f"{NAMESPACE}/STATE/"):
            self._on_host_state(bytes(msg.payload))
            return
        try:
            payload = spm.decode(bytes(msg.payload))
        except ValueError as exc:
            log.warning("sparkplug: NCMD refused: %s", exc)
            return
        for metric in payload.metrics:
            m = (self._by_name.get(metric.name) if metric.name
                 else self._by_alias.get(metric.alias))
            if m is None or not m.writable:
                log.warning("sparkplug: NCMD metric %r refused: not a writable metric",
                            (metric.name or f"alias {metric.alias}")[:64])
                continue
            value = spm.metric_value(metric)
            if m.name == spm.REBIRTH:
                if value is True:
                    self._rebirth = True
                continue
            self._command(spm.COMMAND_METRICS[m.name], value)

    def _command(self, name: str, value: Any) -> None:
        if name == "mode":
            data: dict[str, Any] = {"mode": value}
        elif name == "lube-now":
            data = {"seconds": value} if value else {}
        else:
            data = {"code": value} if value else {}
        try:
            args = parse_args(name, data, machine=self.machine)
        except CommandRefused as exc:
            log.warning("sparkplug: NCMD %s refused: %s", name, exc)
            return
        if self._commands is None:
            log.warning("sparkplug: NCMD %s refused: no command path", name)
            return

        def reply(body: dict[str, Any]) -> None:
            if body.get("ok"):
                log.info("sparkplug: NCMD %s done", name)
            else:
                log.warning("sparkplug: NCMD %s refused: %s", name, body.get("error"))

        if not self._commands.put(Command(name, args, reply)):
            log.warning("sparkplug: NCMD %s refused: busy", name)

    def _on_host_state(self, raw: bytes) -> None:
        try:
            doc = json.loads(raw.decode("utf-8")) if raw else {}
            online = doc.get("online") is True
            ts = int(doc.get("timestamp", 0))
        except (ValueError, UnicodeDecodeError, AttributeError, TypeError):
            log.warning("sparkplug: primary host STATE refused: not the 3.0 JSON form")
            return
        if ts < self._host_ts:
            return  # an older STATE than one already seen
        self._host_ts = ts
        if online and not self._host_online:
            self._host_online = True
            self._born = False  # births now (again, if the host came back)
        elif not online and self._host_online:
            self._host_online = False
            if self._born:
                self._host_went_offline = True
