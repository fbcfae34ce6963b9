"""Issue 21's promises attacked cold, with faults the issue did not name, as processes:
`guidelube sim` and `guidelube run` on one scaled clock, Modbus over loopback
(tests/safety_process_support.py). Each test is one fault and the promise it must keep."""

from __future__ import annotations

import time

import pytest
from safety_process_support import Run, Sim, wait_for, wait_machine, write_config

pytest.importorskip("guidelube_tools.sim.server")


@pytest.fixture
def origin() -> float:
    return time.time()


def test_a_state_file_deleted_while_running_drives_the_alarm_output(tmp_path, origin):
    """The state database unlinked under a running controller (a cleanup script, an
    operator): SQLite keeps writing to the deleted file, so every cycle recorded from then
    on is lost at the next restart. That is storage the box can no longer trust: it must say
    so (`storage_error` on the alarm output) within a few polls, not record into a void."""
    db = tmp_path / "state.db"
    sim = Sim(origin)
    run = None
    try:
        cfg = write_config(tmp_path, sim.port, control={"ordinary_on_s": 10.0,
                                                        "ordinary_off_s": 60.0})
        run = Run(cfg, origin)
        wait_for(sim, lambda s: s["pump_starts"] >= 1, machine_s=600.0, run=run)
        st = wait_machine(sim, 5.0)
        assert st["values"]["alarm_output"] is False, "an alarm before the fault"
        for p in (db, db.with_name("state.db-wal"), db.with_name("state.db-shm")):
            p.unlink(missing_ok=True)
        st = wait_for(sim, lambda s: s["values"]["alarm_output"], machine_s=30.0, run=run)
        assert run.proc.poll() is None, "the controller exited"
        rc, err = run.stop()
    finally:
        if run is not None:
            run.stop()
        sim.stop()
    assert rc == 0, err[-2000:]
    assert "Traceback" not in err
    assert "storage_error" in err, err[-2000:]


SLOW = 5.0  # a restart's process start is seconds of wall time under load


def _recorded(db) -> tuple[float, float]:
    from safety_process_support import db_rows

    rows = db_rows(db, "SELECT COALESCE(SUM(on_s), 0), COALESCE(SUM(oil_ml), 0) FROM cycles "
                   "WHERE status != 'pumping'")
    return float(rows[0][0]), float(rows[0][1])


