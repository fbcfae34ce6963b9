"""The MQTT link: one paho-mqtt 2.x client on its own thread, between the box and the broker.

It owns the connection (MQTT 5 or 3.1.1, TLS, credentials), the retained `state` (online
birth on every connect, offline Last Will, offline again on clean shutdown), draining the
outbox in order with a bounded in-flight window, and the command topics.

Why a thread of its own calling `client.loop()` rather than paho's `loop_start()`: every
paho call happens on that one thread (paho is not thread-safe for our use), and the
reconnect policy is ours: exponential backoff with jitter from reconnect_min_s to
reconnect_max_s, and a fresh paho client for every connection so that no message paho
kept in memory is resent behind the outbox's back (the outbox is the only session that
counts; a row is deleted only on the broker's PUBACK).

The control loop never waits for the network: publish_state() and publish_telemetry()
hand over and return, commands go to the controller's CommandQueue, and replies come back
through a queue the link's thread publishes from.
"""

from __future__ import annotations

import json
import logging
import random
import ssl
import threading
import time as _time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import paho.mqtt.client as mqtt
from paho.mqtt.enums import CallbackAPIVersion, MQTTErrorCode, MQTTProtocolVersion
from paho.mqtt.packettypes import PacketTypes
from paho.mqtt.properties import Properties
from paho.mqtt.subscribeoptions import SubscribeOptions

from guidelube import __version__
from guidelube.clock import Clock, RealClock
from guidelube.config.mqtt import MqttConfig
from guidelube.controller.api import CommandHandler, CommandQueue
from guidelube.mqtt import topics
from guidelube.mqtt.replies import CommandReplies, json_props
from guidelube.state.outbox import FillAlarm, Outbox, OutboxRow

log = logging.getLogger("guidelube.mqtt")

AlarmCallback = Callable[[str, bool, str], None]


def secure(client: mqtt.Client, cfg: MqttConfig, password: Any) -> None:
    """TLS and the login of [mqtt] on a new paho client (the link's, the Sparkplug node's)."""
    if cfg.tls is not None:
        client.tls_set(
            ca_certs=cfg.tls.ca_file,
            certfile=cfg.tls.cert_file,
            keyfile=cfg.tls.key_file,
            cert_reqs=ssl.CERT_REQUIRED,
            tls_version=ssl.PROTOCOL_TLS_CLIENT,
        )
    if cfg.username:
        client.username_pw_set(
            cfg.username, password.get_secret_value() if password is not None else None)


class Backoff:
    """Exponential backoff with jitter: attempt n waits in [cap/2, cap], cap = min*2**n <= max.

    The jitter keeps a fleet of boxes that lost the same broker from reconnecting in step.
    """

    def __init__(self, min_s: float, max_s: float, rng: random.Random | None = None) -> None:
        self.min_s, self.max_s = min_s, max_s
        self.attempt = 0
        self._rng = rng or random.Random()

    def next_delay(self) -> float:
        cap = min(self.max_s, self.min_s * (2.0**self.attempt))
        self.attempt = min(self.attempt + 1, 60)
        return max(self.min_s, self._rng.uniform(cap / 2, cap))

    def reset(self) -> None:
        self.attempt = 0


class OnceLog:
    """One log line per distinct error; one line when it clears."""

    def __init__(self, logger: logging.Logger) -> None:
        self._log = logger
        self._last: dict[str, str] = {}

    def error(self, key: str, message: str) -> None:
        if self._last.get(key) != message:
            self._last[key] = message
            self._log.warning("%s", message)

    def clear(self, key: str, message: str | None = None) -> None:
        if key in self._last:
            del self._last[key]
            if message:
                self._log.info("%s", message)


