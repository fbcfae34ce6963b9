"""Supervision rules that keep the controller's promises when its inputs fail (issue 9):
motion unknown means the timer, an open thermocouple is an alarm, implausible currents are
alarmed and fall back instead of dosing less, the start of an idle period is neither a full
ordinary dose nor an alarm. Scripted signals on the SimulatedClock (the Modbus round trip
of the same faults: test_controller_sim.py and tests/scenarios/)."""

from __future__ import annotations

from typing import Any

import pytest
from controller_support import LEVELS, ScriptedMachine, base_config
from guidelube.clock import SimulatedClock
from guidelube.controller.loop import Controller
from guidelube.controller.models import ModelSet
from guidelube.state import StateStore

ORDINARY_CYCLE_S = 330.0


class PlcMachine(ScriptedMachine):
    """A lathe whose PLC reports the cutting conditions (0 while the spindle stands) and a
    cutting bit, next to the scripted Z current."""

    def __init__(self, clock: Any, level: int = 3) -> None:
        super().__init__(clock)
        self.conditions = LEVELS[level - 1]

    def read_all(self, *, force: bool = False) -> dict[str, Any]:
        s, d, f = self.conditions if self.moving else (0.0, 0.0, 0.0)
        self.values.update(plc_speed=s, plc_doc=d, plc_feed=f)
        t = self.clock.time()
        self.values["plc_cutting"] = self.moving and (t % (self.cut_s + self.gap_s)) < self.cut_s
        return super().read_all()


class Rig:
    def __init__(self, tmp_path, machine=None, **sections):
        self.cfg = base_config(tmp_path, **sections)
        self.clock = SimulatedClock(1_800_000_000.0)
        self.io = machine(self.clock) if machine else ScriptedMachine(self.clock)
        self.store = StateStore(self.cfg.state.db_path, machine="m1")
        self.ctl = Controller(self.cfg, self.io, self.clock, self.store,
                              ModelSet.load(self.cfg.models))
        self.ctl.start()
        self.pump_starts: list[float] = []

    def run_for(self, seconds: float) -> None:
        end = self.clock.time() + seconds
        while self.clock.time() < end:
            was = self.io.coils["pump_relay"]
            self.ctl.step()
            if self.io.coils["pump_relay"] and not was:
                self.pump_starts.append(self.clock.time())
            self.clock.advance(self.cfg.controller.poll_period_s)

    def job(self, level: int) -> None:
        s, d, f = LEVELS[level - 1]
        self.ctl.handle_command("job", {"speed_rpm": s, "doc_mm": d, "feed_mm_rev": f})

    def cycles(self):
        return list(reversed(self.store.cycles(limit=10_000)))

    def max_gap(self, since: float) -> float:
        starts = [since] + [t for t in self.pump_starts if t >= since] + [self.clock.time()]
        return max(b - a for a, b in zip(starts, starts[1:], strict=False))


@pytest.fixture
def rig(tmp_path):
    made = []

    def make(**kw):
        r = Rig(tmp_path / f"r{len(made)}", **kw)
        made.append(r)
        return r

    yield make
    for r in made:
        r.ctl.close()


PLC_SIGNALS = {
    "z_current": "z_current", "pump_relay": "pump_relay", "pressure_switch": "pressure",
    "low_level": "low_level", "alarm_output": "alarm_output",
    "plc_speed": "plc_speed", "plc_doc": "plc_doc", "plc_feed": "plc_feed",
}


# -- finding 1: motion unknown is not idle ------------------------------------------------
def test_unreadable_z_current_without_another_motion_signal_lubricates_on_the_timer(rig):
    r = rig()
    r.job(3)
    r.io.bad["z_current"] = "timeout"  # from the start: no motion ever seen
    r.run_for(2400)  # 40 minutes of a machine that cuts
    assert len(r.pump_starts) >= 7
    assert r.max_gap(r.clock.time() - 2400) <= ORDINARY_CYCLE_S + 1.0
    assert {"sensor_z_current", "untrusted_inputs"} <= r.store.active_codes()
    assert all(c["mode"] == "ordinary" for c in r.cycles())


def test_unreadable_z_current_with_the_plc_cutting_bit_saying_cutting_lubricates(rig):
    r = rig(machine=PlcMachine, cutting={"source": "plc"},
            controller={"poll_period_s": 1.0,
                        "signals": {**PLC_SIGNALS, "plc_cutting": "plc_cutting"}})
    r.run_for(700)
    r.io.bad["z_current"] = "timeout"
    start = r.clock.time()
    r.run_for(2400)
    assert r.max_gap(start) <= ORDINARY_CYCLE_S + 1.0
    assert "sensor_z_current" in r.store.active_codes()


