"""Operator login for the web page: password check, sessions, CSRF tokens, rate limit.

- One operator password (guidelube.config.hmi: a file or a systemd credential), compared
  in constant time on SHA-256 digests; only the digest is kept in memory.
- Sessions live in memory only (a restart logs everyone out): a random 256-bit id in an
  HttpOnly, SameSite=Strict cookie (Secure under TLS), a CSRF token per session, an idle
  timeout, at most MAX_SESSIONS at once (the oldest is dropped). The id is new at every
  login, so a session id planted before the login is worth nothing after it.
- The login form carries a token of its own (an HMAC of a nonce and its time under a key
  made at start), so a page on another site cannot post a login either.
- A session is bound to the Host it logged in on: its cookie sent with another Host (a
  name rebound to the box, another name of it) is no session.
- Failed logins are counted per client address and in total, in a sliding minute (the way
  fail2ban and Home Assistant's ip_ban count): an address past its own limit is answered
  429, the right password too, until its minute has passed. Past the global ceiling
  (GLOBAL_FAILURES_PER_MINUTE) every address that has failed in that minute waits, but an
  address that has not failed may still try: one person cannot lock the operator out, and
  each fresh address an attacker brings gets one guess before it waits too. Both are
  logged when they start.
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import secrets
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

MAX_SESSIONS = 16
LOGIN_TOKEN_TTL_S = 600.0
GLOBAL_FAILURES_PER_MINUTE = 30
MAX_CLIENTS_TRACKED = 1024
COOKIE = "guidelube_session"

log = logging.getLogger("guidelube.hmi")


def _digest(text: str) -> bytes:
    return hashlib.sha256(text.encode("utf-8")).digest()


@dataclass
class Session:
    sid: str
    csrf: str
    last_seen: float
    created: float = field(default=0.0)
    host: str = ""  # the Host it logged in on; the cookie is worth nothing on another


class Auth:
    def __init__(
        self,
        password: str | None,
        *,
        idle_s: float,
        failures_per_minute: int,
        monotonic: Callable[[], float] = time.monotonic,
    ) -> None:
        self._password = _digest(password) if password else None
        self.idle_s = idle_s
        self.failures_per_minute = failures_per_minute
        self._now = monotonic
        self._lock = threading.Lock()
        self._sessions: dict[str, Session] = {}
        self._failures: dict[str, deque[float]] = {}
        self._all_failures: deque[float] = deque()
        self._ceiling_logged_at = -1e18  # when the global ceiling was last said in the log
        self._key = secrets.token_bytes(32)

    @property
    def enabled(self) -> bool:
        """False when no password is configured: nobody can log in."""
        return self._password is not None

    # -- the login form's own token ---------------------------------------------------
    def login_token(self) -> str:
        nonce = secrets.token_hex(8)
        stamp = f"{self._now():.0f}"
        mac = hmac.new(self._key, f"{nonce}.{stamp}".encode(), hashlib.sha256).hexdigest()
        return f"{nonce}.{stamp}.{mac}"

    def login_token_ok(self, token: str) -> bool:
        parts = token.split(".")
        if len(parts) != 3:
            return False
        nonce, stamp, mac = parts
        want = hmac.new(self._key, f"{nonce}.{stamp}".encode(), hashlib.sha256).hexdigest()
        if not hmac.compare_digest(want, mac):
            return False
        try:
            age = self._now() - float(stamp)
        except ValueError:
            return False
        return -5.0 <= age <= LOGIN_TOKEN_TTL_S

    # -- rate limit -------------------------------------------------------------------
    def _prune(self, q: deque[float], now: float) -> None:
        while q and now - q[0] >= 60.0:
            q.popleft()

    def retry_after_s(self, client: str) -> float:
        """Seconds until `client` may try again (0: it may now)."""
        now = self._now()
        with self._lock:
            mine = self._failures.get(client, deque())
            self._prune(mine, now)
            self._prune(self._all_failures, now)
            waits = []
            if len(mine) >= self.failures_per_minute:
                waits.append(60.0 - (now - mine[0]))
            if mine and len(self._all_failures) >= GLOBAL_FAILURES_PER_MINUTE:
                # the ceiling holds back only the addresses that have failed: an address
                # that has not may still log in (the operator at a tablet)
                # until the total falls below the ceiling or this address's failures
                # have all expired, whichever comes first
                total = self._all_failures
                below = 60.0 - (now - total[len(total) - GLOBAL_FAILURES_PER_MINUTE])
                waits.append(min(below, 60.0 - (now - mine[-1])))
            return max(waits, default=0.0)

    def _failed(self, client: str, now: float) -> None:
        q = self._failures.setdefault(client, deque())
        self._prune(q, now)
        q.append(now)
        self._prune(self._all_failures, now)
        self._all_failures.append(now)
        if len(q) == self.failures_per_minute:
            log.warning("web page: %d failed logins in a minute from %s: that address waits"
                        " until its minute has passed", len(q), client)
        if (len(self._all_failures) >= GLOBAL_FAILURES_PER_MINUTE
                and now - self._ceiling_logged_at >= 60.0):
            self._ceiling_logged_at = now
            log.warning("web page: %d failed logins in a minute (all addresses, %d of them):"
                        " every address that failed waits until its minute has passed; an"
                        " address that has not failed may still log in",
                        len(self._all_failures), len(self._failures))
        if len(self._failures) > MAX_CLIENTS_TRACKED:
            # bounded, whatever the number of addresses trying: first what has expired,
            # then the addresses whose last failure is the oldest, down to half (so the
            # sweep is rare)
            for k in list(self._failures):
                self._prune(self._failures[k], now)
                if not self._failures[k]:
                    del self._failures[k]
            keep = MAX_CLIENTS_TRACKED // 2
            if len(self._failures) > keep:
                by_age = sorted(self._failures, key=lambda k: self._failures[k][-1])
                for k in by_age[: len(by_age) - keep]:
                    del self._failures[k]

    # -- login, sessions --------------------------------------------------------------
    def login(self, client: str, password: str, old_sid: str | None = None,
              host: str = "") -> Session | None:
        """A new session for the right password; None (and one failure counted) otherwise.
        The caller checks retry_after_s first."""
        now = self._now()
        ok = self._password is not None and hmac.compare_digest(_digest(password),
                                                                self._password)
        with self._lock:
            if not ok:
                self._failed(client, now)
                return None
            if old_sid:
                self._sessions.pop(old_sid, None)
            s = Session(secrets.token_urlsafe(32), secrets.token_urlsafe(32), now, now, host)
            self._sessions[s.sid] = s
            while len(self._sessions) > MAX_SESSIONS:
                oldest = min(self._sessions.values(), key=lambda x: x.last_seen)
                del self._sessions[oldest.sid]
            return s

    def session(self, sid: str | None, host: str = "") -> Session | None:
        if not sid:
            return None
        now = self._now()
        with self._lock:
            s = self._sessions.get(sid)
            if s is None or not hmac.compare_digest(s.host, host):
                return None
            if now - s.last_seen > self.idle_s:
                del self._sessions[sid]
                return None
            s.last_seen = now
            return s

    def logout(self, sid: str | None) -> None:
        if sid:
            with self._lock:
                self._sessions.pop(sid, None)

    @staticmethod
    def csrf_ok(session: Session, token: str | None) -> bool:
        return bool(token) and hmac.compare_digest(session.csrf, str(token))
