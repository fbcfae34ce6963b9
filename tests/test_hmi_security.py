"""The web page's security over real HTTP (an HmiServer on loopback, in this process, fed
by a real CommandQueue that a thread drains through the controller's one command path):
login, cookies, CSRF, cross-site refusal, rate limit, command validation, escaping,
bounded connections, TLS."""

from __future__ import annotations

import datetime
import html.parser
import http.client
import json
import re
import select
import socket
import ssl
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from guidelube.config import parse_config
from guidelube.controller.api import CommandQueue
from guidelube.controller.commands import run_command
from guidelube.errors import ConfigError
from guidelube.hmi import pages
from guidelube.hmi.server import make_hmi
from guidelube.mqtt.commands import CommandRefused, parse_command

PASSWORD = "correct horse"


class Loop:
    """Stands in for the control loop's command drain: the real queue, the real path."""

    def __init__(self, queue: CommandQueue) -> None:
        self.queue = queue
        self.calls: list[tuple[str, dict[str, Any]]] = []
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def handle_command(self, name: str, args: dict[str, Any]) -> dict[str, Any]:
        self.calls.append((name, args))
        return {"ok": True, "echo": args}

    def _run(self) -> None:
        while not self._stop.is_set():
            for cmd in self.queue.drain():
                run_command(self, cmd)
            time.sleep(0.01)

    def stop(self) -> None:
        self._stop.set()
        self._t.join(2)


def _server(tmp_path: Path, **hmi: Any) -> tuple[Any, Loop, int]:
    (tmp_path / "pw").write_text(PASSWORD + "\n")
    cfg = parse_config({"machine": {"machine_id": "lathe-1"},
                        "hmi": {"listen": "127.0.0.1:0", "password_file": str(tmp_path / "pw"),
                                **hmi},
                        "state": {"db_path": str(tmp_path / "state.db")}})
    queue = CommandQueue()
    problems: list[str] = []
    server = make_hmi(cfg, queue, db_path=tmp_path / "state.db", config_dir=tmp_path,
                      on_problem=problems.append)
    assert problems == []
    server.start()
    loop = Loop(queue)
    assert server.address is not None
    return server, loop, server.address[1]


@pytest.fixture
def hmi(tmp_path: Path) -> Any:
    server, loop, port = _server(tmp_path)
    yield server, loop, port
    loop.stop()
    server.close()


def request(port: int, method: str, path: str, body: bytes | None = None,
            headers: dict[str, str] | None = None, source: str = "127.0.0.1"
            ) -> tuple[int, dict[str, str], bytes]:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10,
                                      source_address=(source, 0))
    try:
        conn.request(method, path, body=body, headers=headers or {})
        r = conn.getresponse()
        return r.status, {k.lower(): v for k, v in r.getheaders()}, r.read()
    finally:
        conn.close()


def login_token(port: int) -> str:
    _, _, body = request(port, "GET", "/login")
    m = re.search(rb'name=token value="([^"]+)"', body)
    assert m, body
    return m.group(1).decode()


def log_in(port: int, password: str = PASSWORD, source: str = "127.0.0.1"
           ) -> tuple[int, dict[str, str]]:
    form = f"token={login_token(port)}&next=/actions&password={password}".encode()
    status, headers, _ = request(port, "POST", "/login", form,
                                 {"Content-Type": "application/x-www-form-urlencoded"}, source)
    return status, headers


def session(port: int) -> tuple[str, str]:
    status, headers = log_in(port)
    assert status == 303, status
    cookie = headers["set-cookie"].split(";")[0]
    _, _, page = request(port, "GET", "/actions", headers={"Cookie": cookie})
    m = re.search(rb'name=csrf value="([^"]+)"', page)
    assert m
    return cookie, m.group(1).decode()


def command(port: int, name: str, doc: Any, cookie: str | None, csrf: str | None,
            **headers: str) -> tuple[int, dict[str, Any]]:
    h = {"Content-Type": "application/json", **headers}
    if cookie:
        h["Cookie"] = cookie
    if csrf:
        h["X-CSRF-Token"] = csrf
    body = doc if isinstance(doc, bytes) else json.dumps(doc).encode()
    status, _, raw = request(port, "POST", f"/api/cmd/{name}", body, h)
    return status, json.loads(raw)


