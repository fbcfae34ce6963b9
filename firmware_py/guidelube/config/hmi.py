"""[hmi] section: the local web page (guidelube.hmi). Without an [hmi] section the box serves
no web page at all.

The operator password comes from a file (password_file, first line), a systemd credential
(password_credential: LoadCredential=NAME:/etc/... in the unit, read from
$CREDENTIALS_DIRECTORY) or, not recommended, inline (guidelube.config.secrets). Without one
the pages are read-only: nobody can log in, so nothing can be changed from the web.
"""

from __future__ import annotations

import ipaddress
import re
from pathlib import Path

from pydantic import Field, SecretStr, model_validator
from pydantic_core import PydanticCustomError

from guidelube.config.base import Section
from guidelube.config.secrets import CREDENTIAL_NAME, resolve_secret


def _bad(message: str) -> PydanticCustomError:
    return PydanticCustomError("hmi_config", message)


def split_listen(listen: str) -> tuple[str, int]:
    """"127.0.0.1:8080" / "[::1]:8080" / "localhost:8080" -> (host, port); ValueError."""
    host, sep, port_text = listen.rpartition(":")
    if not sep or not host or not port_text.isdigit():
        raise ValueError(f'listen = "{listen}": must be host:port, e.g. "127.0.0.1:8080"')
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    port = int(port_text)
    if not 0 <= port <= 65535:  # 0: a free port, named in the log (tests)
        raise ValueError(f'listen = "{listen}": port must be 0..65535')
    if host != "localhost":
        try:
            ipaddress.ip_address(host)
        except ValueError:
            raise ValueError(
                f'listen = "{listen}": host must be an IP address or localhost'
            ) from None
    return host, port


_SERVER_NAME = re.compile(r"(?i)[a-z0-9](?:[a-z0-9-]{0,61}[a-z0-9])?"
                          r"(?:\.[a-z0-9](?:[a-z0-9-]{0,61}[a-z0-9])?)*\.?")
LOOPBACK_NAMES = ("localhost", "127.0.0.1", "::1")


def is_loopback(host: str) -> bool:
    return host == "localhost" or ipaddress.ip_address(host).is_loopback


class HmiTlsConfig(Section):
    """HTTPS for the page: the box's certificate and its key (PEM)."""

    cert_file: str
    """PEM file of the page's certificate (relative to the config file)."""
    key_file: str
    """PEM file of the certificate's private key (relative to the config file)."""


class HmiConfig(Section):
    listen: str = "127.0.0.1:8080"
    """Address and port the page is served on. Loopback by default; another address puts
    the page on the plant network (see docs/hmi.md for the risk; use tls then)."""
    tls: HmiTlsConfig | None = None
    """Serve HTTPS with this certificate (the session cookie is then marked Secure)."""
    password: SecretStr | None = Field(None, max_length=1024)
    """The operator password (better: password_file or password_credential, so the config
    can be world-readable)."""
    password_file: str | None = None
    """A file holding the operator password (first line), relative to the config file."""
    password_credential: str | None = Field(None, pattern=CREDENTIAL_NAME)
    """Name of a systemd credential holding the operator password (first line): the unit's
    LoadCredential=NAME:FILE puts it in $CREDENTIALS_DIRECTORY/NAME."""
    session_idle_s: float = Field(1800.0, ge=60, le=86_400)
    """A login ends after this long without a request, s."""
    server_names: list[str] = Field(default_factory=list, max_length=16)
    """DNS names the page may be asked for (the Host header), beside the listen address
    (and localhost when listening on loopback); any other Host is answered 421."""
    max_clients: int = Field(64, ge=1, le=1024)
    """Connections open at once (all clients). A new one beyond it closes the oldest that
    has no request being worked on (an idle keep-alive or a request still arriving); 503
    only when every one has."""
    max_connections_per_client: int = Field(16, ge=1, le=1024)
    """Connections open at once from one address; beyond it the same rule, among its own."""
    worker_threads: int = Field(4, ge=1, le=32)
    """Threads for the requests that read the database or wait for the controller (the
    History page, logins, commands); the rest are answered by the connection thread."""
    request_timeout_s: float = Field(10.0, gt=0, le=120)
    """A request (headers and body) must arrive within this long from its first byte, s,
    or the connection is closed; the same time to take the response."""
    keep_alive_s: float = Field(15.0, gt=0, le=600)
    """An idle keep-alive connection is closed after this long without a request, s."""
    login_attempts_per_minute: int = Field(5, ge=1, le=100)
    """Failed logins allowed per client address per minute; then 429 until it passes."""

    @model_validator(mode="after")
    def _consistent(self) -> HmiConfig:
        try:
            split_listen(self.listen)
        except ValueError as exc:
            raise _bad(str(exc)) from None
        for name in self.server_names:
            if not _SERVER_NAME.fullmatch(name):
                raise _bad(f"server_names: {name!r} is not a DNS name (letters, digits, "
                           "'-' and '.')")
        sources = [name for name in ("password", "password_file", "password_credential")
                   if getattr(self, name) is not None]
        if len(sources) > 1:
            raise _bad(f"give one of {', '.join(sources)}, not several")
        return self

    @property
    def host(self) -> str:
        return split_listen(self.listen)[0]

    @property
    def port(self) -> int:
        return split_listen(self.listen)[1]

    def allowed_hosts(self) -> tuple[frozenset[str], bool]:
        """The host names a request's Host may carry (lower case, IPv6 without brackets),
        and whether any IP address is allowed too (a wildcard listen: the box's own
        addresses are not known here, and an address, unlike a name, cannot be rebound
        to another server by DNS)."""
        host = self.host.lower()
        names = {n.lower().rstrip(".") for n in self.server_names}
        wildcard = host in ("0.0.0.0", "::")
        if wildcard or is_loopback(host):
            names.update(LOOPBACK_NAMES)
        if not wildcard:
            names.add(host)
        return frozenset(names), wildcard

    def resolve_password(self, base: Path | None = None) -> str | None:
        """The operator password (None: no login possible); ConfigError when unreadable."""
        secret = resolve_secret("hmi", "password", value=self.password,
                                file=self.password_file, credential=self.password_credential,
                                base=base)
        return secret.get_secret_value() if secret is not None else None
