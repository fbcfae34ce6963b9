"""The controller end to end over Modbus TCP on loopback: the real adapter (ModbusIO)
against the simulator (SimServer), in one process, on a SimulatedClock that both share, so
hours of machine time take seconds. Faults are injected through the simulator."""

from __future__ import annotations

import pytest
from controller_support import SOURCE_OIL_ML, SOURCE_PRI_S, sim_controller_data
from guidelube.clock import SimulatedClock
from guidelube.config import parse_config
from guidelube.controller.loop import Controller
from guidelube.controller.models import ModelSet
from guidelube.core.control_law import decide
from guidelube.inputs import open_inputs
from guidelube.state import StateStore

pytest.importorskip("guidelube_tools.sim.server")
from guidelube_tools.sim.schedule import Job, Schedule, default_schedule  # noqa: E402
from guidelube_tools.sim.server import SimServer  # noqa: E402

START = 1_800_000_000.0


class SimRig:
    def __init__(self, tmp_path, schedule, mode="smart", faults=(), **sections):
        self.clock = SimulatedClock(START)
        self.sim = SimServer(parse_config(sim_controller_data(tmp_path, 1)).io,
                             clock=self.clock, schedule=schedule, faults=faults,
                             initial_film=0.7)
        self.sim.start()
        self.cfg = parse_config(sim_controller_data(tmp_path, self.sim.port, **sections))
        self.io = open_inputs(self.cfg.io, self.clock)
        self.io.open()
        self.io.arm_watchdog()
        self.store = StateStore(self.cfg.state.db_path, machine="lathe-1")
        self.ctl = Controller(self.cfg, self.io, self.clock, self.store,
                              ModelSet.load(self.cfg.models), mode=mode)
        self.ctl.start()

    def run_for(self, seconds: float) -> None:
        # as Controller.run ticks: every poll period, and at a pump phase's planned end
        end = self.clock.time() + seconds
        while self.clock.time() < end:
            t0 = self.clock.monotonic()
            self.ctl.step()
            self.clock.advance(self.ctl.next_tick_s(t0))

    def cycles(self):
        return list(reversed(self.store.cycles(limit=100_000)))

    def relay(self) -> bool:
        return bool(self.sim.state()["relay_on"]) if "relay_on" in self.sim.state() else \
            bool(self.sim.served()["pump_relay"])

    def close(self) -> None:
        try:
            self.ctl.close()
        finally:
            self.sim.stop()


@pytest.fixture
def sim_rig(tmp_path):
    rigs = []

    def make(schedule, **kw):
        r = SimRig(tmp_path / f"rig{len(rigs)}", schedule, **kw)
        rigs.append(r)
        return r

    yield make
    for r in rigs:
        r.close()


JOB_S = 1000.0