def test_session_cookie_is_httponly_samesite_strict_and_not_secure_without_tls(hmi):
    _, _, port = hmi
    status, headers = log_in(port)
    assert status == 303 and headers["location"] == "/actions"
    flags = [p.strip() for p in headers["set-cookie"].split(";")]
    assert "HttpOnly" in flags and "SameSite=Strict" in flags and "Path=/" in flags
    assert "Secure" not in flags


def test_every_page_forbids_framing_inline_script_and_caching(hmi):
    _, _, port = hmi
    for path in ("/", "/history", "/login", "/api/state"):
        _, headers, _ = request(port, "GET", path)
        assert "script-src 'self'" in headers["content-security-policy"]
        assert "frame-ancestors 'none'" in headers["content-security-policy"]
        assert headers["x-frame-options"] == "DENY"
        assert headers["cache-control"] == "no-store"


def test_a_command_needs_a_login_then_the_csrf_token_then_json(hmi):
    _, loop, port = hmi
    assert command(port, "mode", {"mode": "ordinary"}, None, None)[0] == 401
    cookie, csrf = session(port)
    assert command(port, "mode", {"mode": "ordinary"}, cookie, None)[0] == 403
    assert command(port, "mode", {"mode": "ordinary"}, cookie, "x" * 43)[0] == 403
    status, _, _ = request(port, "POST", "/api/cmd/mode", b"mode=ordinary",
                           {"Content-Type": "application/x-www-form-urlencoded",
                            "Cookie": cookie, "X-CSRF-Token": csrf})
    assert status == 415
    assert loop.calls == []
    status, reply = command(port, "mode", {"mode": "ordinary"}, cookie, csrf)
    assert status == 200 and reply == {"ok": True, "result": {"echo": {"mode": "ordinary"}}}
    assert loop.calls == [("mode", {"mode": "ordinary"})]


def test_a_post_from_another_origin_is_refused_even_with_cookie_and_token(hmi):
    _, loop, port = hmi
    cookie, csrf = session(port)
    for origin in ("http://127.0.0.1:1", "null", f"http://evil.example:{port}"):
        status, reply = command(port, "mode", {"mode": "shadow"}, cookie, csrf, Origin=origin)
        assert status == 403 and reply["error"] == "cross-site request refused"
    status, _ = command(port, "mode", {"mode": "shadow"}, cookie, csrf,
                        Origin=f"http://127.0.0.1:{port}")
    assert status == 200
    assert [c[0] for c in loop.calls] == ["mode"]


def test_commands_are_validated_exactly_as_the_mqtt_commands(hmi):
    _, loop, port = hmi
    cookie, csrf = session(port)
    cases: list[tuple[str, Any]] = [
        ("mode", {"mode": "fast"}), ("job", {"speed_rpm": "625", "doc_mm": 1, "feed_mm_rev": 1}),
        ("lube-now", {"seconds": 1e9}), ("nope", {}), ("mode", b"[1, 2]"), ("mode", b"\xff"),
        ("mode", {"mode": "smart", "machine": "another-lathe"}), ("alarm-ack", {"x": 1}),
    ]
    for name, doc in cases:
        payload = doc if isinstance(doc, bytes) else json.dumps(doc).encode()
        with pytest.raises(CommandRefused) as refused:
            parse_command(name, payload, machine="lathe-1", max_bytes=1024 * 1024)
        status, reply = command(port, name, doc, cookie, csrf)
        assert (status, reply) == (400, {"ok": False, "error": str(refused.value)}), name
    assert loop.calls == []


def test_login_attempts_are_rate_limited_per_client_address(hmi):
    _, _, port = hmi
    for _ in range(5):
        assert log_in(port, "wrong")[0] == 401
    status, headers = log_in(port)  # the right password, too soon
    assert status == 429 and "set-cookie" not in headers
    # another address is not locked out by this one's failures
    assert log_in(port, source="127.0.0.2")[0] == 303


def test_a_login_post_without_the_form_token_is_refused(hmi):
    _, _, port = hmi
    for token in ("", "abc.123.def", login_token(port)[:-2] + "00"):
        status, headers, _ = request(
            port, "POST", "/login", f"token={token}&password={PASSWORD}".encode(),
            {"Content-Type": "application/x-www-form-urlencoded"})
        assert status == 403 and "set-cookie" not in headers