def test_unreadable_z_current_with_the_plc_saying_idle_skips_cycles(rig):
    """A trusted independent signal (the PLC's cutting bit, read good) that says the
    machine does not cut lets the idle rule skip cycles as it would with a good current."""
    r = rig(machine=PlcMachine, cutting={"source": "plc"},
            supervision={"idle_after_s": 600.0},
            controller={"poll_period_s": 1.0,
                        "signals": {**PLC_SIGNALS, "plc_cutting": "plc_cutting"}})
    r.run_for(700)
    r.io.bad["z_current"] = "timeout"
    r.io.moving = False
    n = len(r.cycles())
    r.run_for(3 * 3600)
    assert len(r.cycles()) - n <= 3  # the ones due before idle_after_s, then max_gap_s once


# -- finding 8: the start of an idle period -------------------------------------------------
def test_the_start_of_an_idle_period_is_neither_an_ordinary_dose_nor_an_alarm(rig):
    r = rig(machine=PlcMachine, cutting={"source": "plc"},
            supervision={"idle_after_s": 600.0},
            controller={"poll_period_s": 1.0, "signals": PLC_SIGNALS})
    r.run_for(1400)  # level 3 (500 rpm, 1.0 mm, 0.25 mm/rev): 20 s
    smart = [c for c in r.cycles() if c["mode"] == "smart"]
    assert smart and smart[-1]["pri_s"] == 20.0
    n = len(r.cycles())
    r.io.moving = False  # the spindle stops: the PLC reads 0 for all three
    r.run_for(3600)
    during = r.cycles()[n:]
    assert during, "a cycle falls due within idle_after_s of the stop"
    for c in during:
        assert c["mode"] == "smart" and c["pri_s"] == 20.0, c
        assert any("conditions of the last cut" in x for x in c["reasons"]), c["reasons"]
    assert "untrusted_inputs" not in r.store.active_codes()
    assert not any(a["code"] == "untrusted_inputs" for a in r.store.alarms())


def test_conditions_unreadable_from_the_plc_still_fall_back_with_the_alarm(rig):
    r = rig(machine=PlcMachine, cutting={"source": "plc"},
            controller={"poll_period_s": 1.0, "signals": PLC_SIGNALS})
    r.run_for(700)
    r.io.bad["plc_speed"] = "timeout"  # a fault, not a stopped spindle
    r.run_for(700)
    assert "untrusted_inputs" in r.store.active_codes()
    assert r.cycles()[-1]["mode"] == "ordinary"


# -- finding 5: thermocouples ---------------------------------------------------------------
@pytest.mark.parametrize("quality", ["open_circuit", "out_of_range"])
def test_an_open_or_out_of_range_thermocouple_is_an_alarm_until_it_reads_again(rig, quality):
    r = rig()
    r.job(1)
    r.io.values.update(TC=24.0, TD=24.5)
    r.run_for(10)
    assert "sensor_temperature" not in r.store.active_codes()
    r.io.bad["TC"] = quality
    r.run_for(2)
    alarm = [a for a in r.store.active_alarms() if a["code"] == "sensor_temperature"]
    assert alarm and "TC" in alarm[0]["message"] and quality in alarm[0]["message"]
    del r.io.bad["TC"]
    r.run_for(2)
    assert "sensor_temperature" not in r.store.active_codes()


# -- the same over Modbus, against the simulator ---------------------------------------------
def _sim_rig(tmp_path, **kw):
    pytest.importorskip("guidelube_tools.sim.server")
    from test_controller_sim import SimRig

    return SimRig(tmp_path, **kw)


