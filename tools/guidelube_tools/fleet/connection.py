"""A paho-mqtt 2.x connection for the fleet tool, from --broker/--username/... options.

The fleet tool is a short-lived client: it connects, subscribes, waits for CONNACK and
SUBACK (so that a refused login or an ACL denial is an error, not an empty report), and
runs paho's own network thread.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import paho.mqtt.client as mqtt
from guidelube.errors import GuidelubeError, InputError
from paho.mqtt.enums import CallbackAPIVersion, MQTTProtocolVersion
from paho.mqtt.packettypes import PacketTypes
from paho.mqtt.properties import Properties


@dataclass(frozen=True)
class BrokerOptions:
    url: str = "mqtt://127.0.0.1:1883"
    username: str | None = None
    password: str | None = None
    ca_file: str | None = None
    cert_file: str | None = None
    key_file: str | None = None
    client_id: str = ""

    @classmethod
    def from_args(cls, args: Any) -> BrokerOptions:
        password = args.password
        if args.password_file:
            try:
                lines = Path(args.password_file).read_text("utf-8").splitlines()
            except OSError as exc:
                raise InputError(f"--password-file {args.password_file}: {exc.strerror}") from None
            password = lines[0] if lines else ""
        return cls(
            url=args.broker,
            username=args.username,
            password=password,
            ca_file=args.ca_file,
            cert_file=args.cert_file,
            key_file=args.key_file,
        )

    def host_port(self) -> tuple[str, int, bool]:
        parts = urlsplit(self.url)
        if parts.scheme not in ("mqtt", "mqtts") or not parts.hostname:
            raise InputError(
                f"--broker {self.url}: must look like mqtt://host:port or mqtts://host:port"
            )
        try:
            port = parts.port
        except ValueError:
            raise InputError(f"--broker {self.url}: bad port") from None
        tls = parts.scheme == "mqtts"
        return parts.hostname, port or (8883 if tls else 1883), tls


MessageHandler = Callable[[mqtt.MQTTMessage], None]
# with_generation=True: also the number of the connection the message came on
GenerationHandler = Callable[[mqtt.MQTTMessage, int], None]


class FleetClient:
    """Connect, subscribe, get messages on paho's thread; `close()` at the end."""

    def __init__(
        self,
        opts: BrokerOptions,
        on_message: MessageHandler | GenerationHandler | None = None,
        *,
        clean_start: bool = True,
        session_expiry_s: int = 0,
        manual_ack: bool = False,
        receive_maximum: int | None = None,
        with_generation: bool = False,
    ) -> None:
        self.opts = opts
        self._on_message = on_message
        self._with_generation = with_generation
        # paho reconnects by itself; each lost connection starts a new generation, and a
        # message is acknowledged only on the connection it came on (see ack())
        self.generation = 0
        self._ack_lock = threading.RLock()
        self._subscriptions: list[tuple[str, int]] = []
        self._connected = threading.Event()
        self._failure: str | None = None
        self._suback = threading.Event()
        self._suback_codes: list[Any] = []
        self._client = mqtt.Client(
            CallbackAPIVersion.VERSION2,
            client_id=opts.client_id,
            protocol=MQTTProtocolVersion.MQTTv5,
            manual_ack=manual_ack,
        )
        host, port, tls = opts.host_port()
        if tls or opts.ca_file:
            if not opts.ca_file:
                raise InputError("an mqtts:// broker needs --ca-file")
            self._client.tls_set(
                ca_certs=opts.ca_file, certfile=opts.cert_file, keyfile=opts.key_file
            )
        if opts.username:
            self._client.username_pw_set(opts.username, opts.password)
        self._client.on_connect = self._connect_cb
        self._client.on_message = self._message_cb
        self._client.on_subscribe = self._subscribe_cb
        self._client.on_disconnect = self._disconnect_cb
        props = Properties(PacketTypes.CONNECT)
        props.SessionExpiryInterval = session_expiry_s
        if receive_maximum is not None:
            # how many unacknowledged QoS 1 messages the broker may send us at once
            props.ReceiveMaximum = receive_maximum
        try:
            self._client.connect(host, port, 30, clean_start=clean_start, properties=props)
        except (OSError, ValueError) as exc:
            raise GuidelubeError(f"cannot connect to {opts.url}: {exc}") from None
        self._client.loop_start()
        if not self._connected.wait(10) or self._failure:
            self.close()
            raise GuidelubeError(
                f"broker {opts.url} refused the connection: {self._failure or 'no answer in 10 s'}"
            )

    def _connect_cb(self, c: Any, u: Any, flags: Any, rc: Any, props: Any) -> None:
        if rc.is_failure:
            self._failure = str(rc)
        elif self._connected.is_set() and not getattr(flags, "session_present", False):
            # paho reconnected to a broker that no longer holds our session (restarted
            # without saving it): without subscribing again we would hear nothing, and say
            # nothing about it
            for topic, qos in self._subscriptions:
                self._client.subscribe(topic, qos=qos)
        self._connected.set()

    def _disconnect_cb(self, c: Any, u: Any, flags: Any, rc: Any, props: Any) -> None:
        with self._ack_lock:
            self.generation += 1

    def _subscribe_cb(self, c: Any, u: Any, mid: Any, codes: Any, props: Any) -> None:
        self._suback_codes = list(codes)
        self._suback.set()

    def _message_cb(self, c: Any, u: Any, msg: mqtt.MQTTMessage) -> None:
        if self._on_message is None:
            return
        if self._with_generation:
            self._on_message(msg, self.generation)  # type: ignore[call-arg]
        else:
            self._on_message(msg)  # type: ignore[call-arg]

    def subscribe(self, topic: str, qos: int = 1) -> None:
        self._suback.clear()
        self._client.subscribe(topic, qos=qos)
        if not self._suback.wait(10):
            raise GuidelubeError(f"broker did not confirm the subscription to {topic}")
        bad = [c for c in self._suback_codes if getattr(c, "is_failure", False)]
        if bad:
            raise GuidelubeError(f"broker refused the subscription to {topic}: {bad[0]}")
        self._subscriptions.append((topic, qos))

    def ack(self, mid: int, qos: int, generation: int | None = None) -> bool:
        """Acknowledge a message received with manual_ack (after it was stored); False, and
        nothing sent, for a message of an earlier connection: its packet id means nothing
        on this one (a broker that kept the session sends the message again, with that id,
        and its copy is acknowledged when stored; one that lost the session may have given
        the id to a message not stored yet)."""
        with self._ack_lock:
            if generation is not None and generation != self.generation:
                return False
            self._client.ack(mid, qos)
            return True

    def publish(
        self,
        topic: str,
        payload: dict[str, Any] | bytes,
        *,
        response_topic: str | None = None,
        correlation: bytes | None = None,
        timeout_s: float = 10.0,
    ) -> None:
        props = None
        if response_topic or correlation:
            props = Properties(PacketTypes.PUBLISH)
            if response_topic:
                props.ResponseTopic = response_topic
            if correlation:
                props.CorrelationData = correlation
        data = payload if isinstance(payload, bytes) else json.dumps(payload).encode()
        info = self._client.publish(topic, data, qos=1, properties=props)
        deadline = time.monotonic() + timeout_s
        while not info.is_published():
            if time.monotonic() > deadline:
                raise GuidelubeError(f"broker did not acknowledge the publish to {topic}")
            time.sleep(0.01)

    def close(self) -> None:
        try:
            self._client.disconnect()
        finally:
            self._client.loop_stop()
