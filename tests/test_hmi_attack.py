"""The web page attacked with requests issue 23 did not name (a real HmiServer on loopback,
as in test_hmi_security): request targets, Host and Content-Length variants, pipelining.
Each was a traceback in the log, a dropped connection or a request served past a check."""

from __future__ import annotations

import logging
import re
import socket
from pathlib import Path
from typing import Any

import pytest
from test_hmi_security import _fake_snapshot, _server


@pytest.fixture
def page(tmp_path: Path) -> Any:
    server, loop, port = _server(tmp_path)
    _fake_snapshot(server)
    yield server, loop, port
    loop.stop()
    server.close()


def _answered(out: bytes) -> bool:
    """`out` holds at least one whole response (its head and Content-Length bytes)."""
    end = out.find(b"\r\n\r\n")
    if end < 0:
        return False
    m = re.search(rb"(?im)^content-length: *(\d+)", out[:end])
    return m is not None and len(out) >= end + 4 + int(m.group(1))


def _exchange(port: int, data: bytes) -> bytes:
    """What the page sends back until it closes, or until it has answered and then says
    nothing for half a second (a kept-alive connection)."""
    with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
        s.sendall(data)
        out = b""
        try:
            while chunk := s.recv(65536):
                out += chunk
                if _answered(out):
                    s.settimeout(0.5)
        except TimeoutError:
            pass
        return out


H = b"Host: 127.0.0.1\r\n"


@pytest.mark.parametrize("head,status", [
    # "\xb2" (superscript two) passes str.isdigit(), int() refuses it: was a traceback and
    # a connection dropped without an answer
    (b"POST /login HTTP/1.1\r\n" + H + b"Content-Length: \xb2\r\n\r\nab", 400),
    (b"POST /login HTTP/1.1\r\n" + H + b"Content-Length: \xb9\xb9\r\n\r\n", 400),
    # 5000 digits: int() refuses more than 4300 (a ValueError, not a number over the limit)
    (b"POST /login HTTP/1.1\r\n" + H + b"Content-Length: " + b"1" * 5000 + b"\r\n\r\n", 413),
    (b"POST /login HTTP/1.1\r\n" + H + b"Content-Length: " + b"0" * 5000 + b"\r\n\r\n", 403),
], ids=["superscript-two", "superscript-one", "5000-digits", "5000-zeros"])
def test_a_content_length_of_odd_digits_is_answered_not_a_traceback(page, head, status,
                                                                    caplog):
    _, loop, port = page
    with caplog.at_level(logging.DEBUG, logger="guidelube.hmi"):
        out = _exchange(port, head)
    assert out.startswith(f"HTTP/1.1 {status}".encode()), out[:80]
    assert not [r for r in caplog.records if r.exc_info], "a traceback in the log"
    assert loop.calls == []


def test_an_empty_host_is_no_host_and_cannot_skip_the_host_check(page):
    # "Host:" with nothing was "" and skipped the 421 check (served /api/state)
    out = _exchange(page[2], b"GET /api/state HTTP/1.1\r\nHost:\r\n\r\n")
    assert out.startswith(b"HTTP/1.1 400") and b"alarm_codes" not in out


@pytest.mark.parametrize("host", ["[::1]evil.example", "[::1]:evil", "localhost:evil.example",
                                  "127.0.0.1:80:80", "[::1"])
def test_a_host_with_junk_after_the_name_gets_421(page, host):
    out = _exchange(page[2], f"GET /api/state HTTP/1.1\r\nHost: {host}\r\n\r\n".encode())
    assert out.startswith(b"HTTP/1.1 421"), (host, out[:40])
    assert b"\r\nConnection: close\r\n" in out  # and the connection is not kept


def test_an_absolute_form_target_naming_another_host_is_refused(page):
    # the authority in the target was ignored and /history served under Host 127.0.0.1
    for target in (b"http://evil.example/history", b"http://evil.example/api/state", b"*"):
        out = _exchange(page[2], b"GET " + target + b" HTTP/1.1\r\n" + H
                        + b"Connection: close\r\n\r\n")
        assert out.startswith(b"HTTP/1.1 400"), (target, out[:40])


def test_a_double_slash_path_is_a_path_not_a_host_nor_a_500(page, caplog):
    # urlsplit read "//[x/" as a netloc and raised "Invalid IPv6 URL": 500 and a traceback;
    # "//evil.example/history" was served as /history
    with caplog.at_level(logging.DEBUG, logger="guidelube.hmi"):
        for target in (b"//[x/", b"//evil.example/history", b"//[::1/login"):
            out = _exchange(page[2], b"GET " + target + b" HTTP/1.1\r\n" + H
                            + b"Connection: close\r\n\r\n")
            assert out.startswith(b"HTTP/1.1 404"), (target, out[:40])
    assert not [r for r in caplog.records if r.exc_info], "a traceback in the log"


def test_a_thousand_pipelined_requests_on_one_connection_are_all_answered(page, caplog):
    # each answer started the next request by recursion: RecursionError after about 330,
    # the rest unanswered and the connection cut
    n = 1000
    with caplog.at_level(logging.DEBUG, logger="guidelube.hmi"), \
            socket.create_connection(("127.0.0.1", page[2]), timeout=10) as s:
        s.sendall((b"GET /api/state HTTP/1.1\r\n" + H + b"\r\n") * (n - 1)
                  + b"GET /api/state HTTP/1.1\r\n" + H + b"Connection: close\r\n\r\n")
        data = b""
        while chunk := s.recv(1 << 20):
            data += chunk
    assert data.count(b"HTTP/1.1 200 OK\r\n") == n
    assert not [r for r in caplog.records if r.exc_info], "a traceback in the log"

