"""kill -9 of `guidelube run` at random moments, 50 times, pump on and off: after each
restart the relay is OFF until the schedule says otherwise, counters stay consistent and
never go backwards, and no cycle is lost or doubled. The controller is a real process on a
scaled clock (x20) talking Modbus TCP to the simulator, which runs in this test process on
the same scaled clock, with a short pause so that a cycle lasts seconds."""

from __future__ import annotations

import os
import random
import signal
import socket
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest
from controller_support import sim_controller_data, toml_dumps
from guidelube.clock import ScaledClock
from guidelube.config import parse_config

pytest.importorskip("guidelube_tools.sim.server")
from guidelube_tools.sim.schedule import default_schedule  # noqa: E402
from guidelube_tools.sim.server import SimServer  # noqa: E402

SPEED = 20.0
# 50 kills in the default run; GUIDELUBE_LONG=1 (the opt-in soak, benchmarks/soak_long.py)
# makes it 250, GUIDELUBE_TEST_KILLS any number
KILLS = int(os.environ.get("GUIDELUBE_TEST_KILLS",
                           "250" if os.environ.get("GUIDELUBE_LONG") == "1" else "50"))
PAUSE_S = 20.0


def _ready(sock: socket.socket, proc: subprocess.Popen, timeout_s: float = 20.0) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if proc.poll() is not None:
            raise AssertionError(f"controller exited early with {proc.returncode}")
        try:
            msg = sock.recv(4096)
        except TimeoutError:
            continue
        if msg.startswith(b"READY=1"):
            return
    raise AssertionError("controller never became ready")


def _drain(sock: socket.socket) -> None:
    try:
        while sock.recv(4096):
            pass
    except (TimeoutError, BlockingIOError):
        pass


def _db_facts(db: Path) -> dict:
    if not db.exists():
        return {"cycles": [], "total": (0.0, 0), "per_mode": 0.0}
    conn = sqlite3.connect(str(db))
    if not conn.execute("SELECT 1 FROM sqlite_master WHERE name = 'counters'").fetchone():
        conn.close()
        return {"cycles": [], "total": (0.0, 0), "per_mode": 0.0}
    try:
        cycles = conn.execute(
            "SELECT cycle_no, started_at, status, pri_s, on_s, oil_ml FROM cycles "
            "ORDER BY cycle_no").fetchall()
        total = conn.execute(
            "SELECT oil_ml, cycles FROM counters WHERE scope='total'").fetchone()
        per_mode = conn.execute(
            "SELECT COALESCE(SUM(oil_ml), 0) FROM counters WHERE scope='mode'").fetchone()[0]
    finally:
        conn.close()
    return {"cycles": cycles, "total": total or (0.0, 0), "per_mode": per_mode}


