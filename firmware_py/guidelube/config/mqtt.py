"""[mqtt] section: broker, TLS, credentials, outbox budget, in-flight window, roll-out trust
(owned by the MQTT part). The site and machine names come from [machine]; the telemetry
period from [controller]. Without an [mqtt] section the box runs with no broker.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal
from urllib.parse import urlsplit

from pydantic import Field, SecretStr, model_validator
from pydantic_core import PydanticCustomError

from guidelube.config.base import Section
from guidelube.config.secrets import CREDENTIAL_NAME, resolve_secret


def _bad(message: str) -> PydanticCustomError:
    # a custom error type, so the one-line message is ours without pydantic's "Value error, "
    return PydanticCustomError("mqtt_config", message)


def masked_url(url: str) -> str:
    """`url` with everything that could be a secret replaced: the userinfo before the
    last "@" of the authority, and any query or fragment."""
    scheme, sep, rest = url.partition("://")
    if not sep:
        scheme, rest = "", url
    end = min((i for i in (rest.find("/"), rest.find("?"), rest.find("#")) if i >= 0),
              default=len(rest))
    authority, tail = rest[:end], rest[end:]
    if "@" in authority:
        authority = "***@" + authority.rpartition("@")[2]
    for mark in ("?", "#"):
        if mark in tail:
            tail = tail.split(mark, 1)[0] + mark + "***"
            break
    return f"{scheme}{sep}{authority}{tail}"


class MqttTlsConfig(Section):
    """TLS to the broker: the CA that signed the broker's certificate, and optionally the
    box's own client certificate and key (brokers that authenticate devices by certificate).
    """

    ca_file: str
    """PEM file of the CA that signed the broker's certificate."""
    cert_file: str | None = None
    """PEM file of the box's client certificate (with key_file)."""
    key_file: str | None = None
    """PEM file of the client certificate's private key (with cert_file)."""

    @model_validator(mode="after")
    def _pair(self) -> MqttTlsConfig:
        if (self.cert_file is None) != (self.key_file is None):
            raise _bad("cert_file and key_file must be given together")
        return self


