"""`guidelube run` as a real process with an [mqtt] section, against the simulator (in
this process, on the same scaled clock) and a real Mosquitto: killed with -9 50 times at
random moments (pump on and off, at the pump's stop while the cycle's event is committed
and published, right after an event reached the broker) and restarted, its lube events
reach the broker exactly as the state database recorded the cycles (no loss, seq without
gaps, duplicates identical), the broker announces each death with the Last Will, a model
pushed with `guidelube fleet push-fis` is staged by the running box, and SIGTERM leaves
the state offline with reason shutdown. Start-up readiness (sd_notify READY) and the
database facts come from the controller's own kill test, tests/test_controller_kill.py."""

from __future__ import annotations

import json
import os
import random
import signal
import socket
import sqlite3
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
from controller_support import sim_controller_data, toml_dumps
from guidelube.cli import main
from guidelube.clock import ScaledClock
from guidelube.config import parse_config
from guidelube.core.resolution import LUBE_DECIMALS
from guidelube.signing import generate_keypair
from mqtt_helpers import Broker, Subscriber
from test_controller_kill import _db_facts, _drain, _ready

pytest.importorskip("guidelube_tools.sim.server")
from guidelube_tools.sim.schedule import default_schedule  # noqa: E402
from guidelube_tools.sim.server import SimServer  # noqa: E402

SPEED = 20.0
PAUSE_S = 20.0
# 50 kills in the default run; GUIDELUBE_LONG=1 (the opt-in soak, benchmarks/soak_long.py)
# makes it 250, GUIDELUBE_TEST_KILLS any number
KILLS = int(os.environ.get("GUIDELUBE_TEST_KILLS",
                           "250" if os.environ.get("GUIDELUBE_LONG") == "1" else "50"))
BASE = "guidelube/v1/test/lathe-1"
MODEL = (
    Path(__file__).resolve().parents[1]
    / "firmware_py"
    / "guidelube"
    / "models"
    / "friction_default.json"
)


def states(sub: Subscriber) -> list[dict[str, Any]]:
    return [m.json() for m in sub.on(f"{BASE}/state")]


def db_cycles(db: Path) -> list[tuple[int, float]]:
    conn = sqlite3.connect(str(db))
    try:
        return conn.execute(
            "SELECT cycle_no, oil_ml FROM cycles WHERE status != 'pumping' ORDER BY cycle_no"
        ).fetchall()
    finally:
        conn.close()


def outbox_rows(db: Path) -> int:
    """Lube events not yet acknowledged by the broker (-1: no outbox yet)."""
    conn = sqlite3.connect(str(db))
    try:
        return int(conn.execute("SELECT COUNT(*) FROM outbox WHERE kind = 'lube'").fetchone()[0])
    except sqlite3.OperationalError:
        return -1
    finally:
        conn.close()


