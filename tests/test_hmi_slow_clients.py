"""Hostile web clients cannot delay the control loop: `guidelube run` with [hmi] and [mqtt]
as a process against `guidelube sim`; while 50 connections are held open and another
client sends one byte per second, the loop's polls keep their period. The poll times are
the controller's own record: its telemetry, published once per poll (telemetry_period_s
below the poll period), with the time of the poll in it, on a real Mosquitto.

And 8 clients sending a byte a second (the request they never finish) do not starve the
others: every normal request is answered 200 within 2 s while they trickle.

And the page's failure is not the controller's: a port already taken leaves the controller
lubricating with the hmi_unavailable alarm raised."""

from __future__ import annotations

import socket
import sqlite3
import threading
import time
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip("guidelube_tools.sim.server")

from hmi_support import Rig, wait_until  # noqa: E402
from mqtt_helpers import Broker, Subscriber  # noqa: E402

POLL_S = 0.25
TOPIC = "guidelube/v1/test/lathe-1/telemetry"


def _poll_times(sub: Subscriber, since: float, until: float) -> list[float]:
    return sorted(t for m in sub.on("/telemetry") if since <= (t := m.json()["time"]) <= until)


def _gaps(times: list[float]) -> list[float]:
    return [b - a for a, b in zip(times, times[1:], strict=False)]


@pytest.mark.timeout(90)
def test_50_held_connections_and_a_one_byte_per_second_client_do_not_delay_the_polls(
        tmp_path: Path) -> None:
    broker = Broker(tmp_path / "broker")
    broker.start()
    sub = Subscriber(broker.port, [TOPIC]).start()
    rig = Rig(tmp_path, speed=1.0, poll_period_s=POLL_S,
              hmi={"max_clients": 8, "request_timeout_s": 2.0},
              mqtt={"host": "127.0.0.1", "port": broker.port},
              controller={"telemetry_period_s": 0.01})
    held: list[socket.socket] = []
    stop = threading.Event()
    try:
        rig.start()
        wait_until(lambda: len(sub.on("/telemetry")) >= 8, 20, "telemetry")
        calm_from = time.time()
        time.sleep(2.0)  # wall time: this test is about the wall clock
        attack_from = time.time()

        def trickle() -> None:
            s = socket.create_connection(("127.0.0.1", rig.hmi_port))
            for ch in b"GET /history HTTP/1.0\r\nHost: 127.0.0.1\r\nX-Slow: " + b"a" * 60:
                if stop.wait(1.0):
                    break
                try:
                    s.sendall(bytes([ch]))
                except OSError:  # dropped at its deadline: connect again, keep trickling
                    s.close()
                    s = socket.create_connection(("127.0.0.1", rig.hmi_port))
            s.close()

        slow = threading.Thread(target=trickle, daemon=True)
        slow.start()
        for _ in range(50):
            held.append(socket.create_connection(("127.0.0.1", rig.hmi_port)))
        time.sleep(5.0)  # two request deadlines: held connections dropped, the trickle too
        for s in held[:25]:
            s.close()
        held[:25] = [socket.create_connection(("127.0.0.1", rig.hmi_port)) for _ in range(25)]
        time.sleep(1.0)
        attack_to = time.time()
        stop.set()
        slow.join(5)
        for s in held:
            s.close()
        wait_until(lambda: _poll_times(sub, attack_to, attack_to + 10), 10, "telemetry after")
        calm = _poll_times(sub, calm_from, attack_from)
        attacked = _poll_times(sub, attack_from, attack_to)
        print(f"calm: {len(calm)} polls, max gap {max(_gaps(calm)):.3f} s; under attack: "
              f"{len(attacked)} polls, max gap {max(_gaps(attacked)):.3f} s "
              f"(period {POLL_S} s)")
        assert len(calm) >= 2.0 / POLL_S * 0.8
        assert len(attacked) >= (attack_to - attack_from) / POLL_S * 0.8
        # never delayed beyond one period: a gap of at most two periods
        assert max(_gaps(attacked)) <= 2 * POLL_S
        # and the page answers again once the clients are gone
        wait_until(lambda: rig.get("/api/state")[0] == 200, 10, "the page after the attack")
    finally:
        stop.set()
        for s in held:
            s.close()
        rig.stop()
        sub.stop()
        broker.stop()


@pytest.mark.timeout(90)
def test_8_clients_sending_a_byte_a_second_leave_api_state_answering_200_within_2_s(
        tmp_path: Path) -> None:
    import http.client

    rig = Rig(tmp_path, speed=1.0, poll_period_s=0.5)  # the default [hmi] limits
    stop = threading.Event()
    sent = [0] * 8

    def trickle(k: int) -> None:
        s = socket.create_connection(("127.0.0.1", rig.hmi_port))
        try:
            for ch in b"GET /api/state HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow: " + b"a" * 60:
                s.sendall(bytes([ch]))
                sent[k] += 1
                if stop.wait(1.0):
                    break
        except OSError:  # dropped at its deadline
            pass
        finally:
            s.close()

    slow = [threading.Thread(target=trickle, args=(k,), daemon=True) for k in range(8)]
    try:
        rig.start()
        for t in slow:
            t.start()
        wait_until(lambda: min(sent) >= 2, 10, "the 8 slow clients trickling")
        answered: list[tuple[int, float]] = []
        until = time.monotonic() + 8.0
        while time.monotonic() < until:
            conn = http.client.HTTPConnection("127.0.0.1", rig.hmi_port, timeout=2.0)
            t0 = time.monotonic()
            try:
                conn.request("GET", "/api/state")
                r = conn.getresponse()
                r.read()
                answered.append((r.status, time.monotonic() - t0))
            except OSError as exc:  # a timeout of 2 s: the very failure this test is about
                answered.append((0, time.monotonic() - t0))
                print("no answer:", exc)
            finally:
                conn.close()
            time.sleep(0.2)
        assert all(t.is_alive() for t in slow)  # the slow ones were trickling throughout
        print(f"{len(answered)} requests, slowest {max(d for _, d in answered):.3f} s")
        assert len(answered) >= 10
        assert [st for st, _ in answered] == [200] * len(answered)
        assert max(d for _, d in answered) < 2.0
    finally:
        stop.set()
        for t in slow:
            t.join(5)
        rig.stop()


def test_a_page_that_cannot_be_served_leaves_the_controller_lubricating(tmp_path: Path):
    taken = socket.socket()
    taken.bind(("127.0.0.1", 0))
    taken.listen(1)
    port = taken.getsockname()[1]
    rig = Rig(tmp_path, speed=20.0, poll_period_s=1.0, hmi={"listen": f"127.0.0.1:{port}"},
              control={"pause_s": 20.0, "ordinary_off_s": 20.0})
    try:
        rig.start(wait_for_page=False)
        db = Path(rig.tmp / "state.db")

        def facts() -> Any:
            conn = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
            try:
                alarm = conn.execute("SELECT message FROM alarms WHERE code = 'hmi_unavailable'"
                                     " AND cleared_at IS NULL").fetchone()
                done = conn.execute("SELECT COUNT(*) FROM cycles WHERE status = 'completed'"
                                    ).fetchone()[0]
            finally:
                conn.close()
            return alarm, done

        alarm, _ = wait_until(lambda: facts()[0] and facts(), 20, "the alarm")
        assert f"web page not served on 127.0.0.1:{port}" in alarm[0]
        wait_until(lambda: facts()[1] >= 2, 30, "two lubrication cycles")
        assert rig.run is not None and rig.run.poll() is None
        assert "web page not served" in rig.log()
    finally:
        rig.stop()
        taken.close()