class MqttConfig(Section):
    url: str | None = None
    """The broker as mqtt://host:1883 or mqtts://host:8883 (or give host and port)."""
    host: str = Field("localhost", min_length=1, max_length=253)
    """Broker host (when no url is given)."""
    port: int = Field(1883, ge=1, le=65535)
    """Broker port (when no url is given)."""
    protocol: Literal["5", "3.1.1"] = "5"
    """MQTT protocol version."""
    tls: MqttTlsConfig | None = None
    """TLS to the broker."""
    username: str | None = Field(None, min_length=1, max_length=256)
    """User name at the broker."""
    password: SecretStr | None = Field(None, max_length=1024)
    """Password at the broker (better: password_file or password_credential, so the config
    can be world-readable). Never printed: shown as **********."""
    password_file: str | None = None
    """A file holding the password (first line), relative to the config file."""
    password_credential: str | None = Field(None, pattern=CREDENTIAL_NAME)
    """The name of a systemd credential holding the password (first line): the unit's
    LoadCredential=NAME:FILE puts it in $CREDENTIALS_DIRECTORY/NAME."""
    client_id: str | None = Field(None, min_length=1, max_length=128)
    """MQTT client id; absent: guidelube-{site}-{machine}."""
    keepalive_s: int = Field(60, ge=5, le=3600)
    """MQTT keep-alive, s."""
    qos: Literal[1, 2] = 1
    """QoS of lube, alarm and rollout events (QoS 0 has no acknowledgement, and the outbox
    deletes a row only when the broker acknowledged it)."""
    telemetry_qos: Literal[0, 1] = 1
    """QoS of telemetry."""
    outbox_budget_bytes: int = Field(16 * 1024 * 1024, ge=4096, le=1024**3)
    """Most bytes of unsent messages kept; beyond it the oldest telemetry goes first."""
    inflight_window: int = Field(20, ge=1, le=1000)
    """Most messages published and not yet acknowledged."""
    reconnect_min_s: float = Field(1.0, gt=0, le=60)
    """First wait before reconnecting to the broker, s."""
    reconnect_max_s: float = Field(120.0, gt=0, le=3600)
    """Longest wait between reconnection attempts, s."""
    max_command_bytes: int = Field(1024 * 1024, ge=1024, le=16 * 1024 * 1024)
    """The largest command payload accepted, bytes; bigger ones get an error reply."""
    trust_store_dir: str | None = None
    """Directory of trusted Ed25519 public keys (*.pem) for signed model roll-out; absent:
    no fis-update is accepted."""
    rollout_dir: str = "/var/lib/guidelube/models"
    """Where rolled-out models and their state live."""
    trial_cycles: int = Field(5, ge=1, le=1000)
    """Pump cycles a rolled-out model runs on trial before it is committed."""
    telemetry_expiry_s: int = Field(3600, ge=1, le=604_800)
    """MQTT 5 message expiry of telemetry, s: a telemetry message replayed from the outbox
    after an outage carries what is left of it (the broker drops it for sessions that come
    back later than that); events never expire."""
    homeassistant_discovery: bool = False
    """Publish Home Assistant MQTT discovery messages (retained) for the main values."""
    homeassistant_prefix: str = Field(
        "homeassistant", min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_-]+$"
    )
    """Home Assistant's discovery prefix (its MQTT integration's setting)."""
    sparkplug: bool = False
    """Also speak Sparkplug B (Eclipse Sparkplug 3.0) beside the JSON topics: NBIRTH/NDATA/
    NDEATH of an edge node on its own connection (needs the `sparkplug` extra: protobuf)."""
    group_id: str | None = Field(None, min_length=1, max_length=64, pattern=r"^[^/#+]+$")
    """Sparkplug group id; absent: the site ([machine] site)."""
    edge_node_id: str | None = Field(None, min_length=1, max_length=64, pattern=r"^[^/#+]+$")
    """Sparkplug edge node id; absent: the machine id."""
    primary_host_id: str | None = Field(None, min_length=1, max_length=64,
                                        pattern=r"^[^/#+]+$")
    """Sparkplug primary host application: births only while its STATE says online."""
    homeassistant_commands: bool = False
    """With discovery: also a mode select and alarm-acknowledge and lube-now buttons, which
    send the box's own commands (the broker's ACL must let Home Assistant's user write
    guidelube/v1/+/+/cmd/#; docs/mqtt.md)."""

    @model_validator(mode="after")
    def _consistent(self) -> MqttConfig:
        if self.url is not None:
            if {"host", "port"} & self.model_fields_set:
                raise _bad("give url or host/port, not both")
            parts = urlsplit(self.url)
            shown = masked_url(self.url)
            if "@" in parts.netloc:
                # refused, not used: a secret in a URL ends up in every place a URL is
                # shown (config check --json, logs, status); the message never repeats it
                raise _bad(f'url "{shown}": no username or password in the url: give them'
                           " as [mqtt] username and password_file (or password_credential)")
            if parts.path not in ("", "/") or parts.query or parts.fragment:
                raise _bad(f'url "{shown}": nothing after host:port (no path, query or'
                           " fragment)")
            if parts.scheme not in ("mqtt", "mqtts") or not parts.hostname:
                raise _bad(f'url "{shown}" must look like mqtt://host:port or mqtts://host:port')
            try:
                parts.port  # noqa: B018 - raises ValueError on a bad port
            except ValueError:
                raise _bad(f'url "{shown}" has a bad port') from None
            if parts.scheme == "mqtts" and self.tls is None:
                raise _bad("an mqtts:// url needs a [mqtt.tls] section with ca_file")
        sources = [name for name in ("password", "password_file", "password_credential")
                   if getattr(self, name) is not None]
        if len(sources) > 1:
            raise _bad(f"give one of {', '.join(sources)}, not several")
        if sources and not self.username:
            raise _bad("a password needs a username")
        if self.reconnect_min_s > self.reconnect_max_s:
            raise _bad("reconnect_min_s must be <= reconnect_max_s")
        return self

    @property
    def broker_host(self) -> str:
        if self.url is not None:
            return urlsplit(self.url).hostname or self.host
        return self.host

    @property
    def broker_port(self) -> int:
        if self.url is not None:
            parts = urlsplit(self.url)
            return parts.port or (8883 if parts.scheme == "mqtts" else 1883)
        return self.port

    def resolve_password(self, base: Path | None = None) -> SecretStr | None:
        """The password: inline, from password_file (relative to `base`) or from the
        systemd credential password_credential."""
        return resolve_secret(
            "mqtt",
            "password",
            value=self.password,
            file=self.password_file,
            credential=self.password_credential,
            base=base,
        )