def test_a_restart_in_the_middle_of_a_pump_phase_records_what_the_pump_delivered(
        tmp_path, origin):
    """SIGKILL with the relay ON, then a restart on the same state: the recorded ON time
    and oil over both runs are the relay's confirmed ON time (the killed process stored its
    phase's at every poll), never the plan counted for a phase the kill cut short.

    What no process saw is not recorded: after the kill the relay stays ON until the
    module's watchdog drops it (at most watchdog_timeout_s after the box's last feed, plus
    the poll since the last stored figure), and the new process starts after it and finds
    it OFF. That tail is the one difference allowed between the records and the pump
    (counting watchdog_timeout_s instead would be oil that never came after a power cut,
    which stops the pump with the box). Everything else is within 2 %."""
    db = tmp_path / "state.db"
    sim = Sim(origin, speed=SLOW)
    run = None
    poll_s, watchdog_s = 1.0, 5.0
    try:
        cfg = write_config(tmp_path, sim.port, controller={"poll_period_s": poll_s,
                                                           "mode": "ordinary"},
                           control={"ordinary_on_s": 20.0, "ordinary_off_s": 40.0},
                           pump={"min_off_s": 5.0},
                           io={"devices": {"pump": {"watchdog_timeout_s": watchdog_s}}})
        run = Run(cfg, origin, speed=SLOW)
        wait_for(sim, lambda s: s["values"]["pump_relay"], machine_s=300.0, run=run)
        wait_machine(sim, 6.0)
        run.proc.kill()
        run.proc.communicate(timeout=30)
        # the module's watchdog drops the relay; the pump's ON time up to then is the
        # killed run's delivery, the confirmed part and the tail
        killed = wait_for(sim, lambda s: not s["values"]["pump_relay"], machine_s=60.0)
        run = Run(cfg, origin, speed=SLOW)
        # the cut phase resumed (if anything was left of it), and one more whole cycle
        wait_for(sim, lambda s: s["pump_starts"] >= killed["pump_starts"] + 2
                 and not s["values"]["pump_relay"], machine_s=400.0, run=run, wall_cap_s=240)
        wait_machine(sim, 5.0)
        rc, err = run.stop()
        run = None
        st = sim.state()
    finally:
        if run is not None:
            run.stop()
        sim.stop()
    assert rc == 0, err[-2000:]
    from safety_process_support import db_rows

    on_s, oil = _recorded(db)
    pumped_s, drained = st["pump_on_time_s"], st["oil_drained_ml"]
    rows = db_rows(db, "SELECT cycle_no, status, on_s FROM cycles ORDER BY cycle_no")
    # the cut phase is aborted (the down time is not oil; a restart slower than the phase's
    # remainder under load resumes none of it), every later one completed
    assert len(rows) >= 2 and rows[0][1] == "aborted", rows
    assert all(r[1] == "completed" for r in rows[1:]), rows
    # the killed run delivered about 6 s and the watchdog's tail; the resumed part, what
    # the kill and the restart left of the phase's 20 s
    killed_s = killed["pump_on_time_s"]
    tail_max_s = watchdog_s + poll_s
    switching_s = 0.5 * st["pump_starts"]  # a Modbus round trip per switch, x5 clock
    assert on_s <= pumped_s + switching_s, (on_s, pumped_s, rows)  # nothing not delivered
    assert on_s >= pumped_s - tail_max_s - switching_s, (on_s, pumped_s, killed_s, rows)
    assert rows[0][2] >= killed_s - tail_max_s - switching_s, (rows, killed_s)
    # the oil: the relay's figure at the pump's flow, within 2 % of what it drained
    # beside the tail
    assert oil <= drained * 1.02, (oil, drained)
    assert oil >= (drained - tail_max_s * 1.8) * 0.98, (oil, drained)
    codes = {r[0] for r in db_rows(db, "SELECT code FROM alarms")}
    assert "pump_shortened" in codes, codes  # the cut phase is alarmed as delivered less


def test_a_controller_stopped_mid_pump_records_only_the_oil_until_the_watchdog_dropped(
        tmp_path, origin):
    """SIGSTOP with the relay ON (a stalled process, a swapping box), SIGCONT long after the
    module watchdog dropped the relay: the phase is recorded with the relay's ON time (the
    plan's 20 s would be oil that never came) and alarmed."""
    import os
    import signal

    db = tmp_path / "state.db"
    sim = Sim(origin, speed=SLOW)
    run = None
    try:
        cfg = write_config(tmp_path, sim.port, controller={"poll_period_s": 1.0,
                                                           "mode": "ordinary"},
                           control={"ordinary_on_s": 20.0, "ordinary_off_s": 300.0},
                           pump={"min_off_s": 5.0},
                           io={"devices": {"pump": {"watchdog_timeout_s": 5.0}}})
        run = Run(cfg, origin, speed=SLOW)
        wait_for(sim, lambda s: s["values"]["pump_relay"], machine_s=300.0, run=run)
        wait_machine(sim, 3.0)
        os.kill(run.proc.pid, signal.SIGSTOP)
        try:
            st = wait_machine(sim, 40.0)
        finally:
            os.kill(run.proc.pid, signal.SIGCONT)
        assert st["values"]["pump_relay"] is False, "the watchdog did not drop the relay"
        wait_machine(sim, 20.0)
        rc, err = run.stop()
        run = None
        st = sim.state()
    finally:
        if run is not None:
            run.stop()
        sim.stop()
    assert rc == 0, err[-2000:]
    from safety_process_support import db_rows

    on_s, oil = _recorded(db)
    pumped_s = st["pump_on_time_s"]
    assert st["pump_starts"] == 1, st
    # recorded: up to the last poll that read the relay ON (about 3 s), never the plan's
    # 20 s; the pump ran those and the watchdog's 5 s
    assert 1.0 <= on_s <= pumped_s + 1.0, (on_s, pumped_s)
    status = db_rows(db, "SELECT status FROM cycles ORDER BY cycle_no")
    assert status == [("aborted",)], status
    codes = {r[0] for r in db_rows(db, "SELECT code FROM alarms")}
    assert "pump_shortened" in codes, codes


