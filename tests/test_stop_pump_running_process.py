"""A stop while the box knows the pump may still run (attack finding F5): `guidelube run`
and `guidelube sim` as processes. A welded contact (the output reads back OFF, the pump runs
on, the pressure switch says so) raises `relay_stuck`; a SIGTERM then exited 0, as a clean
stop, with the pump running. It exits 1 and says why in one line."""

from __future__ import annotations

from safety_process_support import Run, Sim, wait_for, write_config


def _stopped_18_s_into_a_phase(tmp_path, *sim_args):  # type: ignore[no-untyped-def]
    """An ordinary 10 s phase, the simulator started with `sim_args`; SIGTERM 18 s after
    the pump started. Returns (exit code, stderr, the simulator's state before the stop)."""
    import time

    origin = time.time()
    sim = Sim(origin, *sim_args)
    run = None
    try:
        cfg = write_config(tmp_path, sim.port, controller={"poll_period_s": 1.0,
                                                           "mode": "ordinary"},
                           control={"ordinary_on_s": 10.0, "ordinary_off_s": 600.0},
                           pump={"min_off_s": 5.0})
        run = Run(cfg, origin)
        t0 = wait_for(sim, lambda s: s["values"]["pump_relay"], machine_s=300, run=run)["time"]
        st = wait_for(sim, lambda s: s["time"] - t0 >= 18, machine_s=60, run=run)
        rc, err = run.stop()
        run = None
        return rc, err, st
    finally:
        if run is not None:
            run.stop()
        sim.stop()


def test_a_stop_with_relay_stuck_and_the_pump_running_exits_1_and_says_so(tmp_path):
    rc, err, st = _stopped_18_s_into_a_phase(tmp_path, "--fault", "relay-contact-welded:3")
    assert st["values"]["pump_relay"] is False and st["pressure_mpa"] > 1.0, st
    said = [line for line in err.splitlines()
            if line.startswith("ERROR") and "pump may still be running" in line]
    assert rc == 1, err[-3000:]
    assert len(said) == 1 and "relay_stuck active, the pressure switch closed" in said[0], (
        err[-3000:])
    assert "exit 1" in said[0]


def test_a_stop_after_a_phase_whose_pressure_fell_exits_0(tmp_path):
    """The same stop without the weld: the relay OFF, the pump stopped, a clean stop."""
    rc, err, _ = _stopped_18_s_into_a_phase(tmp_path)
    assert rc == 0, err[-3000:]
    assert "pump may still be running" not in err



class _Host:
    def __getattr__(self, name):
        return lambda *a, **k: True


def _poll(mono, off_since, switch):
    from guidelube.controller.supervisors import Poll

    return Poll(now=mono, mono=mono, values={"pressure_switch": switch}, problems={},
                pumping=off_since is None, relay_off_since=off_since)


def test_the_pump_may_run_when_the_switch_stays_closed_past_the_detect_time_after_the_off():
    """In-process: a switch still closed within `stuck_detect_s` of the OFF is the pressure
    falling (a clean stop); closed past it, or relay_stuck latched without the pump seen
    stopped (relay OFF, switch read open: what alarm-ack wants), the pump may still run."""
    from guidelube.controller.supervisors import StuckRelaySupervisor

    rule = StuckRelaySupervisor(3.0, signal="pressure_switch")
    rule.poll(_poll(100.0, None, 1.0), _Host())  # pumping
    assert rule.pump_may_run() is None
    rule.poll(_poll(101.0, 100.5, 1.0), _Host())  # OFF 0.5 s ago, pressure still there
    assert rule.pump_may_run() is None
    rule.poll(_poll(104.0, 100.5, 0.0), _Host())  # it fell
    assert rule.pump_may_run() is None
    rule.poll(_poll(105.5, 100.5, 1.0), _Host())  # closed again 5 s after the OFF
    assert "closed 5 s after the relay read back OFF" in rule.pump_may_run()
    rule.stuck = True  # latched: the switch closed says the pump runs
    assert rule.pump_may_run() == "relay_stuck active, the pressure switch closed"
    rule.poll(_poll(106.0, 100.5, None), _Host())  # the switch unread: not known to rest
    assert rule.pump_may_run() == "relay_stuck active, the pressure switch unread"
    rule.poll(_poll(107.0, 100.5, 0.0), _Host())  # read open, relay OFF: stopped
    assert rule.stuck and rule.pump_may_run() is None