def test_after_login_only_a_path_on_this_server_is_followed(hmi):
    _, _, port = hmi
    for nxt, want in (("//evil.example/x", "/"), ("https://evil.example", "/"),
                      ("/history", "/history"), ("/\\evil", "/"), ("/%09/evil.example", "/"),
                      ("/%0d%0aSet-Cookie:%20x=1", "/"), ("/commissioning", "/commissioning")):
        form = f"token={login_token(port)}&next={nxt}&password={PASSWORD}".encode()
        status, headers, _ = request(port, "POST", "/login", form,
                                     {"Content-Type": "application/x-www-form-urlencoded"})
        assert status == 303 and headers["location"] == want
        assert headers["set-cookie"].startswith("guidelube_session=")


def test_logout_ends_the_session(hmi):
    _, _, port = hmi
    cookie, csrf = session(port)
    status, headers, _ = request(port, "POST", "/logout", f"csrf={csrf}".encode(),
                                 {"Content-Type": "application/x-www-form-urlencoded",
                                  "Cookie": cookie})
    assert status == 303 and "Max-Age=0" in headers["set-cookie"]
    assert command(port, "mode", {"mode": "ordinary"}, cookie, csrf)[0] == 401


def test_without_a_password_nobody_can_log_in(tmp_path: Path):
    cfg = parse_config({"hmi": {"listen": "127.0.0.1:0"}})
    server = make_hmi(cfg, CommandQueue(), db_path=tmp_path / "db", config_dir=tmp_path,
                      on_problem=lambda p: None)
    server.start()
    try:
        port = server.address[1]
        _, _, body = request(port, "GET", "/login")
        assert b"read-only" in body
        for password in ("", "anything"):
            status, headers, page = request(
                port, "POST", "/login", f"token=x&password={password}".encode(),
                {"Content-Type": "application/x-www-form-urlencoded"})
            assert status == 403 and "set-cookie" not in headers and b"read-only" in page
    finally:
        server.close()


