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
