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