class MqttLink:
    """The box's MQTT client. Construct, `start()`, and `close()` at exit (idempotent)."""

    def __init__(
        self,
        cfg: MqttConfig,
        *,
        site: str,
        machine: str,
        outbox_path: str | Path,
        commands: CommandQueue | None = None,
        handler: CommandHandler | None = None,
        clock: Clock | None = None,
        on_alarm: AlarmCallback | None = None,
        config_dir: Path | None = None,
        rng: random.Random | None = None,
        announcements: Sequence[tuple[str, str]] = (),
    ) -> None:
        self.cfg = cfg
        self.site, self.machine = site, machine
        self.clock: Clock = clock or RealClock()
        self._on_alarm = on_alarm
        self._password = cfg.resolve_password(config_dir)
        # retained (topic, JSON text) published at every connect: Home Assistant discovery
        self._announcements = list(announcements)
        self._announce_dirty = False
        self.outbox = Outbox(
            outbox_path, budget_bytes=cfg.outbox_budget_bytes, on_fill=self._fill_alarm
        )
        self._backoff = Backoff(cfg.reconnect_min_s, cfg.reconnect_max_s, rng)
        self._errors = OnceLog(log)
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._thread: threading.Thread | None = None
        self._client: mqtt.Client | None = None
        self._connected = False
        self._connack_failed: str | None = None
        self._lock = threading.Lock()
        self._state_doc: dict[str, Any] = {}
        self._state_dirty = False
        self._replies = CommandReplies(cfg, site=site, machine=machine, clock=self.clock,
                                       errors=self._errors, wake=self._wake,
                                       commands=commands, handler=handler)
        # in flight: paho mid -> outbox row id; `_sent_upto` is the highest row id handed to
        # paho on this connection, so a row is never published twice on one connection
        self._inflight: dict[int, int] = {}
        self._acked: list[int] = []  # acknowledged rows, deleted in one transaction per step
        self._fill_checked = -1e9
        self._more_pending = False
        self._sent_upto = 0
        self._closed = False
        self.connects = 0  # successful connections so far (for status and tests)

    # -- the loop's side (any thread) ----------------------------------------------------
    @property
    def replies_dropped(self) -> int:
        """Replies dropped under a flood of commands (CommandReplies.dropped)."""
        return self._replies.dropped

    def start(self) -> None:
        if self._thread is not None:
            return
        self._thread = threading.Thread(target=self._run, name="guidelube-mqtt", daemon=True)
        self._thread.start()

    def publish_state(self, state: dict[str, Any]) -> None:
        """Set the retained state (mode, models, alarms, oil today); sent now and at connect."""
        with self._lock:
            self._state_doc = dict(state)
            self._state_dirty = True
        self._wake.set()

    def publish_telemetry(self, telemetry: dict[str, Any]) -> None:
        """Store one telemetry message in the outbox (budget policy applies) and wake."""
        # either the payload shape ({"time", "signals": {...}, ...}) or a flat dict of
        # signal values (with an optional "time"), which becomes the signals
        if "signals" in telemetry:
            body: dict[str, Any] = dict(telemetry)
        else:
            body = {"signals": {k: v for k, v in telemetry.items() if k != "time"}}
            if "time" in telemetry:
                body["time"] = telemetry["time"]
        body.setdefault("time", self.clock.time())
        self.outbox.enqueue("telemetry", body, machine=self.machine)
        self._wake.set()

    def wake(self) -> None:
        self._wake.set()

    @property
    def connected(self) -> bool:
        return self._connected

    def close(self, timeout_s: float = 3.0) -> None:
        """Clean shutdown: offline state (retained), wait for its ack, disconnect. Twice is safe."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout_s + 2.0)
        self._thread = None
        self.outbox.close()

    # -- the link's thread ---------------------------------------------------------------
    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                if not self._connected:
                    if not self._connect():
                        delay = self._backoff.next_delay()
                        self._stop.wait(delay)
                        continue
                self._step()
            except Exception as exc:  # never let the link die; log and reconnect
                self._errors.error("loop", f"mqtt link error: {type(exc).__name__}: {exc}")
                self._drop_connection()
                self._stop.wait(self._backoff.next_delay())
        self._shutdown()

    def _new_client(self) -> mqtt.Client:
        v5 = self.cfg.protocol == "5"
        client_id = self.cfg.client_id or f"guidelube-{self.site}-{self.machine}"
        if v5:
            client = mqtt.Client(
                CallbackAPIVersion.VERSION2,
                client_id=client_id,
                protocol=MQTTProtocolVersion.MQTTv5,
                reconnect_on_failure=False,
            )
        else:
            client = mqtt.Client(
                CallbackAPIVersion.VERSION2,
                client_id=client_id,
                clean_session=True,
                protocol=MQTTProtocolVersion.MQTTv311,
                reconnect_on_failure=False,
            )
        # we resend from the outbox ourselves; paho's window only needs to fit ours
        client.max_inflight_messages_set(self.cfg.inflight_window)
        client.max_queued_messages_set(0)
        secure(client, self.cfg, self._password)
        client.will_set(
            topics.state(self.site, self.machine),
            json.dumps(self._offline_state("lost")),
            qos=1,
            retain=True,
            properties=self._json_props(PacketTypes.WILLMESSAGE),
        )
        client.on_connect = self._on_connect
        client.on_disconnect = self._on_disconnect
        client.on_publish = self._on_publish
        client.on_message = self._on_message
        return client

    def _connect(self) -> bool:
        host, port = self.cfg.broker_host, self.cfg.broker_port
        self._connack_failed = None
        client = self._new_client()
        try:
            if self.cfg.protocol == "5":
                props = Properties(PacketTypes.CONNECT)
                props.SessionExpiryInterval = 0
                client.connect(host, port, self.cfg.keepalive_s, clean_start=True, properties=props)
            else:
                client.connect(host, port, self.cfg.keepalive_s)
        except (OSError, ssl.SSLError, ValueError) as exc:
            self._errors.error("connect", f"mqtt: cannot connect to {host}:{port}: {exc}")
            return False
        self._client = client
        # wait for CONNACK (bounded): loop() processes it and calls _on_connect
        deadline = _time.monotonic() + 10.0
        while not self._connected and self._connack_failed is None:
            if self._stop.is_set() or _time.monotonic() > deadline:
                break
            rc = client.loop(timeout=0.1)
            if rc != MQTTErrorCode.MQTT_ERR_SUCCESS and not self._connected:
                self._connack_failed = self._connack_failed or f"connection closed ({rc.name})"
        if not self._connected and self._stop.is_set() and self._connack_failed is None:
            self._drop_connection()  # closing while waiting: not the broker's refusal
            return False
        if not self._connected:
            reason = self._connack_failed or "no CONNACK within 10 s"
            self._errors.error("connect", f"mqtt: broker {host}:{port} refused: {reason}")
            self._drop_connection()
            return False
        return True

    def _on_connect(
        self, client: mqtt.Client, userdata: Any, flags: Any, reason_code: Any, properties: Any
    ) -> None:
        if reason_code.is_failure:
            self._connack_failed = str(reason_code)
            return
        self._connected = True
        self.connects += 1
        self._backoff.reset()
        self._errors.clear(
            "connect", f"mqtt: connected to {self.cfg.broker_host}:{self.cfg.broker_port}"
        )
        self._inflight.clear()
        self._sent_upto = 0
        # Retained commands are refused (parse_command), which needs the retain flag as the
        # publisher set it. MQTT 5: retain-as-published keeps it on live delivery too (without
        # it the broker clears the flag, MQTT-3.3.1-9, and a retained command published
        # while we are connected would run once). MQTT 3.1.1 has no such option: the flag
        # is seen only on messages delivered from the broker's retained store (at every
        # subscribe), which are refused; docs/mqtt.md says what remains.
        if self.cfg.protocol == "5":
            client.subscribe(
                topics.command_filter(self.site, self.machine),
                options=SubscribeOptions(qos=1, retainAsPublished=True),
            )
        else:
            client.subscribe(topics.command_filter(self.site, self.machine), qos=1)
        with self._lock:
            self._state_dirty = True  # the online birth, at every connect
            self._announce_dirty = bool(self._announcements)

    def _on_disconnect(
        self, client: mqtt.Client, userdata: Any, flags: Any, reason_code: Any, properties: Any
    ) -> None:
        if self._connected and not self._stop.is_set():
            self._errors.error("disconnect", f"mqtt: connection lost: {reason_code}")
        self._connected = False

    def _drop_connection(self) -> None:
        self._flush_acks()  # what the broker acknowledged before the drop stays acknowledged
        client, self._client = self._client, None
        self._connected = False
        self._inflight.clear()
        self._replies.inflight.clear()
        self._sent_upto = 0
        if client is not None:
            try:
                client.disconnect()
            except Exception:  # already gone
                pass
            try:
                client.loop(timeout=0.01)
            except Exception:
                pass
            sock = client.socket()
            if sock is not None:
                try:
                    sock.close()
                except OSError:
                    pass

    def _step(self) -> None:
        client = self._client
        assert client is not None
        self._publish_state_if_dirty(client)
        self._replies.publish(client)
        published = self._drain(client)
        rc = client.loop(timeout=0.05)
        self._flush_acks()
        if rc != MQTTErrorCode.MQTT_ERR_SUCCESS or not self._connected:
            self._errors.error("disconnect", f"mqtt: connection lost ({rc.name})")
            self._drop_connection()
            return
        self._errors.clear("disconnect")
        self._errors.clear("loop")
        if not (published or self._more_pending or self._inflight or self._replies.inflight
                or self._wake.is_set()):
            # nothing to send or wait for: sleep until woken, but keep the loop (pings,
            # commands) alive
            self._wake.wait(0.05)
        self._wake.clear()

    # -- state ---------------------------------------------------------------------------
    def _online_state(self) -> dict[str, Any]:
        with self._lock:
            doc = dict(self._state_doc)
        doc.update(
            machine=self.machine,
            site=self.site,
            online=True,
            status="online",
            time=self.clock.time(),
        )
        doc.setdefault("software", __version__)
        return doc

    def _offline_state(self, reason: str) -> dict[str, Any]:
        with self._lock:
            keep: dict[str, Any] = {
                k: self._state_doc[k] for k in ("mode", "models") if k in self._state_doc
            }
        return dict(
            keep,
            machine=self.machine,
            site=self.site,
            online=False,
            status="offline",
            reason=reason,
            time=self.clock.time(),
            software=__version__,
        )

    def _publish_state_if_dirty(self, client: mqtt.Client) -> None:
        with self._lock:
            dirty, self._state_dirty = self._state_dirty, False
            announce, self._announce_dirty = self._announce_dirty, False
        if dirty:
            client.publish(
                topics.state(self.site, self.machine),
                json.dumps(self._online_state()),
                qos=1,
                retain=True,
                properties=self._json_props(),
            )
        if announce:
            # after the online state: Home Assistant finds the availability already there
            for topic, text in self._announcements:
                client.publish(topic, text, qos=1, retain=True, properties=self._json_props())

    def _json_props(
        self, packet: int = PacketTypes.PUBLISH, expiry_s: int | None = None
    ) -> Properties | None:
        return json_props(self.cfg.protocol, packet, expiry_s)

    # -- outbox --------------------------------------------------------------------------
    def _drain(self, client: mqtt.Client) -> int:
        """Hand the next rows to paho, up to the in-flight window; return how many."""
        room = self.cfg.inflight_window - len(self._inflight)
        if room <= 0:
            self._more_pending = True
            return 0
        published = 0
        rows = self.outbox.pending(limit=room, after_row_id=self._sent_upto)
        self._more_pending = len(rows) == room
        for row in rows:
            if not self._publish_row(client, row):
                break  # the connection is going down; the rest waits in order
            published += 1
        # the fill level is a SUM over the outbox: twice a second is often enough
        now = _time.monotonic()
        if now - self._fill_checked >= 0.5:
            self._fill_checked = now
            self.outbox.check_fill()
        return published

    def _flush_acks(self) -> None:
        if self._acked:
            ids, self._acked = self._acked, []
            self.outbox.ack_many(ids)

    def _publish_row(self, client: mqtt.Client, row: OutboxRow) -> bool:
        qos = self.cfg.telemetry_qos if row.kind == "telemetry" else self.cfg.qos
        expiry: int | None = None
        if row.kind == "telemetry":
            # a replayed message carries what is left of its lifetime (at least 1 s: a
            # recorder connected now still gets it; a session back later does not)
            age = max(0.0, self.clock.time() - row.time)
            expiry = max(1, round(self.cfg.telemetry_expiry_s - age))
        info = client.publish(
            topics.for_kind(self.site, self.machine, row.kind), row.payload, qos=qos,
            properties=self._json_props(expiry_s=expiry),
        )
        if info.rc != MQTTErrorCode.MQTT_ERR_SUCCESS:
            # not sent now (connection going down): left in the outbox, resent later
            self._errors.error("publish", f"mqtt: publish failed: {info.rc.name}")
            return False
        self._sent_upto = row.row_id
        if qos == 0:
            self.outbox.ack(row.row_id)  # nothing more will ever confirm it
        else:
            self._inflight[info.mid] = row.row_id
        return True

    def _on_publish(
        self, client: mqtt.Client, userdata: Any, mid: int, reason_code: Any, properties: Any
    ) -> None:
        self._replies.inflight.discard(mid)
        row_id = self._inflight.pop(mid, None)
        if row_id is None:
            return  # state or reply: nothing stored
        if getattr(reason_code, "is_failure", False):
            # the broker refused it (an ACL says no): keep it; it is retried next connect
            self._errors.error("puback", f"mqtt: broker refused an event: {reason_code}")
            return
        self._acked.append(row_id)

    def _fill_alarm(self, alarm: FillAlarm) -> None:
        percent = round(alarm.fraction * 100)
        message = (
            f"outbox {percent} % full (threshold {alarm.threshold:.0%})"
            if alarm.raised
            else f"outbox back below {alarm.threshold:.0%} ({percent} %)"
        )
        if self._on_alarm is not None:
            self._on_alarm(alarm.code, alarm.raised, message)
        else:
            self.outbox.enqueue(
                "alarm",
                {
                    "time": self.clock.time(),
                    "code": alarm.code,
                    "state": "raised" if alarm.raised else "cleared",
                    "severity": "critical" if alarm.threshold >= 1.0 else "warning",
                    "message": message,
                },
                machine=self.machine,
            )

    # -- commands ------------------------------------------------------------------------
    def _on_message(self, client: mqtt.Client, userdata: Any, msg: mqtt.MQTTMessage) -> None:
        try:
            self._replies.handle(msg)
        except Exception as exc:  # a hostile payload must never take the link down
            self._errors.error("message", f"mqtt: command handling failed: {type(exc).__name__}")

    # -- shutdown ------------------------------------------------------------------------
    def _shutdown(self) -> None:
        client = self._client
        if client is None or not self._connected:
            self._drop_connection()
            return
        try:
            self._replies.publish(client)
            info = client.publish(
                topics.state(self.site, self.machine),
                json.dumps(self._offline_state("shutdown")),
                qos=1,
                retain=True,
                properties=self._json_props(),
            )
            deadline = _time.monotonic() + 3.0
            while not info.is_published() and _time.monotonic() < deadline:
                if client.loop(timeout=0.05) != MQTTErrorCode.MQTT_ERR_SUCCESS:
                    break
            # a clean DISCONNECT: the broker drops the Last Will (the offline state is
            # already there, with the reason "shutdown")
            client.disconnect()
            client.loop(timeout=0.05)
        except Exception as exc:
            self._errors.error("shutdown", f"mqtt: shutdown: {type(exc).__name__}: {exc}")
        finally:
            self._drop_connection()