class _Elements(html.parser.HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.tags: list[tuple[str, dict[str, str | None]]] = []
        self.text: list[str] = []

    def handle_starttag(self, tag: str, attrs: Any) -> None:
        self.tags.append((tag, dict(attrs)))

    def handle_data(self, data: str) -> None:
        self.text.append(data)


def test_every_value_on_the_pages_is_escaped():
    evil = '<script>alert(1)</script><img src=x onerror=alert(2)>"\''
    snap = {
        "mode": evil, "effective_mode": evil, "phase": evil, "ticks": evil, "time": 1.0,
        "reasons": [evil], "fallback_reason": evil, "fault_reason": evil,
        "conditions": {"speed_rpm": 1.0}, "conditions_source": evil,
        "job": {"job_id": evil, "material": evil},
        "decision": {"mode": evil, "level": evil}, "level": evil, "margin": evil,
        "signals": {evil: {"value": 1.0, "unit": evil, "quality": evil, "detail": evil,
                           "raw": 2.0, "timestamp": 1.0}},
        "roles": {evil: evil}, "relay": {}, "pump_on": False,
    }
    alarms = [{"code": evil, "message": evil, "raised_at": 1.0, "acked_at": None}]
    cycles = [{"cycle_no": 1, "started_at": 1.0, "run_mode": evil, "mode": evil, "level": evil,
               "status": evil, "inputs": {"conditions": {evil: 1.0}}, "reasons": [evil]}]
    rows = [{"what": evil, "cycles": 1, "oil_ml": 1.0, "timer_ml": 2.0, "saving_pct": 50.0}]
    html_parts = [
        pages.now_fragment(snap, alarms), pages.actions_body(snap, alarms, evil, 30.0),
        pages.io_fragment(snap), pages.commissioning_body(snap, evil, 30.0, 1000),
        pages.history_body(rows, cycles, pages.chart_svg([(0.0, 1.0, True), (9.0, 2.0, False)],
                                                         [(5.0, 18.0)]), {}),
        pages.login_body(evil, evil, evil),
        pages.layout(evil, "/", "", machine=evil, logged_in=True, csrf=evil),
    ]
    for part in html_parts:
        p = _Elements()
        p.feed(part)
        for tag, attrs in p.tags:
            assert tag != "img"
            assert tag != "script" or attrs == {"src": "/static/app.js"}
            assert not [a for a in attrs if a.startswith("on")]
        # the hostile text is there, as text
        assert any(evil in t for t in p.text) or any(evil in str(v) for _, a in p.tags
                                                      for v in a.values())


def _fake_snapshot(server: Any) -> None:
    """A snapshot as the loop would publish one (the tests here run no controller)."""
    from types import MappingProxyType

    server.ctx.box._latest = MappingProxyType({"time": time.time(), "mode": "smart",
                                               "alarm_codes": [], "signals": {}})


def _closed_by_server(s: socket.socket, timeout_s: float = 5.0) -> bool:
    """True when the server closes `s` (after whatever answer it sends) within timeout_s."""
    s.settimeout(timeout_s)
    try:
        while s.recv(65536):
            pass
        return True
    except ConnectionResetError:
        return True
    except TimeoutError:
        return False


def test_held_connections_beyond_max_clients_make_room_for_a_new_request(tmp_path: Path):
    server, loop, port = _server(tmp_path, max_clients=2, request_timeout_s=30)
    _fake_snapshot(server)
    held = [socket.create_connection(("127.0.0.1", port)) for _ in range(2)]
    held[1].sendall(b"GET /api/state HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow: a")  # trickling
    kept: list[http.client.HTTPConnection] = []
    try:
        time.sleep(0.2)
        for _ in range(3):  # each new one closes the oldest held or idle one
            kept.append(http.client.HTTPConnection("127.0.0.1", port, timeout=10))
            kept[-1].request("GET", "/api/state")
            r = kept[-1].getresponse()
            assert r.status == 200 and r.read()
        assert _closed_by_server(held[0]) and _closed_by_server(held[1])
    finally:
        for s in held:
            s.close()
        for c in kept:
            c.close()
        loop.stop()
        server.close()


def test_one_address_holding_its_connections_cannot_take_another_address_s(tmp_path: Path):
    server, loop, port = _server(tmp_path, max_connections_per_client=3)
    _fake_snapshot(server)
    other = socket.create_connection(("127.0.0.1", port), source_address=("127.0.0.3", 0))
    hog = [socket.create_connection(("127.0.0.1", port), source_address=("127.0.0.2", 0))
           for _ in range(3)]
    try:
        time.sleep(0.2)
        # the hog's fourth closes the hog's oldest, not the other address's connection
        assert request(port, "GET", "/api/state", source="127.0.0.2")[0] == 200
        assert _closed_by_server(hog[0])
        other.sendall(b"GET /api/state HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
        other.settimeout(5)
        assert other.recv(12) == b"HTTP/1.1 200"
    finally:
        for s in [other, *hog]:
            s.close()
        loop.stop()
        server.close()


def test_keep_alive_serves_several_requests_on_one_connection_http_1_0_closes(hmi):
    server, _, port = hmi
    _fake_snapshot(server)
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    try:
        for path in ("/api/state", "/static/app.js", "/", "/api/state"):
            conn.request("GET", path)
            r = conn.getresponse()
            r.read()
            assert r.status == 200 and r.getheader("Connection") is None, path
        first = conn.sock
        conn.request("HEAD", "/api/state")
        r = conn.getresponse()
        assert r.status == 200 and int(r.getheader("Content-Length")) > 0 and r.read() == b""
        assert conn.sock is first  # the same connection all along
    finally:
        conn.close()
    s = socket.create_connection(("127.0.0.1", port))
    s.sendall(b"GET /api/state HTTP/1.0\r\n\r\n")
    s.settimeout(5)
    data = b""
    while chunk := s.recv(65536):
        data += chunk
    s.close()
    # answered in full (the FIN may come with the request or after it), then closed
    assert data.startswith(b"HTTP/1.1 200") and data.endswith(b'"alarms": []}')


@pytest.mark.parametrize("head,status", [
    (b"GET / HTTP/1.1\r\nX-Big: " + b"a" * 20000 + b"\r\n\r\n", 431),
    (b"POST /login HTTP/1.1\r\nHost: 127.0.0.1\r\nTransfer-Encoding: chunked\r\n\r\n", 411),
    (b"POST /login HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Length: 99999\r\n\r\n", 413),
    (b"GET / HTTP/1.1\r\nHost: a\r\nHost: 127.0.0.1\r\n\r\n", 400),
    (b"GET / HTTP/1.1\r\n\r\n", 400),
    (b"GET /\r\n\r\n", 400),
], ids=["header-too-large", "chunked", "body-too-large", "two-hosts", "no-host", "http-0.9"])
def test_malformed_requests_are_refused_before_a_handler_runs(hmi, head, status):
    _, loop, port = hmi
    with socket.create_connection(("127.0.0.1", port)) as s:
        s.sendall(head)
        s.settimeout(5)
        assert s.recv(12) == f"HTTP/1.1 {status}".encode()
        assert _closed_by_server(s)
    assert loop.calls == []


def test_a_host_the_page_is_not_served_under_gets_421_before_anything(tmp_path: Path):
    server, loop, port = _server(tmp_path, server_names=["lathe-7.plant.example"])
    _fake_snapshot(server)
    try:
        cookie, csrf = session(port)
        for host in ("evil.example", "evil.example:80", f"evil.example:{port}", "10.0.0.1",
                     "127.0.0.1.evil.example", "[::2]"):
            status, _, body = request(port, "GET", "/api/state", headers={"Host": host})
            assert status == 421, host
            assert b"alarm_codes" not in body
        # a DNS-rebound page posting with the operator's cookie: Host and Origin its own
        status, reply = command(port, "mode", {"mode": "ordinary"}, cookie, csrf,
                                Host="evil.example", Origin="http://evil.example")
        assert status == 421 and not reply["ok"]
        assert loop.calls == []
        for host in (f"127.0.0.1:{port}", "localhost", f"LOCALHOST:{port}", f"[::1]:{port}",
                     "lathe-7.plant.example:8080"):
            assert request(port, "GET", "/api/state", headers={"Host": host})[0] == 200, host
    finally:
        loop.stop()
        server.close()


def test_a_wildcard_listen_allows_its_addresses_and_the_server_names_only(tmp_path: Path):
    cfg = parse_config({"hmi": {"listen": "0.0.0.0:8080", "server_names": ["lathe-7"]}})
    hosts, any_ip = cfg.hmi.allowed_hosts()
    assert any_ip and "lathe-7" in hosts and "evil.example" not in hosts
    with pytest.raises(ConfigError, match=r"server_names: 'evil example' is not a DNS name"):
        parse_config({"hmi": {"server_names": ["evil example"]}}, "box.toml")


def test_the_session_cookie_is_bound_to_the_host_it_logged_in_on(hmi):
    server, loop, port = hmi
    cookie, csrf = session(port)  # http.client sends Host: 127.0.0.1:PORT
    assert command(port, "mode", {"mode": "shadow"}, cookie, csrf,
                   Host=f"localhost:{port}")[0] == 401
    _, _, page = request(port, "GET", "/actions", headers={"Cookie": cookie,
                                                           "Host": f"localhost:{port}"})
    assert b"csrf" not in page
    assert command(port, "mode", {"mode": "shadow"}, cookie, csrf)[0] == 200
    assert [c[0] for c in loop.calls] == ["mode"]


def test_30_failed_logins_from_other_addresses_leave_a_new_address_able_to_log_in(
        hmi, caplog):
    _, _, port = hmi
    caplog.set_level("WARNING", logger="guidelube.hmi")
    for i in range(30):  # six addresses, five failures each: every one at its own limit
        assert log_in(port, "wrong", source=f"127.0.0.{2 + i // 5}")[0] == 401
    # the ceiling holds back the addresses that failed, even with the right password...
    assert log_in(port, source="127.0.0.2")[0] == 429
    # ... but not an address that has not failed: the operator logs in
    status, headers = log_in(port, source="127.0.0.99")
    assert status == 303 and headers["set-cookie"].startswith("guidelube_session=")
    # a fresh address of the attacker gets one guess, then waits too
    assert log_in(port, "wrong", source="127.0.0.100")[0] == 401
    assert log_in(port, source="127.0.0.100")[0] == 429
    text = caplog.text
    assert "5 failed logins in a minute from 127.0.0.2: that address waits" in text
    assert "30 failed logins in a minute (all addresses, 6 of them)" in text
    assert text.count("failed login from") == 31


def test_the_global_ceiling_lifts_for_an_address_once_its_failures_expire():
    from guidelube.hmi.auth import GLOBAL_FAILURES_PER_MINUTE, Auth

    now = [0.0]
    auth = Auth("pw", idle_s=600, failures_per_minute=5, monotonic=lambda: now[0])
    assert auth.login("10.0.0.1", "wrong") is None
    now[0] = 30.0
    for i in range(GLOBAL_FAILURES_PER_MINUTE):
        assert auth.login(f"10.0.1.{i // 5}", "wrong") is None
    assert auth.retry_after_s("10.0.0.1") == pytest.approx(30.0)  # its one failure at t=0
    assert auth.retry_after_s("10.0.0.200") == 0.0
    now[0] = 60.0
    assert auth.retry_after_s("10.0.0.1") == 0.0
    assert auth.retry_after_s("10.0.1.0") > 0


def test_a_request_that_trickles_in_is_dropped_at_its_deadline(tmp_path: Path):
    server, loop, port = _server(tmp_path, request_timeout_s=1.0)
    try:
        s = socket.create_connection(("127.0.0.1", port))
        t0 = time.monotonic()
        trickle = iter(b"GET / HTTP/1.0\r\nHost: 127.0.0.1\r\nX-Slow: " + b"a" * 100)
        closed_after = None
        while time.monotonic() - t0 < 5:
            readable, _, _ = select.select([s], [], [], 0.2)  # one byte per 0.2 s
            if readable:
                assert s.recv(100) == b""  # closed, no answer to half a request
                closed_after = time.monotonic() - t0
                break
            s.sendall(bytes([next(trickle)]))
        s.close()
        assert closed_after is not None and 0.9 <= closed_after < 2.5
    finally:
        loop.stop()
        server.close()


def _self_signed(tmp: Path) -> tuple[Path, Path]:
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "localhost")])
    now = datetime.datetime.now(datetime.UTC)
    cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name)
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(days=1))
            .not_valid_after(now + datetime.timedelta(days=30))
            .add_extension(x509.SubjectAlternativeName([x509.DNSName("localhost")]), False)
            .sign(key, hashes.SHA256()))
    c, k = tmp / "cert.pem", tmp / "key.pem"
    c.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    k.write_bytes(key.private_bytes(serialization.Encoding.PEM,
                                    serialization.PrivateFormat.PKCS8,
                                    serialization.NoEncryption()))
    return c, k