@pytest.mark.parametrize("plc_cutting", ["cutting", ""], ids=["plc-bit", "no-plc-bit"])
def test_a_lost_current_module_does_not_stop_lubrication_while_the_machine_cuts(
        tmp_path, plc_cutting):
    """Finding 1: `device-offline:ai` while the lathe cuts for 40 minutes."""
    from controller_support import SIM_SIGNALS
    from guidelube_tools.sim.schedule import Job, Schedule

    r = _sim_rig(tmp_path, schedule=Schedule([Job("rough", 7200.0, 250.0, 1.5, 0.5, 220.0)]),
                 faults=["device-offline:ai"],
                 io={"devices": {"ai": {"timeout_s": 0.05, "retries": 0}}},
                 controller={"poll_period_s": 5.0,
                             "signals": {**SIM_SIGNALS, "plc_cutting": plc_cutting}})
    try:
        starts, was = [], False
        period = r.cfg.controller.poll_period_s
        t0 = r.clock.time()
        while r.clock.time() < t0 + 2400:
            r.ctl.step()
            on = bool(r.sim.served()["pump_relay"])
            if on and not was:
                starts.append(r.clock.time())
            was = on
            r.clock.advance(period)
        gaps = [b - a for a, b in zip([t0, *starts], [*starts, r.clock.time()], strict=False)]
        assert len(starts) >= 7 and max(gaps) <= ORDINARY_CYCLE_S + period, gaps
        assert "sensor_z_current" in r.store.active_codes()
    finally:
        r.close()


def test_an_open_thermocouple_over_modbus_is_an_alarm(tmp_path):
    """Finding 5: `thermocouple-open:temp_tc` (`io read` shows open_circuit)."""
    from guidelube_tools.sim.schedule import default_schedule

    r = _sim_rig(tmp_path, schedule=default_schedule(job_s=3600.0),
                 faults=["thermocouple-open:temp_tc"])
    try:
        r.run_for(10)
        alarms = {a["code"]: a["message"] for a in r.store.active_alarms()}
        assert "temp_tc open_circuit" in alarms.get("sensor_temperature", "")
        r.sim.clear("thermocouple-open:temp_tc")
        r.run_for(10)
        assert "sensor_temperature" not in r.store.active_codes()
    finally:
        r.close()


# -- finding 11 (part): a planned end in a pump phase --------------------------------------
def test_a_run_that_ends_in_a_pump_phase_finishes_it_and_counts_its_oil(rig):
    r = rig()
    r.job(5)  # 28 s at level 5 (IM of level 3 here: R < 1 gives less, still > 5 s)
    start = r.clock.time()
    r.ctl.run(until=start + 5.0)  # the first cycle starts at once and pumps past the end
    from guidelube.state import open_readonly

    store = open_readonly(r.cfg.state.db_path)  # run() closed the controller's own
    try:
        cycles = store.cycles(limit=10)
        assert [c["status"] for c in cycles] == ["completed"] and cycles[0]["on_s"] > 5.0
        assert store.counters()["total"]["all"]["oil_ml"] == pytest.approx(cycles[0]["oil_ml"])
    finally:
        store.close()


# -- finding 7: plausibility ---------------------------------------------------------------
def test_a_clamp_reading_low_is_alarmed_and_falls_back_instead_of_dosing_less(rig):
    r = rig()
    r.job(3)
    # a clamp reading at 45 %: still above the cut detection (1 A), R below the floor 0.5
    r.io.im_a = 1.05
    r.run_for(1400)
    later = r.cycles()[1:]
    assert later and all(c["mode"] == "ordinary" and c["pri_s"] == 30.0 for c in later)
    alarm = {a["code"]: a["message"] for a in r.store.active_alarms()}
    assert "a current clamp reading low" in alarm["implausible_current"]
    assert "IM 1.05 A" in alarm["implausible_current"]
    r.io.im_a = 2.47  # plausible again: back to smart after the hysteresis
    r.run_for(4 * 340)
    assert r.cycles()[-1]["mode"] == "smart"
    assert "implausible_current" not in r.store.active_codes()


def test_a_job_whose_conditions_disagree_with_the_current_drawn_is_flagged(rig):
    r = rig()
    r.job(1)  # the job says finishing (I_dry about 1.5 A) ...
    r.io.im_a = 3.6  # ... while the machine draws a roughing current
    r.run_for(700)
    alarm = {a["code"]: a["message"] for a in r.store.active_alarms()}
    assert "job command conditions disagree with what the machine draws" in \
        alarm["implausible_current"]
    assert r.cycles()[-1]["mode"] == "ordinary"


def test_plausible_currents_raise_nothing(rig):
    r = rig(supervision={"plausible_ratio_min": 0.5, "plausible_ratio_max": 1.5})
    r.job(3)
    r.run_for(1400)
    assert {c["mode"] for c in r.cycles()} == {"smart"}
    assert not any(a["code"] == "implausible_current" for a in r.store.alarms())
