"""Issue 21's rules in the control loop, on scripted signals and a SimulatedClock (the same
rules as processes: test_safety_process.py):

- An alarm is a judgement, not a memory: an alarm active when the process stopped is
  judged again after the restart and cleared within a poll once its cause is gone.
"""

from __future__ import annotations

from controller_support import ScriptedMachine, base_config
from guidelube.clock import SimulatedClock
from guidelube.controller.loop import Controller
from guidelube.controller.models import ModelSet
from guidelube.state import StateStore


def _controller(cfg, clock, io):
    store = StateStore(cfg.state.db_path, machine="m1")
    ctl = Controller(cfg, io, clock, store, ModelSet.load(cfg.models))
    ctl.start()
    return ctl, store


def test_a_sensor_alarm_raised_before_a_restart_clears_after_it_once_the_signal_reads(
        tmp_path):
    cfg = base_config(tmp_path)
    clock = SimulatedClock(1_800_000_000.0)
    io = ScriptedMachine(clock)
    io.bad["TC"] = "open_circuit"
    ctl, store = _controller(cfg, clock, io)
    for _ in range(3):
        ctl.step()
        clock.advance(1.0)
    assert "sensor_temperature" in store.active_codes()
    assert io.coils["alarm_output"] is True
    ctl.close()
    # restarted with the thermocouple fixed: the restored alarm is judged again
    io = ScriptedMachine(clock)
    ctl, store = _controller(cfg, clock, io)
    try:
        assert "sensor_temperature" in store.active_codes()  # restored
        ctl.step()
        assert "sensor_temperature" not in store.active_codes()
        assert io.coils["alarm_output"] is False
    finally:
        ctl.close()


# -- oil is what the relay did: the guard's delivery ledger ----------------------------------
class _Relay:
    """A relay whose writes read back unless told otherwise."""

    def __init__(self) -> None:
        self.on = False
        self.reads_back = True

    def write(self, on: bool) -> bool:
        if self.reads_back:
            self.on = on
        return self.reads_back


def _guard(min_off_s: float = 10.0, max_on_s: float = 60.0):
    from guidelube.controller.relay import RelayGuard

    clock = SimulatedClock(1_800_000_000.0)
    relay = _Relay()
    return RelayGuard(relay.write, clock, max_on_s=max_on_s, min_off_s=min_off_s), relay, clock


def test_the_ledger_counts_confirmed_on_time_and_nothing_for_a_refused_on():
    g, relay, clock = _guard()
    assert g.request(True)
    clock.advance(8.0)
    g.request(False)
    assert abs(g.delivered_s() - 8.0) < 1e-9
    clock.advance(2.0)  # 2 s after the OFF, min_off_s 10: refused
    assert g.request(True) is False and not relay.on
    clock.advance(8.0)
    g.request(False)
    assert abs(g.delivered_s() - 8.0) < 1e-9 and g.refusals == 1


def test_an_on_that_does_not_read_back_delivers_nothing_until_it_does():
    g, relay, clock = _guard()
    relay.reads_back = False
    assert g.request(True)  # let through (possibly ON), not confirmed
    clock.advance(5.0)
    assert g.delivered_s() == 0.0
    relay.reads_back = True
    g.request(True)  # written again, read back now
    clock.advance(5.0)
    assert abs(g.delivered_s() - 5.0) < 1e-9


def test_a_stalled_loop_with_the_relay_on_counts_all_of_it():
    g, relay, clock = _guard(max_on_s=60.0)
    g.request(True)
    clock.advance(402.0)  # SIGSTOP: no check, no poll
    assert g.check() is True  # tripped after SIGCONT
    assert abs(g.delivered_s() - 402.0) < 1e-9


def test_a_relay_the_module_dropped_ends_its_delivery_at_the_last_poll_that_read_it_on():
    g, relay, clock = _guard()
    g.request(True)
    t0 = clock.monotonic()
    g.observed(True, t0 + 1.0)
    g.observed(True, t0 + 5.0)
    g.observed(False, t0 + 6.0)  # the module restarted: its outputs went to 0
    clock.advance(30.0)
    g.request(False)
    assert abs(g.delivered_s() - 5.0) < 1e-9


# -- the rules as pure judgements (controller/safety.py), over random values ---------------
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

current = st.one_of(st.none(), st.floats(0.0, 20.0))