def test_under_tls_the_session_cookie_is_secure(tmp_path: Path):
    cert, key = _self_signed(tmp_path)
    server, loop, port = _server(tmp_path, tls={"cert_file": cert.name, "key_file": key.name})
    try:
        ctx = ssl.create_default_context(cafile=str(cert))
        ctx.check_hostname = False

        def get(method: str, path: str, body: bytes | None = None,
                headers: dict[str, str] | None = None) -> Any:
            conn = http.client.HTTPSConnection("127.0.0.1", port, context=ctx, timeout=10)
            conn.request(method, path, body=body, headers=headers or {})
            r = conn.getresponse()
            out = (r.status, {k.lower(): v for k, v in r.getheaders()}, r.read())
            conn.close()
            return out

        _, _, page = get("GET", "/login")
        token = re.search(rb'name=token value="([^"]+)"', page).group(1).decode()
        status, headers, _ = get("POST", "/login", f"token={token}&password={PASSWORD}".encode(),
                                 {"Content-Type": "application/x-www-form-urlencoded",
                                  "Origin": f"https://127.0.0.1:{port}"})
        assert status == 303
        assert "Secure" in [p.strip() for p in headers["set-cookie"].split(";")]
    finally:
        loop.stop()
        server.close()


def test_hmi_config_refusals_are_one_line_and_name_the_key(tmp_path: Path, monkeypatch: Any):
    for bad, message in [
        ({"listen": "8080"}, 'listen = "8080": must be host:port'),
        ({"listen": "lathe.local:8080"}, "host must be an IP address or localhost"),
        ({"listen": "127.0.0.1:0x50"}, "must be host:port"),
        ({"password": "a", "password_file": "b"}, "give one of password, password_file"),
        ({"max_clients": 0}, "max_clients = 0: must be >= 1"),
        ({"colour": "red"}, "colour: unknown key"),
    ]:
        with pytest.raises(ConfigError, match=re.escape(message)) as err:
            parse_config({"hmi": bad}, "box.toml")
        assert "\n" not in str(err.value) and "box.toml [hmi]" in str(err.value)
    cfg = parse_config({"hmi": {"password_credential": "hmi-password"}})
    monkeypatch.delenv("CREDENTIALS_DIRECTORY", raising=False)
    with pytest.raises(ConfigError, match="CREDENTIALS_DIRECTORY"):
        cfg.hmi.resolve_password(tmp_path)
    (tmp_path / "hmi-password").write_text("from-systemd\n")
    monkeypatch.setenv("CREDENTIALS_DIRECTORY", str(tmp_path))
    assert cfg.hmi.resolve_password(tmp_path) == "from-systemd"
    assert parse_config({}).hmi is None


