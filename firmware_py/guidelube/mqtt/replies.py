"""Commands in and replies out on the MQTT link (`cmd/{name}` -> `reply/{name}`).

`CommandReplies` owns the command side of the link: it parses an incoming command (the
one command contract, guidelube.mqtt.commands), hands it to the controller's queue (or a
handler), and keeps the replies waiting for the link's thread in a bounded queue, with the
replies paho has in flight and the count dropped under a flood. Every paho call is the
link thread's: `publish(client)` is called from it.
"""

from __future__ import annotations

import json
import queue
import threading
from typing import Any, Protocol

import paho.mqtt.client as mqtt
from paho.mqtt.enums import MQTTErrorCode
from paho.mqtt.packettypes import PacketTypes
from paho.mqtt.properties import Properties

from guidelube.clock import Clock
from guidelube.config.mqtt import MqttConfig
from guidelube.controller.api import Command, CommandHandler, CommandQueue
from guidelube.mqtt import topics
from guidelube.mqtt.commands import CommandRefused, parse_command, run_command

# replies waiting for the link thread, at most (issue 21: bounded memory under floods)
MAX_PENDING_REPLIES = 100


class ErrorLog(Protocol):
    """A repeating error logged once until it changes or clears (link.OnceLog)."""

    def error(self, key: str, message: str) -> None: ...
    def clear(self, key: str, message: str | None = None) -> None: ...


def json_props(protocol: str, packet: int = PacketTypes.PUBLISH,
               expiry_s: int | None = None) -> Properties | None:
    """MQTT 5: every payload is JSON (content type, payload format indicator 1 = UTF-8),
    so any MQTT 5 tool decodes it without guessing; MQTT 3.1.1 has no properties."""
    if protocol != "5":
        return None
    props = Properties(packet)
    props.ContentType = "application/json"
    props.PayloadFormatIndicator = 1
    if expiry_s is not None:
        props.MessageExpiryInterval = expiry_s
    return props


class CommandReplies:
    def __init__(self, cfg: MqttConfig, *, site: str, machine: str, clock: Clock,
                 errors: ErrorLog, wake: threading.Event,
                 commands: CommandQueue | None, handler: CommandHandler | None) -> None:
        self.cfg = cfg
        self.site, self.machine = site, machine
        self.clock = clock
        self._errors = errors
        self._wake = wake
        self._commands = commands
        self._handler = handler
        # bounded: a flood of commands (1000/s, accepted or refused) costs at most this
        # many waiting replies; past it a reply is dropped and counted (the command was
        # refused as busy or already answered; the flood's sender learns nothing new)
        self._waiting: queue.Queue[tuple[str, dict[str, Any], Properties | None, str | None]] = (
            queue.Queue(maxsize=MAX_PENDING_REPLIES)
        )
        self.dropped = 0
        # replies handed to paho and not yet acknowledged: at most the inflight window, so
        # paho's own queue (unbounded: max_queued_messages 0, for the outbox) never grows
        self.inflight: set[int] = set()

    def handle(self, msg: mqtt.MQTTMessage) -> None:
        parsed = topics.parse(msg.topic)
        if parsed is None or parsed.kind != "cmd" or parsed.name is None:
            return
        if parsed.site != self.site or parsed.machine != self.machine:
            return  # not our subscription; the broker should not have sent it
        name = parsed.name
        props = getattr(msg, "properties", None)
        response_topic = getattr(props, "ResponseTopic", None) if props is not None else None
        correlation = getattr(props, "CorrelationData", None) if props is not None else None
        request_id: str | None = None
        try:
            args = parse_command(
                name,
                bytes(msg.payload),
                machine=self.machine,
                max_bytes=self.cfg.max_command_bytes,
                retained=bool(msg.retain),
            )
            request_id = args.get("request_id")
        except CommandRefused as exc:
            self.queue(name, {"ok": False, "error": str(exc)}, correlation, response_topic)
            return

        def reply(body: dict[str, Any]) -> None:
            self.queue(name, dict(body, request_id=request_id), correlation, response_topic)

        command = Command(
            name=name,
            args=args,
            reply=reply,
            correlation=correlation.hex() if isinstance(correlation, bytes) else None,
        )
        if self._commands is not None:
            if not self._commands.put(command):
                reply({"ok": False, "error": "busy: too many commands waiting; nothing changed"})
        elif self._handler is not None:
            run_command(self._handler, command)
        else:
            reply({"ok": False, "error": "this box accepts no commands"})

    def queue(
        self,
        name: str,
        body: dict[str, Any],
        correlation: bytes | None,
        response_topic: str | None,
    ) -> None:
        doc = {k: v for k, v in body.items() if v is not None}
        doc.update(command=name, machine=self.machine, time=self.clock.time())
        doc.setdefault("ok", False)
        props = json_props(self.cfg.protocol)
        if props is not None and correlation is not None:
            props.CorrelationData = correlation
        try:
            self._waiting.put_nowait((name, doc, props, response_topic))
        except queue.Full:
            self.dropped += 1
            self._errors.error("replies", "mqtt: commands arrive faster than replies can be "
                               f"sent: replies dropped (more than {MAX_PENDING_REPLIES} "
                               "waiting)")
        self._wake.set()

    def publish(self, client: mqtt.Client) -> None:
        """Hand waiting replies to paho, at most the in-flight window (the link thread)."""
        while len(self.inflight) < self.cfg.inflight_window:
            try:
                name, doc, props, response_topic = self._waiting.get_nowait()
            except queue.Empty:
                if not self.inflight:
                    self._errors.clear("replies")
                return
            # always reply/{name}; also the MQTT 5 response topic when the request named
            # another one (the broker's ACL decides whether this box may publish there)
            text = json.dumps(doc, default=str)
            own = topics.reply(self.site, self.machine, name)
            targets = [own]
            if response_topic and response_topic != own:
                targets.append(response_topic)
            for topic in targets:
                try:
                    info = client.publish(topic, text, qos=1, properties=props)
                    if info.rc == MQTTErrorCode.MQTT_ERR_SUCCESS:
                        self.inflight.add(info.mid)
                except (ValueError, TypeError) as exc:
                    self._errors.error("reply", f"mqtt: cannot publish a reply on {topic!r}: {exc}")