def test_a_state_file_damaged_where_the_start_does_not_read_is_alarmed_after_the_first_poll(
        tmp_path, origin):
    """Damage only a check of every page finds (a bad block under old cutting windows):
    `run` no longer waits for that check before READY and the first poll; it runs after
    them and the damage is `storage_error` with the alarm output ON, the pump on the
    maker's timer, and the marker that makes the next start move the file aside."""
    from test_safety_rules import _damaged_deep

    db = tmp_path / "state.db"
    _damaged_deep(db)
    sim = Sim(origin)
    run = None
    try:
        cfg = write_config(tmp_path, sim.port, control={"ordinary_on_s": 10.0,
                                                        "ordinary_off_s": 60.0})
        run = Run(cfg, origin)
        st = wait_for(sim, lambda s: s["values"]["alarm_output"], machine_s=600.0, run=run)
        st = wait_for(sim, lambda s: s["pump_starts"] >= 1, machine_s=200.0, run=run)
        assert st["values"]["alarm_output"] is True
        rc, err = run.stop()
        run = None
    finally:
        if run is not None:
            run.stop()
        sim.stop()
    assert rc == 0, err[-2000:]
    assert "Traceback" not in err
    assert "quick_check found the state database damaged" in err, err[-2000:]
    assert (tmp_path / "state.db.check-failed").exists()
    assert db.exists()  # moved aside by the next start, not under a running store


def test_a_relay_welded_into_its_phase_is_recorded_with_its_real_on_time_by_run(
        tmp_path, origin):
    """A relay welded 3 s into a 30 s phase (the module acknowledges the OFF, the relay
    reads back ON and stays ON until the module's watchdog drops it, 10 s unfed) was
    recorded near its OFF request: 20-25 s for 29-30 s ON (a third cold attack). `run`
    records the simulator's real ON time within a poll, never more (at x5: the relay
    guard's retries, 50 ms of wall time, are a quarter of a machine second)."""
    from safety_process_support import db_rows

    db = tmp_path / "state.db"
    sim = Sim(origin, "--fault", "relay-welded:3", speed=SLOW)
    run = None
    try:
        cfg = write_config(tmp_path, sim.port, controller={"poll_period_s": 1.0,
                                                           "mode": "ordinary"},
                           control={"ordinary_on_s": 30.0, "ordinary_off_s": 600.0})
        run = Run(cfg, origin, speed=SLOW)
        wait_for(sim, lambda s: s["pump_starts"] >= 1 and not s["values"]["pump_relay"],
                 machine_s=300.0, run=run)
        wait_machine(sim, 5.0)
        rc, err = run.stop()
        run = None
        st = sim.state()
    finally:
        if run is not None:
            run.stop()
        sim.stop()
    assert rc == 0, err[-2000:]
    rows = db_rows(db, "SELECT status, on_s, oil_ml FROM cycles ORDER BY cycle_no")
    assert st["pump_starts"] == 1 and len(rows) == 1, (st, rows)
    assert st["pump_on_time_s"] > 35.0, st  # the weld held it past its phase
    assert rows[0][0] != "pumping", rows
    real_s = st["pump_on_time_s"]
    assert real_s - 1.0 <= rows[0][1] <= real_s + 0.05, (rows, real_s)  # 0.05: two clocks