def test_the_failed_login_record_stays_bounded_whatever_the_number_of_addresses():
    from guidelube.hmi.auth import MAX_CLIENTS_TRACKED, Auth

    now = [0.0]
    auth = Auth("pw", idle_s=60, failures_per_minute=5, monotonic=lambda: now[0])
    for i in range(3 * MAX_CLIENTS_TRACKED):
        now[0] += 0.001
        assert auth.login(f"10.0.{i // 256}.{i % 256}", "wrong") is None
    assert len(auth._failures) <= MAX_CLIENTS_TRACKED + 1
    # the most recent failures are the ones kept
    assert auth._failures.get(f"10.0.{(3 * MAX_CLIENTS_TRACKED - 1) // 256}."
                              f"{(3 * MAX_CLIENTS_TRACKED - 1) % 256}")


def test_a_tls_handshake_that_trickles_in_is_dropped_at_its_deadline(tmp_path: Path):
    cert, key = _self_signed(tmp_path)
    server, loop, port = _server(tmp_path, request_timeout_s=1.0,
                                 tls={"cert_file": cert.name, "key_file": key.name})
    try:
        s = socket.create_connection(("127.0.0.1", port))
        s.sendall(b"\x16\x03\x01\x02\x00")  # a handshake record of 512 bytes is coming...
        t0 = time.monotonic()
        closed_after = None
        while time.monotonic() - t0 < 5:
            readable, _, _ = select.select([s], [], [], 0.2)  # ... one byte per 0.2 s
            if readable:
                try:
                    while s.recv(4096):  # an alert, perhaps, then the close
                        pass
                except ConnectionResetError:
                    pass
                closed_after = time.monotonic() - t0
                break
            s.sendall(b"\x00")
        s.close()
        assert closed_after is not None and 0.9 <= closed_after < 2.5
    finally:
        loop.stop()
        server.close()


