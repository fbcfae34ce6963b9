"""Issue 21 as processes: `guidelube sim` and `guidelube run` on one scaled clock, Modbus
over loopback (tests/safety_process_support.py). Each test is one of the issue's findings,
reproduced as the user met it, and the rule that now holds for it."""

from __future__ import annotations

import random
import time

import pytest
from safety_process_support import Run, Sim, wait_for, write_config

pytest.importorskip("guidelube_tools.sim.server")


@pytest.fixture
def origin() -> float:
    return time.time()


@pytest.mark.parametrize("damage", ["garbage", "truncated"])
def test_run_on_a_damaged_state_file_keeps_running_on_the_timer_with_the_alarm_on(
        tmp_path, origin, damage):
    """Finding 2: `run` exited 2 on a state file it could not open, for ever under
    Restart=always. Now: the damaged file is moved aside (kept), the controller runs on an
    in-memory state, lubricates on the maker's timer and holds the alarm output ON."""
    db = tmp_path / "state.db"
    if damage == "garbage":
        db.write_bytes(random.Random(21).randbytes(48 * 1024))
    else:
        from guidelube.state import StateStore

        s = StateStore(db)
        for k in range(300):
            s.raise_alarm(f"a{k}", "x" * 200, float(k))
        s.conn.execute("PRAGMA wal_checkpoint(TRUNCATE)")
        s.close()
        with db.open("r+b") as f:
            f.truncate(db.stat().st_size // 2)
    original = db.read_bytes()
    sim = Sim(origin)
    run = None
    try:
        cfg = write_config(tmp_path, sim.port, control={"ordinary_on_s": 10.0,
                                                        "ordinary_off_s": 60.0})
        run = Run(cfg, origin)
        # the alarm output comes on at the first polls, the pump runs on the timer
        st = wait_for(sim, lambda s: s["values"]["alarm_output"], machine_s=600.0, run=run)
        st = wait_for(sim, lambda s: s["pump_starts"] >= 2, machine_s=200.0, run=run)
        assert st["values"]["alarm_output"] is True
        assert st["pump_on_time_s"] >= 8.0  # one timer phase of 10 s (jitter of the x20 clock)
        assert run.proc.poll() is None, "the controller exited"
        rc, err = run.stop()
    finally:
        if run is not None:
            run.stop()
        sim.stop()
    assert rc == 0, err[-2000:]
    assert "Traceback" not in err
    assert "storage_error" in err or "in-memory state" in err, err[-2000:]
    aside = [p for p in tmp_path.glob("state.db.damaged-*")
             if not p.name.endswith(("-wal", "-shm"))]
    assert len(aside) == 1 and aside[0].read_bytes() == original


def test_an_alarm_raised_before_a_restart_clears_within_polls_of_its_cause_going_away(
        tmp_path, origin):
    """Finding 8: started with the thermocouple module unreachable, then restarted with it
    fixed: `sensor_temperature` stayed active for ever. Now every restored alarm is judged
    again: it clears within a few polls of the restart."""
    from safety_process_support import db_rows

    db = tmp_path / "state.db"
    sim = Sim(origin)
    try:
        cfg = write_config(tmp_path, sim.port)
        sim.fault("device-offline:tc")
        run = Run(cfg, origin, "--duration", "40")
        rc, err = run.wait()
        assert rc == 0, err[-2000:]
        active = {r[0] for r in db_rows(db, "SELECT code FROM alarms WHERE cleared_at IS NULL")}
        assert "sensor_temperature" in active
        sim.clear("device-offline:tc")
        restarted_at = sim.state()["time"]
        run = Run(cfg, origin, "--duration", "30")
        rc, err = run.wait()
        assert rc == 0, err[-2000:]
        rows = db_rows(db, "SELECT raised_at, cleared_at FROM alarms WHERE code = "
                       "'sensor_temperature' ORDER BY id")
    finally:
        sim.stop()
    assert rows and rows[-1][1] is not None, "sensor_temperature still active"
    # raised in the first run, cleared in the second: within its start-up (a process start
    # is 1-3 s of wall time, 20-60 machine s at x20) and a few polls of 1 s
    assert rows[-1][0] < restarted_at < rows[-1][1]
    assert rows[-1][1] - restarted_at < 60.0 + 5.0, rows