def _last_per_level(cycles, jobs_s=JOB_S):
    """The steady decision at each of the five levels: the last completed cycle that
    started inside each level's block of the default schedule."""
    out = {}
    for c in cycles:
        if c["status"] != "completed":
            continue
        block = int((c["started_at"] - START) // jobs_s)
        if block < 5:
            out[block + 1] = c
    return [out[k] for k in range(1, 6)]


@pytest.mark.parametrize("mode", ["smart", "ordinary", "shadow"])
def test_five_source_levels_end_to_end_over_modbus(sim_rig, mode):
    r = sim_rig(default_schedule(job_s=JOB_S, repeat=False), mode=mode,
                controller={"poll_period_s": 3.0})
    r.run_for(5 * JOB_S)
    steady = _last_per_level(r.cycles())
    if mode == "smart":
        assert [c["level"] for c in steady] == [1, 2, 3, 4, 5]
        assert [c["pri_s"] for c in steady] == SOURCE_PRI_S
        assert [round(c["oil_ml"], 6) for c in steady] == SOURCE_OIL_ML
    else:
        assert [(c["pri_s"], c["oil_ml"], c["mode"]) for c in steady] == \
            [(30.0, 54.0, "ordinary")] * 5
    if mode == "shadow":
        # what smart would do, measured on guideways that get the ordinary (larger) dose:
        # the levels are the source's; at 4 and 5 the fuller film lowers IM, so R and the
        # PRI may come out lower than under smart lubrication, never higher
        assert [c["shadow"]["level"] for c in steady] == [1, 2, 3, 4, 5]
        assert [c["shadow"]["pri_s"] for c in steady][:3] == SOURCE_PRI_S[:3]
        for c, src in zip(steady[3:], SOURCE_PRI_S[3:], strict=True):
            assert src - 2 <= c["shadow"]["pri_s"] <= src
            assert c["shadow"]["pri_s"] == decide(c["inputs"]["f_dry_z_n"],
                                                  c["inputs"]["im_z_a"],
                                                  c["inputs"]["i_dry_z_a"]).pri_s


def test_pressure_never_builds_stops_pump_alarms_and_retries(sim_rig):
    r = sim_rig(default_schedule(job_s=3600.0), faults=["pressure-never-builds"],
                pump={"pressure_alarm_s": 8.0, "retries": 1, "retry_delay_s": 60.0,
                      "min_off_s": 2.0})
    r.run_for(12)
    assert not r.sim.served()["pump_relay"]
    assert r.sim.served()["alarm_output"]
    assert "pressure_not_reached" in r.store.active_codes()
    r.run_for(200)
    assert [c["status"] for c in r.cycles()] == ["aborted", "aborted"]  # 1 try + 1 retry
    r.sim.clear("pressure-never-builds")
    r.ctl.handle_command("alarm-ack", {})
    r.run_for(40)
    assert r.cycles()[-1]["status"] == "completed"
    assert not r.sim.served()["alarm_output"]


def test_pressure_switch_closed_before_start_raises_alarm(sim_rig):
    r = sim_rig(default_schedule(job_s=3600.0), faults=["pressure-stuck-closed"])
    r.run_for(4)
    assert "pressure_before_start" in r.store.active_codes()


def test_stuck_pressure_switch_after_off_reports_stuck_relay(sim_rig):
    r = sim_rig(default_schedule(job_s=3600.0), supervision={"stuck_detect_s": 5.0})
    r.run_for(60)  # one pump phase done, pausing
    assert not r.sim.served()["pump_relay"]
    r.sim.inject("pressure-stuck-closed")
    r.run_for(20)
    assert "relay_stuck" in r.store.active_codes()


def test_low_level_switch_raises_debounced_alarm(sim_rig):
    r = sim_rig(default_schedule(job_s=3600.0), pump={"low_level_debounce": 3})
    r.run_for(10)
    r.sim.inject("low-level")
    r.run_for(4)  # two polls: not yet
    assert "low_level" not in r.store.active_codes()
    r.run_for(4)
    assert "low_level" in r.store.active_codes()
    assert r.sim.served()["alarm_output"]


def test_analog_module_offline_falls_back_to_ordinary_with_alarm(sim_rig):
    # a short Modbus timeout: the offline module's polls do not stall the test's wall time
    r = sim_rig(default_schedule(job_s=3600.0), controller={"poll_period_s": 5.0},
                io={"devices": {"ai": {"timeout_s": 0.1, "retries": 0}}})
    r.run_for(700)
    assert r.cycles()[-1]["mode"] == "smart"
    r.sim.inject("device-offline:ai")
    r.run_for(340)
    assert "untrusted_inputs" in r.store.active_codes()
    fallback = [c for c in r.cycles() if c["mode"] == "ordinary"]
    assert fallback and fallback[-1]["pri_s"] == 30.0
    assert "z_current" in fallback[-1]["reasons"][0]
    r.sim.clear("device-offline:ai")
    r.run_for(1400)
    assert r.cycles()[-1]["mode"] == "smart"
    assert "untrusted_inputs" not in r.store.active_codes()


def test_sensor_failing_mid_cycle_still_ends_pump_on_time(sim_rig):
    r = sim_rig(Schedule([Job("rough", 7200.0, 250.0, 1.5, 0.5, 220.0)]),
                io={"devices": {"ai": {"timeout_s": 0.1, "retries": 0}}})
    r.run_for(8)
    assert r.sim.served()["pump_relay"]
    r.sim.inject("device-offline:ai")
    r.run_for(40)
    assert not r.sim.served()["pump_relay"]
    first = r.cycles()[0]
    assert first["status"] == "completed" and first["on_s"] == first["pri_s"]


def test_over_temperature_lubricates_at_the_highest_level(sim_rig):
    # Tcr below the simulated guideway temperature: the rule trips on real readings
    r = sim_rig(default_schedule(job_s=3600.0), supervision={"over_temperature_c": 5.0})
    r.run_for(10)
    first = r.cycles()[0]
    assert first["level"] == 5 and first["pri_s"] == 30.0
    assert "over_temperature" in r.store.active_codes()


def test_thermocouple_open_circuit_is_not_used_as_a_temperature(sim_rig):
    r = sim_rig(default_schedule(job_s=3600.0), faults=["thermocouple-open:temp_tc"])
    r.run_for(10)
    assert "temp_tc" not in r.ctl.view["temperatures_c"]
    assert "temp_ta" in r.ctl.view["temperatures_c"]


def test_eight_hour_shift_mixed_schedule_no_cycle_missed_no_gap_oil_adds_up(sim_rig):
    jobs = [
        Job("finish", 2400.0, 1000.0, 0.5, 0.1, 147.5),
        Job("lunch", 1800.0, idle=True),
        Job("medium", 3000.0, 500.0, 1.0, 0.25, 220.0),
        Job("setup", 900.0, idle=True),
        Job("rough", 4800.0, 250.0, 1.5, 0.5, 220.0),
        Job("level 4", 3600.0, 500.0, 1.5, 0.4, 220.0),
        Job("level 2", 3300.0, 750.0, 0.5, 0.25, 147.5),
        Job("idle", 9000.0, idle=True),
    ]
    r = sim_rig(Schedule(jobs, repeat=False), supervision={
        "idle_after_s": 600.0, "max_gap_s": 1800.0, "lube_on_resume_after_s": 900.0},
        controller={"poll_period_s": 8.0})
    r.run_for(8 * 3600)
    cycles = r.cycles()
    assert all(c["status"] == "completed" for c in cycles)
    assert [c["cycle_no"] for c in cycles] == list(range(1, len(cycles) + 1))
    # while the machine is working no gap exceeds PRI + pause (+ one poll): none missed
    starts = [c["started_at"] for c in cycles]

    def working(a: float, b: float) -> bool:
        return all(not r.sim.machine.job_at(a + k * 10.0)[0].idle
                   for k in range(int((b - a) // 10) + 1))

    busy = [(b - a, a, b) for a, b in zip(starts, starts[1:], strict=False) if working(a, b)]
    assert len(busy) > 20
    worst = max(busy)
    assert worst[0] <= 30 + 300 + 8, [(c["cycle_no"], c["started_at"] - START, c["pri_s"],
                                       c["reasons"]) for c in cycles
                                      if worst[1] <= c["started_at"] <= worst[2]]

    c = r.store.counters()
    assert c["total"]["all"]["cycles"] == len(cycles)
    assert c["total"]["all"]["oil_ml"] == pytest.approx(sum(x["oil_ml"] for x in cycles))
    assert sum(v["oil_ml"] for v in c["mode"].values()) == pytest.approx(
        c["total"]["all"]["oil_ml"])
    # idle blocks are skipped: far fewer cycles than the fixed timer's 8 h / 330 s
    assert len(cycles) < 8 * 3600 / 330


def _first_recorded(r, limit_s: float):
    """Run until the first cycle is recorded (no longer `pumping`); the simulator's real
    pump ON time then (the relay OFF, the next phase not yet started)."""
    end = r.clock.time() + limit_s
    while r.clock.time() < end:
        r.run_for(0.5)
        cycles = r.cycles()
        if cycles and cycles[0]["status"] != "pumping":
            st = r.sim.state()
            assert not st["served"]["pump_relay"] or len(cycles) > 1, st
            return cycles[0], st["pump_on_time_s"]
    raise AssertionError(f"no cycle recorded within {limit_s} s: {r.cycles()}")


@pytest.mark.parametrize("reads", ["fine", "flapping"])
def test_a_relay_welded_into_its_phase_is_recorded_with_its_real_on_time(sim_rig, reads):
    """Oil is what the relay did: a relay welded 3 s into a 30 s phase (the module
    acknowledges the OFF, the relay stays ON until the module's watchdog drops it) was
    recorded near its OFF request (20-25 s for 29-30 s ON: a third cold attack). The record
    is the simulator's real ON time within a poll, whether the relay reads back fine or its
    module answers only now and then."""
    r = sim_rig(default_schedule(job_s=3600.0), mode="ordinary", faults=["relay-welded:3"],
                controller={"poll_period_s": 1.0},
                control={"ordinary_on_s": 30.0, "ordinary_off_s": 600.0},
                io={"devices": {"pump": {"timeout_s": 0.1, "retries": 0}}})
    if reads == "flapping":
        end = r.clock.time() + 30.0
        while r.clock.time() < end:  # the phase runs, then the module answers 2 s in 3
            r.run_for(1.0)
        for _ in range(4):
            r.sim.inject("device-offline:pump")
            r.run_for(1.0)
            r.sim.clear("device-offline:pump")
            r.run_for(2.0)
    cycle, real_on_s = _first_recorded(r, 200.0)
    assert real_on_s > 31.0, real_on_s  # the weld held it past its phase
    # within a poll, never more: it went OFF after the last poll that read it ON
    assert real_on_s - 1.0 - 1e-6 <= cycle["on_s"] <= real_on_s + 1e-6, (cycle, real_on_s)
    assert cycle["oil_ml"] == pytest.approx(cycle["on_s"] * 1.8, rel=1e-6)


def _restart(r, edit=None):  # type: ignore[no-untyped-def]
    """Stop the controller (its shutdown path) and start a new one on the same state;
    `edit` may change the stored state in between (a careless colleague's hand)."""
    import json
    import sqlite3

    r.ctl.close()
    if edit is not None:
        conn = sqlite3.connect(str(r.cfg.state.db_path))
        data = json.loads(conn.execute("SELECT state FROM cycle_state WHERE id = 1").fetchone()[0])
        edit(data)
        conn.execute("UPDATE cycle_state SET state = ? WHERE id = 1", (json.dumps(data),))
        conn.commit()
        conn.close()
    r.store = StateStore(r.cfg.state.db_path, machine="lathe-1")
    r.ctl = Controller(r.cfg, r.io, r.clock, r.store, ModelSet.load(r.cfg.models),
                       mode="ordinary")
    r.ctl.start()


def test_a_relay_stuck_after_its_off_is_not_switched_on_again_until_acknowledged(sim_rig):
    """A relay whose contact welded (its module reads the output back OFF, the pump runs
    on: the pressure switch says so) raised `relay_stuck`, and the next cycle switched it
    ON again (no latch). The pump now stays OFF, in fault, until `alarm-ack`, which does
    nothing while the switch still says the pump runs."""
    r = sim_rig(default_schedule(job_s=3600.0), mode="ordinary",
                faults=["relay-contact-welded:3"], controller={"poll_period_s": 1.0},
                control={"ordinary_on_s": 10.0, "ordinary_off_s": 60.0},
                supervision={"stuck_detect_s": 5.0})
    r.run_for(30)  # the phase's OFF read back OFF; the pump ran on
    assert r.sim.state()["values"]["pump_relay"] is False
    assert "relay_stuck" in r.store.active_codes()
    r.run_for(120)  # the next cycle was due 60 s after the first
    assert [c["cycle_no"] for c in r.cycles()] == [1], r.cycles()
    assert r.ctl.cycle.state.phase.value == "fault"
    _restart(r)  # a restart keeps the latch
    r.run_for(70)
    assert [c["cycle_no"] for c in r.cycles()] == [1]
    assert "relay_stuck" in r.store.active_codes()
    r.ctl.handle_command("alarm-ack", {})  # the pump still runs: stays latched
    r.run_for(10)
    assert [c["cycle_no"] for c in r.cycles()] == [1]
    assert "relay_stuck" in r.store.active_codes()
    r.sim.clear("relay-contact-welded")  # the contact lets go
    r.run_for(10)  # the pressure is relieved (the pump's hold_s)
    assert [c["cycle_no"] for c in r.cycles()] == [1]
    assert r.ctl.handle_command("alarm-ack", {})["ok"]
    r.run_for(5)
    assert "relay_stuck" not in r.store.active_codes()
    assert [c["cycle_no"] for c in r.cycles()] == [1, 2]


def test_a_relay_whose_off_reads_back_on_is_not_switched_on_again_until_acknowledged(
        sim_rig):
    """A welded relay (its OFF acknowledged, read back ON) ran on until the module's
    watchdog dropped it, and the next cycle switched it ON again, to run past its phase
    again (no latch). Its OFF reading back ON is `relay_stuck`, latched: no cycle until
    `alarm-ack` with the relay read back OFF."""
    r = sim_rig(default_schedule(job_s=3600.0), mode="ordinary", faults=["relay-welded:3"],
                controller={"poll_period_s": 1.0},
                control={"ordinary_on_s": 10.0, "ordinary_off_s": 30.0})
    r.run_for(14)  # the phase's OFF at 12 s read back ON
    assert r.sim.state()["values"]["pump_relay"] is True
    assert r.ctl.handle_command("alarm-ack", {})["ok"]  # the relay still ON: stays latched
    r.run_for(100)  # the module's watchdog dropped it; the next cycle was due at 42 s
    assert r.sim.state()["pump_starts"] == 1
    assert [c["cycle_no"] for c in r.cycles()] == [1]
    assert "relay_stuck" in r.store.active_codes()
    assert r.ctl.cycle.state.phase.value == "fault"
    r.sim.clear("relay-welded")  # repaired
    assert r.ctl.handle_command("alarm-ack", {})["ok"]
    r.run_for(5)
    assert "relay_stuck" not in r.store.active_codes()
    assert r.sim.state()["pump_starts"] == 2


@pytest.mark.parametrize("restart", [False, True])
def test_a_low_level_fault_and_its_refill_leave_the_stuck_relay_latched(sim_rig, restart):
    """A welded relay latched `relay_stuck`; a low level (action stop) came and went while
    it was latched, with a restart in it or not. Its release released the latch too (the
    cycle held one fault cause: the last): the pump started again three times. Each rule
    now releases only its own fault."""
    r = sim_rig(default_schedule(job_s=3600.0), mode="ordinary", faults=["relay-welded:3"],
                controller={"poll_period_s": 1.0},
                control={"ordinary_on_s": 10.0, "ordinary_off_s": 30.0},
                pump={"low_level_action": "stop"})
    r.run_for(14)  # the phase's OFF at 12 s read back ON: latched
    assert "relay_stuck" in r.store.active_codes()
    r.sim.clear("relay-welded")  # the weld lets go; the latch stays until alarm-ack
    r.sim.inject("low-level")
    r.run_for(20)
    if restart:
        _restart(r)
        r.run_for(10)
    r.sim.clear("low-level")
    r.run_for(120)  # the low level is over; two cycles would have been due
    assert r.sim.state()["pump_starts"] == 1
    assert "relay_stuck" in r.store.active_codes()
    assert r.ctl.cycle.state.phase.value == "fault"
    assert r.ctl.handle_command("alarm-ack", {})["ok"]  # the relay reads OFF: released
    r.run_for(5)
    assert "relay_stuck" not in r.store.active_codes()
    assert r.sim.state()["pump_starts"] == 2


def test_a_low_level_stop_held_across_a_restart_keeps_its_alarm_until_the_switch_reads_ok(sim_rig):
    """A restart while the low-level stop held: the pump stayed in fault (right) but the
    alarm and the alarm output were cleared as "its cause is gone" while the switch still
    read low (a second cold attack). The rule judges it again at every poll that reads low."""
    r = sim_rig(default_schedule(job_s=3600.0), mode="ordinary",
                pump={"low_level_action": "stop", "low_level_debounce": 2})
    r.sim.inject("low-level")
    r.run_for(20)
    assert "low_level" in r.store.active_codes()
    starts = r.sim.state()["pump_starts"]
    _restart(r)
    r.run_for(60)
    assert "low_level" in r.store.active_codes() and r.sim.served()["alarm_output"]
    assert r.sim.state()["pump_starts"] == starts
    r.sim.clear("low-level")
    r.run_for(10)
    assert "low_level" not in r.store.active_codes()
    r.run_for(60)
    assert r.sim.state()["pump_starts"] > starts


@pytest.mark.parametrize("causes", [["bogus"], [], ["pressure"]])
def test_a_stored_fault_no_rule_holds_is_dropped_and_the_pump_lubricates_again(sim_rig, causes):
    """A stored fault cause that no rule holds after a restart (a damaged or hand-edited
    state, a signal removed from the config) kept the pump in fault for ever with no
    alarm (a second cold attack: 0 starts in 240 s). It is dropped, and a fault no cause
    holds is over."""
    r = sim_rig(default_schedule(job_s=3600.0), mode="ordinary",
                pump={"low_level_action": "stop", "low_level_debounce": 2},
                control={"ordinary_on_s": 10.0, "ordinary_off_s": 30.0})
    r.sim.inject("low-level")
    r.run_for(20)
    assert r.ctl.cycle.state.phase.value == "fault"
    r.sim.clear("low-level")

    def edit(data):  # type: ignore[no-untyped-def]
        data["fault_causes"] = causes
        data["fault_cause"] = causes[0] if causes else None

    _restart(r, edit)
    starts = r.sim.state()["pump_starts"]
    r.run_for(90)
    assert r.sim.state()["pump_starts"] > starts
    assert r.ctl.cycle.state.phase.value != "fault"