# -- secrets never in URLs, nor in any output ---------------------------------------------

PLANTED = "hunter2-planted-7f3a"


@pytest.mark.parametrize("url", [
    f"mqtt://lathe:{PLANTED}@127.0.0.1:1883", f"mqtt://:{PLANTED}@127.0.0.1",
    f"mqtts://lathe:{PLANTED}@broker.plant:8883", f"mqtt://lathe:a@{PLANTED}@127.0.0.1:1883",
    f"mqtt://127.0.0.1:1883/?password={PLANTED}", f"mqtt://127.0.0.1:1883/#{PLANTED}",
    "mqtt://lathe@127.0.0.1:1883",
])
def test_userinfo_in_the_mqtt_url_is_refused_in_one_line_that_never_repeats_it(
        tmp_path: Path, url: str):
    import subprocess
    import sys

    cfg = tmp_path / "box.toml"
    cfg.write_text(f'[machine]\nmachine_id = "lathe-1"\n[mqtt]\nurl = "{url}"\n'
                   '[mqtt.tls]\nca_file = "ca.pem"\n' if url.startswith("mqtts")
                   else f'[machine]\nmachine_id = "lathe-1"\n[mqtt]\nurl = "{url}"\n')
    for argv in (["config", "check", str(cfg)], ["config", "check", "--json", str(cfg)],
                 ["run", "--config", str(cfg)]):
        r = subprocess.run([sys.executable, "-m", "guidelube.cli", *argv], capture_output=True,
                           text=True, timeout=60)
        assert r.returncode == 2, (argv, r.stdout, r.stderr)
        assert PLANTED not in r.stdout + r.stderr
        assert len(r.stderr.strip().splitlines()) == 1, r.stderr
        if "@" in url:
            assert ("box.toml [mqtt]: url \"" in r.stderr and "no username or password in "
                    "the url: give them as [mqtt] username and password_file (or "
                    "password_credential)" in r.stderr), r.stderr
        else:
            assert "nothing after host:port" in r.stderr, r.stderr