@pytest.mark.parametrize("relay, rc_wanted", [
    ("confirmed OFF", 0),  # read back OFF before the outage, not commanded ON since
    ("confirmed ON", 1),  # in a pump phase: the stop cannot switch it OFF
    ("OFF pending", 1),  # welded: its OFF did not read back
])
def test_run_stopped_with_the_pump_module_unreachable_exits_by_what_the_relay_last_read(
        tmp_path, origin, relay, rc_wanted):
    """A SIGTERM while the pump module does not answer: a relay read back OFF before the
    outage and not commanded ON since is OFF (nothing but the box switches it ON), a clean
    stop, exit 0 (it exited 1: the stop's unconfirmed OFF counted as possibly ON); a relay
    last read ON, or whose OFF has not read back, is not: exit 1."""
    sim = Sim(origin, *(["--fault", "relay-welded:3"] if relay == "OFF pending" else []))
    run = None
    try:
        cfg = write_config(tmp_path, sim.port, controller={"poll_period_s": 1.0,
                                                           "mode": "ordinary"},
                           control={"ordinary_on_s": 10.0, "ordinary_off_s": 600.0},
                           io={"devices": {"pump": {"timeout_s": 0.2, "retries": 0}}})
        run = Run(cfg, origin)
        wait_for(sim, lambda s: s["values"]["pump_relay"], machine_s=300.0, run=run)
        if relay == "confirmed OFF":
            wait_for(sim, lambda s: not s["values"]["pump_relay"], machine_s=60.0, run=run)
            wait_machine(sim, 3.0)
        elif relay == "confirmed ON":
            wait_machine(sim, 3.0)
        else:
            st = wait_machine(sim, 14.0)  # the phase's OFF at 10 s did not apply
            assert st["values"]["pump_relay"], st
        if relay != "OFF pending":
            sim.fault("device-offline:pump")
            wait_machine(sim, 3.0)
        rc, err = run.stop()
        run = None
    finally:
        if run is not None:
            run.stop()
        sim.stop()
    assert rc == rc_wanted, err[-2000:]
    assert "Traceback" not in err
    assert ("OFF not read back: exit 1" in err) == (rc_wanted == 1), err[-2000:]


def test_a_kill_while_a_welded_relays_off_is_pending_records_its_stored_on_time(
        tmp_path, origin):
    """SIGKILL while a welded relay's OFF did not read back (the phase over, its record
    waiting for the OFF), then a restart: the record was closed with no oil and no
    event/lube (a cold attack: 20-28 s ON recorded as 0). The killed process stores the
    phase's confirmed ON time while it waits, and the restart records that, with its
    event/lube."""
    from safety_process_support import db_rows

    db = tmp_path / "state.db"
    sim = Sim(origin, "--fault", "relay-welded:3", speed=SLOW)
    run = None
    try:
        cfg = write_config(tmp_path, sim.port, controller={"poll_period_s": 1.0,
                                                           "mode": "ordinary"},
                           control={"ordinary_on_s": 10.0, "ordinary_off_s": 300.0},
                           io={"devices": {"pump": {"watchdog_timeout_s": 10.0}}})
        run = Run(cfg, origin, speed=SLOW)
        wait_for(sim, lambda s: s["values"]["pump_relay"], machine_s=300.0, run=run)
        wait_machine(sim, 14.0)  # the OFF at 10 s read back ON: pending
        assert db_rows(db, "SELECT status FROM cycles") == [("pumping",)]
        run.proc.kill()
        run.proc.communicate(timeout=30)
        killed = sim.state()
        run = Run(cfg, origin, speed=SLOW)
        wait_machine(sim, 20.0)
        rc, err = run.stop()
        run = None
    finally:
        if run is not None:
            run.stop()
        sim.stop()
    rows = db_rows(db, "SELECT cycle_no, status, on_s, oil_ml FROM cycles ORDER BY cycle_no")
    assert rows[0][1] == "aborted", rows
    # at least what the killed run had confirmed by its last stored poll (12 s of the 14
    # s it ran), never more than the simulator's relay ran when it was killed
    assert 10.0 <= rows[0][2] <= killed["pump_on_time_s"] + 1.0, (rows, killed)
    assert rows[0][3] > 0, rows
    import json

    events = [json.loads(r[0]) for r in db_rows(db, "SELECT payload FROM outbox"
                                                 " WHERE kind = 'lube'")]
    ours = [e for e in events if e["cycle_no"] == 1]
    assert len(ours) == 1 and abs(ours[0]["on_s"] - rows[0][2]) < 0.01, events