@pytest.mark.timeout(240)
def test_run_process_killed_and_restarted_loses_no_event_and_takes_a_pushed_model(
    tmp_path: Path, capsys: Any
) -> None:
    broker = Broker(tmp_path / "broker")
    broker.start()
    origin = time.time()
    clock = ScaledClock(SPEED, origin)
    sim = SimServer(
        parse_config(sim_controller_data(tmp_path, 1)).io,
        clock=clock,
        schedule=default_schedule(job_s=300.0),
        initial_film=0.7,
    )
    sim.start()
    key, pub = generate_keypair(tmp_path / "keys", "signing")
    trust = tmp_path / "trust"
    trust.mkdir()
    (trust / "signing.pem").write_bytes(pub.read_bytes())
    mqtt = {
        "host": "127.0.0.1",
        "port": broker.port,
        "reconnect_min_s": 0.05,
        "reconnect_max_s": 0.2,
        "trust_store_dir": str(trust),
        "rollout_dir": str(tmp_path / "rollout"),
        "trial_cycles": 1,
    }
    data = sim_controller_data(
        tmp_path,
        sim.port,
        control={"pause_s": PAUSE_S, "ordinary_off_s": PAUSE_S},
        pump={"min_off_s": 0.0},
        controller={"poll_period_s": 0.5},
        mqtt=mqtt,
    )
    cfg_path = tmp_path / "controller.toml"
    cfg_path.write_text(toml_dumps(data))
    db = Path(data["state"]["db_path"])
    sub = Subscriber(broker.port, [f"{BASE}/#"]).start()
    log = (tmp_path / "controller.log").open("w")
    cmd = [
        sys.executable,
        "-m",
        "guidelube.cli",
        "run",
        "--config",
        str(cfg_path),
        "--speed",
        str(SPEED),
        "--clock-origin",
        repr(origin),
    ]
    notify_path = str(tmp_path / "notify.sock")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(notify_path)
    sock.settimeout(0.05)
    env = dict(os.environ, NOTIFY_SOCKET=notify_path, WATCHDOG_USEC="60000000")
    rng = random.Random(11)
    proc = None
    kills_on = kills_off = kills_in_flight = 0
    moments: dict[str, int] = {}
    last_total = (0.0, 0)
    startup_s: list[float] = []
    t_start = time.monotonic()
    try:
        for k in range(KILLS):
            online_before = sum(s["status"] == "online" for s in states(sub))
            proc = subprocess.Popen(cmd, stdout=log, stderr=log, env=env)
            t0 = time.monotonic()
            _ready(sock, proc)
            # the Last Will is only registered by CONNECT: wait for the birth that follows it
            sub.wait_for(
                lambda ms, n=online_before: sum(s["status"] == "online" for s in states(sub)) > n,
                timeout_s=30,
            )
            startup_s.append(time.monotonic() - t0)
            lube_before = len(sub.on("event/lube"))
            moment = ("after-event", "pump-on", "pump-stop", "random")[k % 4]
            if moment == "after-event":
                # an event went out: its PUBACK, the outbox delete and the next one race the kill
                sub.wait_for(lambda ms, n=lube_before: len(sub.on("event/lube")) > n, timeout_s=30)
                time.sleep(rng.uniform(0.0, 0.1))
            elif moment == "pump-on":
                end = time.monotonic() + 5.0
                while not sim.served()["pump_relay"] and time.monotonic() < end:
                    time.sleep(0.01)
                time.sleep(rng.uniform(0.0, 0.3))
            elif moment == "pump-stop":
                # the pump's stop closes the cycle and commits its event to the outbox in one
                # transaction, then the link publishes it and deletes it on the PUBACK: kill
                # while the event sits in the outbox (WAL: reading never blocks the box)
                end = time.monotonic() + 5.0
                while not sim.served()["pump_relay"] and time.monotonic() < end:
                    time.sleep(0.01)
                off_at = None
                while time.monotonic() < end and outbox_rows(db) <= 0:
                    if sim.served()["pump_relay"]:
                        off_at = None
                    elif off_at is None:
                        off_at = time.monotonic()
                    elif time.monotonic() - off_at > 0.3:
                        break  # missed it: the event came and went
                    time.sleep(0.001)
            else:
                time.sleep(rng.uniform(0.05, 1.5))
            pumping = bool(sim.served()["pump_relay"])
            in_flight = outbox_rows(db) > 0
            lost_before = sum(s.get("reason") == "lost" for s in states(sub))
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(10)
            proc = None
            _drain(sock)
            kills_on += pumping
            kills_off += not pumping
            kills_in_flight += in_flight
            moments[moment] = moments.get(moment, 0) + 1
            sub.wait_for(
                lambda ms, n=lost_before: sum(s.get("reason") == "lost" for s in states(sub)) > n
            )
            f = _db_facts(db)
            # counters never go backwards across a kill
            assert f["total"][0] >= last_total[0] - 1e-9 and f["total"][1] >= last_total[1]
            last_total = f["total"]
        kill_loop_s = time.monotonic() - t_start
        # a last run: it drains what the killed ones left, and takes a model from the fleet
        online_before = sum(s["status"] == "online" for s in states(sub))
        proc = subprocess.Popen(cmd, stdout=log, stderr=log, env=env)
        # its birth follows its SUBSCRIBE: after it, a command is delivered
        sub.wait_for(
            lambda ms, n=online_before: sum(s["status"] == "online" for s in states(sub)) > n,
            timeout_s=30,
        )
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and (outbox_rows(db) != 0 or not db_cycles(db)):
            time.sleep(0.1)
        code = main(
            [
                "fleet",
                "push-fis",
                str(MODEL),
                "--broker",
                f"mqtt://127.0.0.1:{broker.port}",
                "--key",
                str(key),
                "--version",
                "1",
                "--machine-type",
                "okuma-lb15-ii",
                "--machine",
                "lathe-1",
                "--json",
            ]
        )
        pushed = json.loads(capsys.readouterr().out)
        assert code == 0 and pushed["results"][0]["ok"] is True, pushed
        sub.wait_for(
            lambda ms: any(m.json().get("action") == "activated" for m in sub.on("event/rollout")),
            timeout_s=60,
        )
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(20) == 0
        proc = None
        sub.wait_for(lambda ms: states(sub)[-1].get("reason") == "shutdown")
    finally:
        if proc is not None:
            proc.kill()
            proc.wait(10)
        log.close()
        sock.close()
        sub.stop()
        sim.stop()
        broker.stop()

    cycles = db_cycles(db)
    print(
        f"{KILLS} kills in {kill_loop_s:.1f} s; start-up to online: mean "
        f"{sum(startup_s) / len(startup_s):.2f} s, max {max(startup_s):.2f} s; kills with pump "
        f"on {kills_on}, off {kills_off}; with a lube event unacknowledged in the outbox "
        f"{kills_in_flight}; by moment {moments}; {len(cycles)} cycles"
    )
    assert kills_on >= KILLS // 5 and kills_off >= KILLS // 5, (kills_on, kills_off)
    # the kills landed among events: each "after-event" kill waited for a new cycle
    assert len(cycles) >= KILLS // 4
    nos = [c[0] for c in _db_facts(db)["cycles"]]
    assert nos == list(range(1, len(nos) + 1))  # no cycle number lost or doubled
    got: dict[int, list[dict[str, Any]]] = {}
    kinds: dict[int, str] = {}
    for m in sub.messages:
        if "/event/" in m.topic:  # lube, alarm and rollout events share one sequence
            body = m.json()
            got.setdefault(body["seq"], []).append(body)
            kinds[body["seq"]] = m.topic.rsplit("/", 1)[1]
    assert sorted(got) == list(range(1, len(got) + 1))  # no gap
    for copies in got.values():
        assert len({json.dumps(c, sort_keys=True) for c in copies}) == 1  # duplicates identical
    print(f"events {len(got)}, delivered more than once {sum(len(c) > 1 for c in got.values())}")
    by_cycle = {c[0]["cycle_no"]: c[0]["oil_ml"] for s, c in got.items() if kinds[s] == "lube"}
    # every recorded cycle on the broker, nothing else; its oil as the event carries it
    # (the relay's confirmed ON time, at the payload's 0.01 ml: core/resolution.py)
    recorded = dict(cycles)
    assert sorted(by_cycle) == sorted(recorded)
    for no, oil in recorded.items():
        assert by_cycle[no] == pytest.approx(oil, abs=0.5 * 10 ** -LUBE_DECIMALS["oil_ml"] + 1e-9)