@settings(max_examples=300, deadline=None)
@given(z=current, x=current, spindle=current)
def test_evidence_of_work_beats_evidence_of_rest(z, x, spindle):
    from guidelube.controller.safety import judge_currents

    v = judge_currents({"z_current": z, "x_current": x, "spindle_current": spindle},
                       dead_a=0.05, feed_work_a=0.2, spindle_work_a=1.0)
    work = {"z_current": z is not None and z >= 0.2, "x_current": x is not None and x >= 0.2,
            "spindle_current": spindle is not None and spindle >= 1.0}
    for axis, value in (("z_current", z), ("x_current", x)):
        others_work = any(w for r, w in work.items() if r != axis)
        expected = value is not None and value < 0.05 and others_work
        assert (axis in v.dead) == expected, (axis, z, x, spindle, v)
    # idle (nothing dead, nothing working) only when every signal the box has agrees
    if not v.dead and not any(work.values()):
        assert all(c is None or c < 1.0 for c in (z, x, spindle))


def test_a_dead_z_clamp_beside_a_working_spindle_is_named():
    from guidelube.controller.safety import judge_currents

    v = judge_currents({"z_current": 0.0, "x_current": 0.8, "spindle_current": 4.9},
                       dead_a=0.05, feed_work_a=0.2, spindle_work_a=1.0)
    assert v.message == ("z_current reads 0.00 A while spindle_current 4.90 A, x_current "
                         "0.80 A shows work: a dead clamp or transducer, not an idle axis")
    idle = judge_currents({"z_current": 0.0, "x_current": 0.0, "spindle_current": 0.1},
                          dead_a=0.05, feed_work_a=0.2, spindle_work_a=1.0)
    assert not idle.dead  # all agree: at rest


@settings(max_examples=300, deadline=None)
@given(planned=st.floats(1.0, 60.0), fraction=st.floats(0.0, 1.2),
       pause=st.floats(20.0, 3600.0), min_off=st.floats(0.0, 19.0))
def test_oil_is_what_the_relay_did(planned, fraction, pause, min_off):
    from guidelube.controller.safety import judge_delivery

    delivered = planned * fraction
    v = judge_delivery(planned, delivered, pause_s=pause, min_off_s=min_off, tolerance_s=1.0)
    assert v.on_s == max(0.0, delivered)  # the record is the relay's figure, never the plan
    if delivered >= planned - 1.0:
        assert v.status == "completed" and v.alarm is None and v.pause_s == pause
    else:
        assert v.status == "aborted" and v.alarm in ("pump_refused", "pump_shortened")
        assert min_off <= v.pause_s <= max(min_off, pause * fraction) + 1e-9
        assert v.pause_s < pause  # never a full pause after oil that never came


def test_a_watchdog_not_armed_is_an_alarm_and_a_vendor_set_one_is_not_judged():
    from guidelube.controller.safety import judge_watchdogs
    from guidelube.io.watchdog import WatchdogStatus

    ok = {"pump": WatchdogStatus("pump", "wago", "armed", "", 0.0),
          "adam": WatchdogStatus("adam", "adam-6060", "vendor_set", "", 0.0)}
    assert judge_watchdogs(ok) is None
    bad = dict(ok, pump=WatchdogStatus("pump", "wago", "not_armed", "found stopped", 1.0))
    assert judge_watchdogs(bad) == "module watchdog not armed: pump: not_armed (found stopped)"


def test_a_shortened_pause_brings_the_next_cycle_sooner():
    from guidelube.config.control import ControlConfig
    from guidelube.core.control_law import ordinary_decision
    from guidelube.core.cycle import LubricationCycle, Phase

    control = ControlConfig(ordinary_on_s=10.0, ordinary_off_s=300.0)
    cycle = LubricationCycle(control)
    cycle.start(0.0, ordinary_decision(control))
    cycle.advance(10.0)
    assert cycle.state.phase is Phase.PAUSING and cycle.state.until == 310.0
    cycle.shorten_pause(12.0)
    assert cycle.state.until == 22.0
    cycle.shorten_pause(500.0)  # never longer than planned
    assert cycle.state.until == 22.0
    cycle.advance(22.0)
    started = cycle.start(22.0, ordinary_decision(control))
    assert started is not None and started.kind == "cycle_started"


# -- the rules in the loop -------------------------------------------------------------------
def test_a_cut_at_max_on_s_after_a_stall_is_an_alarm(tmp_path):
    cfg = base_config(tmp_path, control={"ordinary_on_s": 10.0, "ordinary_off_s": 300.0},
                      controller={"mode": "ordinary", "poll_period_s": 1.0},
                      pump={"max_on_s": 60.0, "min_off_s": 0.0})
    clock = SimulatedClock(1_800_000_000.0)
    io = ScriptedMachine(clock)
    ctl, store = _controller(cfg, clock, io)
    try:
        ctl.step()  # the cycle starts, the relay goes ON
        assert io.coils["pump_relay"] is True
        clock.advance(402.0)  # the loop stalls (SIGSTOP) with the pump ON
        ctl.relay.check()  # the guard's own thread wakes first and cuts it
        ctl.step()
        assert "max_on_cut" in store.active_codes()
        assert abs(ctl.relay.delivered_s() - 402.0) < 1e-6  # the ledger has the truth
    finally:
        ctl.close()