@pytest.mark.timeout(120)
def test_planted_passwords_are_in_no_output_of_config_check_status_the_page_or_the_log(
        tmp_path: Path):
    """The broker's password and the operator's, both inline in the config (the worst
    place for them), searched for in everything the box prints or serves."""
    import subprocess
    import sys

    pytest.importorskip("guidelube_tools.sim.server")
    from hmi_support import Rig
    from mqtt_helpers import Broker

    operator = "operator-planted-9c1d"
    broker = Broker(tmp_path / "broker")
    broker.start()
    rig = Rig(tmp_path, speed=10.0, poll_period_s=0.5,
              mqtt={"host": "127.0.0.1", "port": broker.port, "username": "lathe-1",
                    "password": PLANTED})
    del rig.hmi["password_file"]
    rig.hmi["password"] = operator
    outputs: dict[str, bytes] = {}
    try:
        rig.start()
        port = rig.hmi_port
        _, _, page = request(port, "GET", "/login")
        token = re.search(rb'name=token value="([^"]+)"', page).group(1).decode()
        status, headers, _ = request(
            port, "POST", "/login", f"token={token}&next=/actions&password={operator}".encode(),
            {"Content-Type": "application/x-www-form-urlencoded"})
        assert status == 303
        cookie = headers["set-cookie"].split(";")[0]
        for path in ("/", "/now/fragment", "/api/state", "/history", "/actions",
                     "/commissioning", "/commissioning/fragment", "/login", "/nope"):
            status, headers, body = request(port, "GET", path, headers={"Cookie": cookie})
            assert status in (200, 404), path
            outputs[path] = body + json.dumps(headers).encode()
        for argv in (["config", "check", str(rig.config)],
                     ["config", "check", "--json", str(rig.config)],
                     ["status", "--config", str(rig.config)],
                     ["status", "--config", str(rig.config), "--json"]):
            r = subprocess.run([sys.executable, "-m", "guidelube.cli", *argv],
                               capture_output=True, timeout=60)
            assert r.returncode == 0, (argv, r.stderr)
            outputs[" ".join(argv[:2])] = r.stdout + r.stderr
    finally:
        rig.stop()
        broker.stop()
    outputs["the controller's log"] = rig.log().encode()
    assert b'"password": "**********"' in outputs["config check"]
    for where, text in outputs.items():
        for secret in (PLANTED, operator):
            assert secret.encode() not in text, f"{secret} in {where}"


def test_a_request_followed_by_a_half_close_is_answered_then_closed(hmi):
    server, _, port = hmi
    _fake_snapshot(server)
    with socket.create_connection(("127.0.0.1", port)) as s:
        s.sendall(b"GET /api/state HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
        s.shutdown(socket.SHUT_WR)  # printf ... | nc
        s.settimeout(5)
        data = b""
        while chunk := s.recv(65536):
            data += chunk
    # answered in full (the FIN may come with the request or after it), then closed
    assert data.startswith(b"HTTP/1.1 200") and data.endswith(b'"alarms": []}')


def test_the_switch_interval_is_the_process_s_own_again_after_the_last_server_closes(
        tmp_path: Path):
    import sys

    before = sys.getswitchinterval()
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    a, loop_a, _ = _server(tmp_path / "a")
    b, loop_b, _ = _server(tmp_path / "b")
    try:
        assert sys.getswitchinterval() <= 0.0005
        a.close()
        assert sys.getswitchinterval() <= 0.0005  # b still serves
    finally:
        loop_a.stop()
        loop_b.stop()
        a.close()  # idempotent: not counted twice
        b.close()
    assert sys.getswitchinterval() == before
