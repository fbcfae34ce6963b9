"""Issue 21 as processes: `guidelube sim` and `guidelube run` on one scaled clock, Modbus
over loopback (tests/safety_process_support.py). Each test is one of the issue's findings,
reproduced as the user met it, and the rule that now holds for it."""

from __future__ import annotations

import random
import time

import pytest
from safety_process_support import Run, Sim, wait_for, wait_machine, write_config

pytest.importorskip("guidelube_tools.sim.server")


# the tests that compare machine seconds closely run slower (less jitter under load)
SLOW = 5.0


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
    sim = Sim(origin, speed=SLOW)
    try:
        cfg = write_config(tmp_path, sim.port)
        sim.fault("device-offline:tc")
        run = Run(cfg, origin, "--duration", "40", speed=SLOW)
        rc, err = run.wait()
        assert rc == 0, err[-2000:]
        active = {r[0] for r in db_rows(db, "SELECT code FROM alarms WHERE cleared_at IS NULL")}
        assert "sensor_temperature" in active
        sim.clear("device-offline:tc")
        restarted_at = sim.state()["time"]
        run = Run(cfg, origin, "--duration", "30", speed=SLOW)
        rc, err = run.wait()
        assert rc == 0, err[-2000:]
        rows = db_rows(db, "SELECT raised_at, cleared_at FROM alarms WHERE code = "
                       "'sensor_temperature' ORDER BY id")
    finally:
        sim.stop()
    assert rows and rows[-1][1] is not None, "sensor_temperature still active"
    # raised in the first run, cleared in the second: within its start-up (a process start
    # is 1-3 s of wall time under load, 5-15 machine s at x5) and a few polls of 1 s
    assert rows[-1][0] < restarted_at < rows[-1][1]
    assert rows[-1][1] - restarted_at < 45.0 + 5.0, rows
def test_a_lube_now_the_relay_guard_refuses_is_not_recorded_as_oil(tmp_path, origin):
    """Finding 3: `cmd/lube-now {"seconds": 8}` right after a cycle (min_off_s 10) replied ok
    and recorded 8 s / 14.4 ml; the pump ran 0 s. Now a phase the relay guard would refuse
    is not started: the reply says why, nothing is recorded, and every recorded ON time is
    what the simulated pump did (the first cycle, due within min_off_s of the start, waits
    for the guard instead of being recorded in full and pumped in part)."""
    from mqtt_helpers import Broker, Subscriber, publish_once
    from safety_process_support import db_rows

    broker = Broker(tmp_path / "broker")
    broker.start()
    sim = Sim(origin, speed=SLOW)
    sub = run = None
    try:
        cfg = write_config(
            tmp_path, sim.port, controller={"poll_period_s": 1.0, "mode": "ordinary"},
            control={"ordinary_on_s": 10.0, "ordinary_off_s": 200.0},
            pump={"min_off_s": 10.0},
            mqtt={"host": "127.0.0.1", "port": broker.port, "reconnect_min_s": 0.05,
                  "reconnect_max_s": 0.2})
        base = "guidelube/v1/test/lathe-1"
        sub = Subscriber(broker.port, [f"{base}/#"]).start()
        run = Run(cfg, origin, speed=SLOW)
        # the first cycle (10 s on the timer) ends; at once after it, lube-now
        wait_for(sim, lambda s: s["pump_starts"] >= 1 and not s["values"]["pump_relay"],
                 machine_s=300.0, run=run)
        publish_once(broker.port, f"{base}/cmd/lube-now", '{"seconds": 8}')
        sub.wait_for(lambda ms: any(m.topic.endswith("reply/lube-now") for m in ms))
        reply = sub.on("reply/lube-now")[0].json()
        # 8 s of machine time and some polls: the pump phase is over, refused or not
        st = wait_machine(sim, 40.0)
        rc, err = run.stop()
        run = None
        cycles = db_rows(tmp_path / "state.db",
                         "SELECT cycle_no, status, on_s, oil_ml FROM cycles ORDER BY cycle_no")
    finally:
        if run is not None:
            run.stop()
        if sub is not None:
            sub.stop()
        sim.stop()
        broker.stop()
    assert rc == 0, err[-2000:]
    recorded_s = sum(c[2] or 0.0 for c in cycles)
    # what was recorded is what the pump did (within the x20 clock's jitter of two polls)
    assert abs(recorded_s - st["pump_on_time_s"]) <= 2.0, (cycles, st["pump_on_time_s"])
    assert st["pump_starts"] == 1, st["pump_starts"]  # the lube-now never switched it ON
    # refused before anything is recorded: the reply says why, no cycle of 8 s exists
    assert all(abs((c[2] or 0.0) - 8.0) > 1.0 for c in cycles), cycles
    assert not reply["ok"] and "refused by the relay guard" in reply["error"], reply
    assert "min_off_s = 10" in reply["error"]


def test_a_dead_z_clamp_while_the_spindle_works_is_a_sensor_fault_not_idle(tmp_path, origin):
    """Finding 1: without the PLC's cutting bit, a Z clamp reading 0.00 A with good quality
    while the spindle and X work was taken for an idle machine: no oil after idle_after_s,
    no alarm. Now: `sensor_current` within one poll, the alarm output ON, and the timer keeps
    lubricating."""
    from safety_process_support import db_rows

    sim = Sim(origin)
    run = None
    try:
        cfg = write_config(
            tmp_path, sim.port, cutting={"source": "default"},
            controller={"poll_period_s": 1.0, "signals": {"plc_cutting": ""}},
            control={"ordinary_on_s": 10.0, "ordinary_off_s": 60.0},
            supervision={"idle_after_s": 120.0, "max_gap_s": 1800.0})
        run = Run(cfg, origin)
        wait_for(sim, lambda s: s["pump_starts"] >= 1 and s["values"]["spindle_current"] > 1.0,
                 machine_s=900.0, run=run)
        sim.fault("signal-value:z_current:0")
        at = sim.state()["time"]
        st = wait_for(sim, lambda s: s["values"]["alarm_output"], machine_s=60.0, run=run)
        alarmed_after = st["time"] - at
        starts = st["pump_starts"]
        # well past idle_after_s: the timer still lubricates the working machine
        st = wait_for(sim, lambda s: s["pump_starts"] >= starts + 3, machine_s=400.0, run=run)
        rc, err = run.stop()
        run = None
        rows = db_rows(tmp_path / "state.db",
                       "SELECT raised_at FROM alarms WHERE code = 'sensor_current'")
    finally:
        if run is not None:
            run.stop()
        sim.stop()
    assert rc == 0, err[-2000:]
    assert rows and rows[0][0] - at <= 1.0 + 3.0, (rows, at)  # one poll (+ the x20 jitter)
    assert alarmed_after <= 1.0 + 5.0