def test_a_slow_cycle_record_before_the_pump_goes_on_is_not_a_shortened_phase(tmp_path):
    # on a scaled clock under load (x100 on a busy CI machine) the cycle's record, written
    # with fsync before the relay is asked ON, took 1.1 simulated seconds: the relay then
    # ran 14.9 s of a 16 s phase and the box alarmed pump_shortened for its own latency.
    # The phase is judged from the first ON request; the relay refusing it still counts.
    cfg = base_config(tmp_path, control={"ordinary_on_s": 10.0, "ordinary_off_s": 300.0},
                      controller={"mode": "ordinary", "poll_period_s": 1.0},
                      pump={"max_on_s": 60.0, "min_off_s": 0.0})
    clock = SimulatedClock(1_800_000_000.0)
    io = ScriptedMachine(clock)
    ctl, store = _controller(cfg, clock, io)
    begin = ctl.recorder.begin

    def slow_begin(*args, **kwargs):
        clock.advance(2.5)  # two and a half polls of fsync before the relay is asked ON
        return begin(*args, **kwargs)

    ctl.recorder.begin = slow_begin
    try:
        for _ in range(15):
            ctl.step()
            clock.advance(1.0)
        assert "pump_shortened" not in store.active_codes()
        cycles = store.cycles(limit=5)
        assert cycles and cycles[-1]["status"] == "completed"
    finally:
        ctl.close()


# -- oil is what the relay did: every recorded phase, also one a restart cut in two ----------
def _ordinary(tmp_path, on_s: float, poll_s: float):
    return base_config(tmp_path, control={"ordinary_on_s": on_s, "ordinary_off_s": 300.0},
                       controller={"mode": "ordinary", "poll_period_s": poll_s},
                       pump={"max_on_s": 60.0, "min_off_s": 0.0})


def test_a_phase_that_ends_a_poll_after_its_plan_records_the_relays_on_time(tmp_path):
    # a phase ends at the first poll after its planned end: a 10 s phase polled every 3 s
    # keeps the relay ON 12 s, and the record said 10 s (the plan), 3.6 ml short
    cfg = _ordinary(tmp_path, 10.0, 3.0)
    clock = SimulatedClock(1_800_000_000.0)
    io = ScriptedMachine(clock)
    ctl, store = _controller(cfg, clock, io)
    try:
        for _ in range(6):
            ctl.step()
            clock.advance(3.0)
        [c] = store.cycles(limit=5)
        pumped = [t for t, name, on in io.writes if name == "pump_relay"]
        assert c["status"] == "completed" and len(pumped) >= 3  # OFF, ON, OFF
        relay_on_s = pumped[2] - pumped[1]
        assert abs(relay_on_s - 12.0) < 1e-6
        assert abs(c["on_s"] - relay_on_s) < 1e-6, c
        assert abs(c["oil_ml"] - relay_on_s * 1.8) < 1e-6, c
    finally:
        ctl.close()


def test_a_restart_mid_phase_records_what_the_relay_did_before_and_after_it(tmp_path):
    # killed 5 s into a 20 s phase (the relay is dropped by the module's watchdog), down
    # 10 s, resumed for the 5 s left: the relay was confirmed ON 5 s + 5 s. The record said
    # 20 s (the plan): the killed process's confirmed ON time was never stored
    cfg = _ordinary(tmp_path, 20.0, 1.0)
    clock = SimulatedClock(1_800_000_000.0)
    io = ScriptedMachine(clock)
    ctl, store = _controller(cfg, clock, io)
    for _ in range(6):  # polls at 0..5 s, the relay ON from 0 s
        ctl.step()
        clock.advance(1.0)
    assert io.coils["pump_relay"] is True
    ctl.relay._stop.set()  # SIGKILL: no shutdown path, no OFF written
    io.coils["pump_relay"] = False  # the module's watchdog drops it
    clock.advance(9.0)
    io2 = ScriptedMachine(clock)
    ctl2, store2 = _controller(cfg, clock, io2)
    try:
        for _ in range(10):
            ctl2.step()
            clock.advance(1.0)
        [c] = store2.cycles(limit=5)
        assert c["status"] == "aborted", c  # delivered 10 s of a 20 s phase
        assert abs(c["on_s"] - 10.0) < 1e-6, c
        assert abs(c["oil_ml"] - 18.0) < 1e-6, c
        assert "pump_shortened" in store2.active_codes()
    finally:
        ctl2.close()
        store.close()