@pytest.mark.timeout(240)
def test_kill_9_at_random_moments_never_loses_doubles_or_rewinds(tmp_path):
    origin = time.time()
    clock = ScaledClock(SPEED, origin)
    data = sim_controller_data(tmp_path, 1)
    sim = SimServer(parse_config(data).io, clock=clock,
                    schedule=default_schedule(job_s=300.0), initial_film=0.7)
    sim.start()
    notify_path = str(tmp_path / "notify.sock")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(notify_path)
    sock.settimeout(0.05)
    data = sim_controller_data(
        tmp_path, sim.port,
        control={"pause_s": PAUSE_S, "ordinary_off_s": PAUSE_S},
        pump={"min_off_s": 0.0},
        controller={"poll_period_s": 0.5})
    cfg_path = tmp_path / "controller.toml"
    cfg_path.write_text(toml_dumps(data))
    db = tmp_path / "state.db"
    env = dict(os.environ, NOTIFY_SOCKET=notify_path, WATCHDOG_USEC="60000000")
    rng = random.Random(5)
    log = (tmp_path / "controller.log").open("w")
    kills_on = kills_off = 0
    last_total = (0.0, 0)
    starts_before = 0
    startup_s: list[float] = []
    proc = None
    try:
        for k in range(KILLS):
            proc = subprocess.Popen(
                [sys.executable, "-m", "guidelube.cli", "run", "--config", str(cfg_path),
                 "--speed", str(SPEED), "--clock-origin", repr(origin)],
                stdout=log, stderr=log, env=env)
            t0 = time.monotonic()
            if k % 3 == 0:
                # during start-up: imports, opening the database, the relay's first write
                time.sleep(rng.uniform(0.2, 1.2))
                early = True
            else:
                _ready(sock, proc)
                startup_s.append(time.monotonic() - t0)
                early = False
                # start-up has switched the relay OFF before anything else, even when the
                # killed process left it ON and the restored cycle is still pumping (the
                # first tick after READY may already have resumed that phase: then the
                # relay went OFF and ON again, a new pump start)
                assert sim.served()["pump_relay"] is False or \
                    sim.state()["pump_starts"] > starts_before, f"restart {k}: relay ON at ready"
            if early:
                pass
            elif k % 3 == 1:
                # every other kill lands while the pump runs: wait for it, then a bit more
                end = time.monotonic() + 3.0
                while not sim.served()["pump_relay"] and time.monotonic() < end:
                    time.sleep(0.02)
                time.sleep(rng.uniform(0.0, 0.4))
            else:
                time.sleep(rng.uniform(0.05, 1.0))
            pumping = bool(sim.served()["pump_relay"])
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
            proc = None
            starts_before = sim.state()["pump_starts"]
            _drain(sock)
            kills_on += pumping
            kills_off += not pumping
            f = _db_facts(db)
            # counters never go backwards
            assert f["total"][0] >= last_total[0] - 1e-9 and f["total"][1] >= last_total[1]
            last_total = f["total"]
        # a last clean run to let the open cycle finish
        proc = subprocess.Popen(
            [sys.executable, "-m", "guidelube.cli", "run", "--config", str(cfg_path),
             "--speed", str(SPEED), "--clock-origin", repr(origin), "--duration", "40"],
            stdout=log, stderr=log, env=env)
        assert proc.wait(timeout=60) == 0
        proc = None
    finally:
        if proc is not None:
            proc.kill()
            proc.wait()
        sock.close()
        sim.stop()
        log.close()
    assert not sim.served()["pump_relay"]
    print(f"start-up to READY: mean {sum(startup_s) / len(startup_s):.2f} s, "
          f"max {max(startup_s):.2f} s; kills with pump on {kills_on}, off {kills_off}")
    assert kills_on >= 10 and kills_off >= 10, (kills_on, kills_off)
    f = _db_facts(db)
    cycles = f["cycles"]
    nos = [c[0] for c in cycles]
    assert nos == list(range(1, len(nos) + 1)), "a cycle number was lost or doubled"
    # only the last cycle may be open (the clean run's SIGTERM-free end left it to resume)
    assert all(c[2] != "pumping" for c in cycles[:-1])
    closed = [c for c in cycles if c[2] != "pumping"]
    assert f["total"][1] == len(closed)
    assert f["total"][0] == pytest.approx(sum(c[5] for c in closed))
    assert f["per_mode"] == pytest.approx(f["total"][0])
    # never pumped twice: each cycle starts after the previous one's pump time and pause;
    # after a phase a kill cut short (recorded with what the relay did, `aborted`) the
    # pause is the delivered fraction of it (no full pause after oil that never came)
    for a, b in zip(closed, closed[1:], strict=False):
        pri_s, on_s = a[3], a[4]
        share = 1.0 if a[2] == "completed" else min(1.0, on_s / pri_s)
        assert b[1] >= a[1] + min(on_s, pri_s) + PAUSE_S * share - 1e-6, (a, b)
    assert len(cycles) >= 10
    conn = sqlite3.connect(str(db))
    codes = {r[0] for r in conn.execute("SELECT code FROM alarms")}
    conn.close()
    assert "cycle_record_repaired" not in codes and "state_reset" not in codes
    assert "pressure_not_reached" not in codes  # a resumed fragment is not a pump failure
