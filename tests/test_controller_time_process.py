"""Issue 9, finding 2 on real processes: `guidelube run` on a scaled clock against the
simulator, with its wall clock shifted (`--clock-origin`) or stepped (`--clock-step`) as a
box without a real-time clock sees it (a stale boot time, then NTP). Durations run on the
monotonic clock, so none of this may change when the pump runs or for how long.

The simulator keeps the unshifted time and counts what the pump really did (starts, ON
seconds); the controller's records are read from its database."""

from __future__ import annotations

import sqlite3
import subprocess
import sys
import time

import pytest
from controller_support import sim_controller_data, toml_dumps
from guidelube.clock import ScaledClock
from guidelube.config import parse_config

pytest.importorskip("guidelube_tools.sim.server")
from guidelube_tools.sim.schedule import default_schedule  # noqa: E402
from guidelube_tools.sim.server import SimServer  # noqa: E402

SPEED = 50.0
POLL_S = 1.0
ON_S, OFF_S = 30.0, 300.0  # the pause outlasts a restart of the process (~2 s = 100 s)
MIN_OFF_S = 2.0
# scheduling jitter of two processes at x50: 0.1 s of wall time is 5 s of controller time
SLACK_S = 3 * POLL_S + MIN_OFF_S + 10.0


@pytest.fixture
def machine(tmp_path):
    origin = time.time()
    clock = ScaledClock(SPEED, origin)
    sim = SimServer(parse_config(sim_controller_data(tmp_path, 1)).io, clock=clock,
                    schedule=default_schedule(job_s=3600.0), initial_film=0.7)
    sim.start()
    cfg = tmp_path / "lathe.toml"
    cfg.write_text(toml_dumps(sim_controller_data(
        tmp_path, sim.port, controller={"poll_period_s": POLL_S, "mode": "ordinary"},
        control={"ordinary_on_s": ON_S, "ordinary_off_s": OFF_S},
        pump={"min_off_s": MIN_OFF_S, "max_on_s": 45.0})))
    try:
        yield sim, cfg, origin, tmp_path / "state.db"
    finally:
        sim.stop()


def _run(cfg, origin: float, duration_s: float, *, wall_shift_s: float = 0.0,
         steps: tuple[str, ...] = ()) -> subprocess.CompletedProcess:
    # a controller whose wall clock reads wall_shift_s off the simulator's: the scaled time
    # is origin + (t - origin) * SPEED, so the origin moves by shift / (1 - SPEED)
    o = origin + wall_shift_s / (1.0 - SPEED)
    proc = subprocess.run(
        [sys.executable, "-m", "guidelube.cli", "run", "--config", str(cfg), "--speed",
         str(SPEED), "--clock-origin", repr(o), "--duration", str(duration_s),
         *(f"--clock-step={s}" for s in steps)],
        capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return proc


def _cycles(db) -> list[tuple]:
    conn = sqlite3.connect(str(db))
    try:
        return conn.execute("SELECT cycle_no, started_at, ended_at, status, on_s FROM cycles"
                            " ORDER BY cycle_no").fetchall()
    finally:
        conn.close()


def test_restart_with_the_clock_a_day_behind_lubricates_on_schedule(machine):
    sim, cfg, origin, db = machine
    _run(cfg, origin, 60.0)  # cycle 1 pumped, its pause running when the box restarts
    first = _cycles(db)
    assert [c[3] for c in first] == ["completed"]
    # the box comes back with its wall clock a day behind (no RTC, NTP not there yet)
    _run(cfg, origin, 330.0, wall_shift_s=-86_400.0)
    cycles = _cycles(db)
    assert len(cycles) >= 2, "no lubrication after the restart a day behind"
    # cycle 2 began when cycle 1's pause ran out, on the monotonic clock; its wall stamp
    # is on the new, day-behind clock
    due = first[0][1] + ON_S + OFF_S - 86_400.0
    assert due - 1e-6 <= cycles[1][1] <= due + SLACK_S, (cycles[1][1] - due)
    assert sim.state()["pump_starts"] == len(cycles)


def test_a_step_back_of_an_hour_while_pumping_ends_the_pump_on_time(machine):
    sim, cfg, origin, db = machine
    proc = _run(cfg, origin, 60.0, steps=("12:-3600",))  # the pump runs from ~2 s to ~32 s
    cycles = _cycles(db)
    assert [c[3] for c in cycles] == ["completed"]
    st = sim.state()
    assert st["pump_starts"] == 1
    # the simulator times the relay by when the writes reach it: x50 makes 20 ms 1 s
    assert abs(st["pump_on_time_s"] - ON_S) <= SLACK_S
    # the record is the relay's confirmed ON time (not the plan), on the monotonic clock:
    # the step of an hour is in neither
    assert abs(cycles[0][4] - st["pump_on_time_s"]) <= 2 * POLL_S, (cycles, st)
    assert not sim.served()["pump_relay"]
    assert "wall clock stepped" in proc.stderr


def test_a_step_forward_of_an_hour_in_the_pause_does_not_skip_it(machine):
    sim, cfg, origin, db = machine
    proc = _run(cfg, origin, 140.0, steps=("60:3600",))  # inside the pause (32 s .. 152 s)
    assert sim.state()["pump_starts"] == 1, _cycles(db)
    assert [c[3] for c in _cycles(db)] == ["completed"]
    assert "wall clock stepped" in proc.stderr


def test_status_beside_a_running_controller_reads_without_writing_or_stalling_it(machine):
    """Finding 10: `guidelube status` opens the database read-only; run it again and again
    beside a running controller: every call answers, the controller never meets a lock
    (it would log 'database is locked' or die). The deterministic proof that status takes
    no lock is test_state_store.py::test_status_reads_while_the_controller_holds_its_write_
    transaction; this one is the same promise with the real processes."""
    import json
    import os

    sim, cfg, origin, db = machine
    proc = subprocess.Popen(
        [sys.executable, "-m", "guidelube.cli", "run", "--config", str(cfg), "--speed",
         str(SPEED), "--clock-origin", repr(origin), "--duration", "400"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    answers = 0
    try:
        while not db.exists() and proc.poll() is None:
            time.sleep(0.05)
        while proc.poll() is None and answers < 20:
            st = subprocess.run([sys.executable, "-m", "guidelube.cli", "status", "--db",
                                 str(db), "--json"], capture_output=True, text=True,
                                timeout=30)
            if st.returncode != 0 and "no schema version" in st.stderr:
                continue  # the controller is still creating the file
            assert st.returncode == 0, st.stderr
            assert "counters" in json.loads(st.stdout)
            answers += 1
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err[-2000:]
    assert answers >= 5
    assert "locked" not in err and "Traceback" not in err
    assert os.path.exists(db) and _cycles(db)
