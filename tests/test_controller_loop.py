"""The control loop's decisions over simulated time (SimulatedClock, scripted signals):
the source's five levels, ordinary and shadow modes, fallback and its hysteresis, faults
in the middle of a cycle, restart, commands. Each test runs hours of machine time in well
under a second; the Modbus round trip is covered by test_controller_sim.py."""

from __future__ import annotations

import json
from dataclasses import replace

import pytest
from controller_support import (
    LEVELS,
    SOURCE_OIL_ML,
    SOURCE_PRI_S,
    ScriptedMachine,
    base_config,
)
from guidelube.clock import SimulatedClock
from guidelube.controller.loop import Controller
from guidelube.controller.models import ModelSet
from guidelube.errors import GuidelubeError
from guidelube.state import StateStore

SMART_IM_A = [1.51, 1.78, 2.47, 2.58, 2.78]  # the source's measured IM per level (table 6)


def pump_phases(io) -> list[float]:
    """Durations of the ON phases the relay actually went through."""
    out, on_at = [], None
    for t, name, on in io.writes:
        if name != "pump_relay":
            continue
        if on and on_at is None:
            on_at = t
        elif not on and on_at is not None:
            out.append(t - on_at)
            on_at = None
    return out


class Rig:
    def __init__(self, tmp_path, mode="smart", clock=None, rollout=None, **sections):
        self.cfg = base_config(tmp_path, **sections)
        self.clock = clock or SimulatedClock(1_800_000_000.0)
        self.io = ScriptedMachine(self.clock)
        self.store = StateStore(self.cfg.state.db_path, machine="m1")
        self.ctl = Controller(self.cfg, self.io, self.clock, self.store,
                              ModelSet.load(self.cfg.models), mode=mode, rollout=rollout)
        self.ctl.start()

    def run_for(self, seconds: float) -> None:
        end = self.clock.time() + seconds
        while self.clock.time() < end:
            self.ctl.step()
            self.clock.advance(self.cfg.controller.poll_period_s)

    def job(self, level: int) -> None:
        s, d, f = LEVELS[level - 1]
        assert self.ctl.handle_command("job", {"speed_rpm": s, "doc_mm": d,
                                               "feed_mm_rev": f})["ok"]
        self.io.im_a = SMART_IM_A[level - 1]

    def cycles(self):
        return list(reversed(self.store.cycles(limit=10_000)))

    def close(self):
        self.ctl.close()


@pytest.fixture
def rig(tmp_path):
    rigs = []

    def make(**kw):
        r = Rig(tmp_path, **kw)
        rigs.append(r)
        return r

    yield make
    for r in rigs:
        r.close()


def test_smart_mode_gives_the_source_pri_and_oil_at_all_five_levels(rig):
    r = rig()
    steady = {}
    for level in range(1, 6):
        r.job(level)
        r.run_for(3 * 340)  # the first cycle of a job has no IM yet: R = 1
        last = [c for c in r.cycles() if c["status"] == "completed"][-1]
        steady[level] = (last["level"], last["pri_s"], last["oil_ml"])
    assert [steady[k][0] for k in range(1, 6)] == [1, 2, 3, 4, 5]
    assert [steady[k][1] for k in range(1, 6)] == SOURCE_PRI_S
    assert [round(steady[k][2], 6) for k in range(1, 6)] == SOURCE_OIL_ML


def test_ordinary_mode_pumps_30_s_54_ml_whatever_the_level(rig):
    r = rig(mode="ordinary")
    r.job(1)
    r.run_for(2000)
    done = [c for c in r.cycles() if c["status"] == "completed"]
    assert len(done) >= 5
    assert {(c["pri_s"], c["oil_ml"], c["mode"]) for c in done} == {(30.0, 54.0, "ordinary")}


def test_shadow_mode_pumps_ordinary_and_records_what_smart_would_do(rig):
    r = rig(mode="shadow")
    r.job(4)
    r.run_for(3 * 340)
    done = [c for c in r.cycles() if c["status"] == "completed"]
    assert all(c["pri_s"] == 30.0 and c["run_mode"] == "shadow" for c in done)
    assert done[-1]["shadow"]["pri_s"] == 24.0 and done[-1]["shadow"]["level"] == 4
    assert pump_phases(r.io)[-1] == pytest.approx(30.0, abs=1.0)


def test_oil_counters_equal_the_sum_of_cycle_records(rig):
    r = rig()
    for level in (1, 3, 5, 2):
        r.job(level)
        r.run_for(1000)
    done = [c for c in r.cycles() if c["status"] != "pumping"]
    c = r.store.counters()
    assert c["total"]["all"]["oil_ml"] == pytest.approx(sum(x["oil_ml"] for x in done))
    assert c["total"]["all"]["cycles"] == len(done)
    assert sum(v["oil_ml"] for v in c["level"].values()) == pytest.approx(
        sum(x["oil_ml"] for x in done if x["level"] is not None))


def test_bad_z_current_falls_back_to_ordinary_with_alarm_and_returns_with_hysteresis(rig):
    r = rig(supervision={"healthy_cycles_to_return": 2})
    r.job(1)
    r.run_for(700)
    r.io.bad["z_current"] = "timeout"
    r.run_for(700)
    assert "untrusted_inputs" in r.store.active_codes()
    assert "sensor_z_current" in r.store.active_codes()
    fallback = [c for c in r.cycles() if c["mode"] == "ordinary"]
    assert fallback and "ordinary fallback" in fallback[0]["reasons"][0]
    assert "z_current z_current timeout" in fallback[0]["reasons"][0]
    del r.io.bad["z_current"]
    n_before = len(r.cycles())
    r.run_for(4 * 340)
    after = r.cycles()[n_before:]
    # hysteresis: the first healthy decision stays ordinary, the second is smart again
    assert [c["mode"] for c in after[:3]] == ["ordinary", "smart", "smart"]
    assert "recovering (1/2 healthy)" in after[0]["reasons"][0]
    assert "untrusted_inputs" not in r.store.active_codes()


def test_unknown_cutting_conditions_mean_ordinary_mode_with_the_reason(rig):
    r = rig()
    r.run_for(400)  # no job command, no default conditions
    first = r.cycles()[0]
    assert first["mode"] == "ordinary" and first["pri_s"] == 30.0
    assert "cutting conditions unknown" in first["reasons"][0]


def test_conditions_far_outside_the_training_range_are_not_trusted(rig):
    r = rig()
    r.ctl.handle_command("job", {"speed_rpm": 3000, "doc_mm": 0.5, "feed_mm_rev": 0.1})
    r.run_for(400)
    first = r.cycles()[0]
    assert first["mode"] == "ordinary"
    assert "speed_rpm = 3000 far outside the trained range 250..1000" in first["reasons"][0]


def test_sensor_failing_mid_cycle_still_ends_the_pump_phase_on_time(rig):
    r = rig()
    r.job(3)  # 20 s at level 3 (R = 1 on the first cycle)
    r.run_for(5)
    assert r.io.coils["pump_relay"]
    r.io.bad["z_current"] = "timeout"
    r.run_for(30)
    assert not r.io.coils["pump_relay"]
    assert pump_phases(r.io) == [pytest.approx(20.0, abs=1.0)]


def test_pressure_not_reached_stops_pump_raises_alarm_output_and_retries(rig):
    r = rig(pump={"retries": 1, "retry_delay_s": 60.0, "min_off_s": 0.0,
                  "pressure_alarm_s": 8.0})
    r.job(5)
    r.io.pressure_follows_pump = False  # dead pump: the switch never closes
    r.run_for(12)
    assert not r.io.coils["pump_relay"]
    assert r.io.coils["alarm_output"]
    assert "pressure_not_reached" in r.store.active_codes()
    first = r.cycles()[0]
    assert first["status"] == "aborted" and first["on_s"] == pytest.approx(8.0, abs=1.0)
    r.run_for(75)  # retry after 60 s: one more attempt, then latched
    assert r.cycles()[-1]["status"] == "aborted" and len(r.cycles()) == 2
    r.run_for(600)
    assert len(r.cycles()) == 2 and not r.io.coils["pump_relay"]  # latched until ack
    r.io.pressure_follows_pump = True
    r.ctl.handle_command("alarm-ack", {})
    r.run_for(30)
    assert len(r.cycles()) == 3 and r.cycles()[-1]["status"] == "completed"
    assert "pressure_not_reached" not in r.store.active_codes()
    assert not r.io.coils["alarm_output"]


def test_pressure_switch_closed_before_start_is_an_alarm(rig):
    r = rig()
    r.job(1)
    r.io.pressure_follows_pump = False
    r.io.values["pressure"] = True
    r.run_for(3)
    assert "pressure_before_start" in r.store.active_codes()


def test_low_level_is_debounced_per_cycle_and_a_slosh_does_not_latch(rig):
    r = rig(pump={"low_level_debounce": 3})
    r.job(1)
    for _ in range(20):  # sloshing: low on alternate polls never counts to 3
        r.io.values["low_level"] = not r.io.values["low_level"]
        r.run_for(1)
    assert "low_level" not in r.store.active_codes()
    r.io.values["low_level"] = True
    r.run_for(3)
    assert "low_level" in r.store.active_codes() and r.io.coils["alarm_output"]
    r.io.values["low_level"] = False
    r.run_for(3)
    assert "low_level" not in r.store.active_codes()
    used = r.store.reservoir()["used_ml"]
    assert used > 0  # open for a moment (a bouncing float): the estimate is kept


def test_a_low_level_switch_bounce_keeps_the_reservoir_estimate_a_refill_resets_it(rig):
    r = rig(pump={"low_level_debounce": 2, "refill_detect_s": 120.0})
    r.job(1)
    r.run_for(700)
    used = r.store.reservoir()["used_ml"]
    assert used > 0
    r.io.values["low_level"] = True
    r.run_for(5)
    assert "low_level" in r.store.active_codes()
    # systemd's STATUS= follows the mode and the alarms
    assert r.ctl.status_text() == "smart; alarms: low_level"
    for _ in range(5):  # the float bounces: open 60 s, closed again, several times
        r.io.values["low_level"] = False
        r.run_for(60)
        r.io.values["low_level"] = True
        r.run_for(3)
    assert r.store.reservoir()["used_ml"] >= used  # never reset to full by a bounce
    r.io.values["low_level"] = False  # refilled: open for good
    r.run_for(125)
    assert r.store.reservoir()["used_ml"] < used
    assert "low_level" not in r.store.active_codes()


def test_low_level_with_stop_action_keeps_the_pump_off_until_refilled(rig):
    r = rig(pump={"low_level_action": "stop", "low_level_debounce": 2})
    r.job(1)
    r.run_for(340)
    r.io.values["low_level"] = True
    r.run_for(700)
    n = len(r.cycles())
    assert not r.io.coils["pump_relay"] and r.ctl.cycle.state.phase.value == "fault"
    r.io.values["low_level"] = False
    r.run_for(5)
    assert len(r.cycles()) == n + 1


def test_over_temperature_lubricates_at_the_highest_level_until_clear(rig):
    r = rig()
    r.job(1)
    r.io.values["TC"] = 30.0
    r.io.values["TD"] = 46.5
    r.run_for(340)
    first = r.cycles()[0]
    assert first["level"] == 5 and first["pri_s"] == 30.0
    assert "over-temperature" in first["reasons"][0]
    assert "over_temperature" in r.store.active_codes()
    r.io.values["TD"] = 43.0
    r.run_for(700)
    assert r.cycles()[-1]["level"] == 1
    assert "over_temperature" not in r.store.active_codes()


def test_over_temperature_relative_to_ambient(rig):
    r = rig(supervision={"over_temperature_c": None, "over_temperature_rise_c": 10.0},
            controller={"signals": {"z_current": "z_current", "pump_relay": "pump_relay",
                                    "temperatures": ["TC"], "ambient_temperature": "amb"}})
    r.job(1)
    r.io.values.update(TC=33.0, amb=22.0)
    r.run_for(5)
    assert "over_temperature" in r.store.active_codes()


def test_stuck_relay_is_detected_from_the_pressure_switch(rig):
    r = rig(supervision={"stuck_detect_s": 5.0})
    r.job(1)
    r.io.pressure_follows_pump = False
    r.io.values["pressure"] = True  # still pressurised long after OFF
    r.run_for(40)
    assert "relay_stuck" in r.store.active_codes()


def test_idle_machine_skips_cycles_and_lubricates_once_when_motion_resumes(rig):
    r = rig(supervision={"idle_after_s": 600.0, "lube_on_resume_after_s": 1200.0})
    r.job(1)
    r.run_for(400)
    n = len(r.cycles())
    r.io.moving = False
    r.run_for(3 * 3600)
    idle_cycles = len(r.cycles()) - n
    assert idle_cycles <= 2  # the ones due before idle_after_s
    r.io.moving = True
    r.run_for(5)
    last = r.cycles()[-1]
    assert last["status"] == "pumping"
    assert "motion resumed after" in last["reasons"][0]


def test_restart_resumes_the_remaining_pump_time_and_never_doubles_a_cycle(tmp_path):
    clock = SimulatedClock(1_800_000_000.0)
    r = Rig(tmp_path, clock=clock)
    r.job(3)
    r.run_for(10)  # 10 s into a 20 s pump phase
    assert r.io.coils["pump_relay"]
    r.store.conn.close()  # "killed": no shutdown path runs, the relay is left ON
    r.ctl.relay._stop.set()
    r2 = Rig(tmp_path, clock=clock)
    try:
        assert r2.io.writes[0][1:] == ("pump_relay", False)  # OFF first, at start
        r2.run_for(15)
        cycles = r2.cycles()
        assert len(cycles) == 1 and cycles[0]["status"] == "completed"
        # oil is what the relay did: confirmed ON 0-9 s (the last poll before the kill,
        # stored then) and 10-20 s after the restart; the second after the last poll no
        # process saw
        assert cycles[0]["oil_ml"] == pytest.approx(19.0 * 1.8)
        assert r2.store.counters()["total"]["all"]["cycles"] == 1
    finally:
        r2.close()


def test_lube_now_runs_one_bounded_manual_cycle_and_refuses_while_pumping(rig):
    r = rig()
    r.job(1)
    r.run_for(100)  # in the pause
    assert r.ctl.handle_command("lube-now", {"seconds": 5})["ok"]
    assert r.io.coils["pump_relay"]
    with pytest.raises(GuidelubeError, match="a pump cycle is running"):
        r.ctl.handle_command("lube-now", {})
    # a bad argument gets the argument's answer whatever the pump is doing
    with pytest.raises(GuidelubeError, match="must be > 0 and <= 60"):
        r.ctl.handle_command("lube-now", {"seconds": 61})
    r.run_for(10)
    assert r.cycles()[-1]["on_s"] == pytest.approx(5.0)
    with pytest.raises(GuidelubeError, match="must be > 0 and <= 60"):
        r.ctl.handle_command("lube-now", {"seconds": 900})


def test_bad_commands_change_nothing(rig):
    r = rig()
    r.job(2)
    with pytest.raises(GuidelubeError, match="job doc_mm = -1: must be a number > 0"):
        r.ctl.handle_command("job", {"speed_rpm": 500, "doc_mm": -1, "feed_mm_rev": 0.1})
    with pytest.raises(GuidelubeError, match="mode = 'turbo'"):
        r.ctl.handle_command("mode", {"mode": "turbo"})
    assert r.ctl.job == {"speed_rpm": 750.0, "doc_mm": 0.5, "feed_mm_rev": 0.25}
    assert r.ctl.mode == "smart"


def test_mode_command_is_kept_across_restart(tmp_path):
    r = Rig(tmp_path)
    r.ctl.handle_command("mode", {"mode": "shadow"})
    r.close()
    r2 = Rig(tmp_path, mode=None)
    try:
        assert r2.ctl.mode == "shadow"
    finally:
        r2.close()


def test_reservoir_refilled_command_resets_the_estimate(rig):
    r = rig()
    r.job(1)
    r.run_for(400)
    assert r.store.reservoir()["used_ml"] > 0
    r.ctl.handle_command("reservoir-refilled", {})
    assert r.store.reservoir()["used_ml"] == 0


def test_signed_model_update_is_staged_activated_between_cycles_and_committed(tmp_path):
    from datetime import UTC, datetime, timedelta

    from controller_support import SOURCE_DATA, grid_model
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
    from guidelube.fis import FisModel, dump_fis_bytes
    from guidelube.rollout import Rollout
    from guidelube.signing import TrustStore, sign_envelope

    clock = SimulatedClock(1_800_000_000.0)
    key = Ed25519PrivateKey.generate()
    rollout = Rollout(tmp_path / "rollout", TrustStore.of(key.public_key()),
                      machine_type="okuma-lb15-ii", trial_cycles=2, time=clock.time)
    r = Rig(tmp_path, clock=clock, rollout=rollout)
    try:
        r.job(1)
        r.run_for(400)
        assert r.cycles()[-1]["pri_s"] == 10.0  # F_dry 510.3 N: level 1
        # a new friction model that reads 10 N higher: 520.3 N is level 2 (15 s)
        data = grid_model(SOURCE_DATA / "table_4_6_friction.csv", "FKZ_N", "friction", "F_dry_N")
        data["rules"]["consequents"] = [[c[0] + 10.0] for c in data["rules"]["consequents"]]
        body = dump_fis_bytes(FisModel.model_validate(data))
        now = datetime.fromtimestamp(clock.time(), UTC)
        env = sign_envelope(body, key, model_id="fric-2", role="friction", axis="z", version=2,
                            machine_type="okuma-lb15-ii", created=now,
                            expires=now + timedelta(days=30))
        reply = r.ctl.handle_command("fis-update", {"envelope": env})
        assert reply["ok"] and reply["action"] == "staged"
        with pytest.raises(GuidelubeError):  # the same version again: rollback protection
            r.ctl.handle_command("fis-update", {"envelope": env})
        r.run_for(4 * 340)
        pris = [c["pri_s"] for c in r.cycles()]
        assert 15.0 in pris and pris[-1] == 15.0
        actions = [json.loads(p)["action"] for (p,) in r.store.conn.execute(
            "SELECT payload FROM outbox WHERE kind = 'rollout' ORDER BY row_id")]
        assert actions[:2] == ["staged", "rejected"]
        assert "activated" in actions and "committed" in actions
        assert r.store.models()["friction_z"]["identity"] == FisModel.model_validate(
            data).identity
    finally:
        r.close()


def test_model_roll_out_without_a_trust_store_is_refused(rig):
    r = rig()
    with pytest.raises(GuidelubeError, match="model roll-out is not configured"):
        r.ctl.handle_command("fis-update", {"envelope": {}})


def test_x_axis_configured_too_the_longer_pri_wins(tmp_path):
    f = tmp_path / "models" / "friction.json"
    i = tmp_path / "models" / "current.json"
    r = Rig(tmp_path, models={"friction_x": str(f), "current_x": str(i)},
            controller={"poll_period_s": 1.0, "signals": {
                "z_current": "z_current", "x_current": "x_current",
                "pump_relay": "pump_relay"}})
    try:
        r.job(4)  # Z: IM 2.58 / I_dry 2.62 -> R 0.98 -> 24 s
        r.io.values["x_current"] = 2.7  # X: IM above I_dry -> R = 1 -> 25 s
        r.run_for(3 * 340)
        last = [c for c in r.cycles() if c["status"] == "completed"][-1]
        assert last["pri_s"] == 25.0 and last["inputs"]["axis"] == "x"
        assert last["inputs"]["im_z_a"] == pytest.approx(2.58)
        # X now R = 0.61 -> about 15 s: Z's 24 s wins (an R below [supervision]
        # plausible_ratio_min, 0.5, would be an implausible current: ordinary fallback)
        r.io.values["x_current"] = 1.6
        r.run_for(3 * 340)
        last = [c for c in r.cycles() if c["status"] == "completed"][-1]
        assert last["pri_s"] == 24.0 and last["inputs"]["axis"] == "z"
    finally:
        r.close()


def test_an_exception_in_the_loop_still_runs_the_shutdown_path_relay_off(tmp_path):
    r = Rig(tmp_path)
    r.job(3)
    r.run_for(5)
    assert r.io.coils["pump_relay"]

    def broken():
        raise RuntimeError("adapter bug")

    r.io.read_all = broken
    with pytest.raises(RuntimeError, match="adapter bug"):
        r.ctl.run(max_ticks=3)
    assert not r.io.coils["pump_relay"] and r.io.closed
    assert r.ctl.shutdown.done
    r.ctl.close()  # a second close is harmless


def test_unreadable_pressure_switch_is_not_taken_for_a_dead_pump(rig):
    r = rig()
    r.job(5)
    r.io.bad["pressure"] = "timeout"
    r.run_for(40)
    assert "pressure_not_reached" not in r.store.active_codes()
    assert r.cycles()[0]["status"] == "completed"


def test_low_level_stop_survives_restart_and_clears_when_refilled(tmp_path):
    clock = SimulatedClock(1_800_000_000.0)
    r = Rig(tmp_path, clock=clock, pump={"low_level_action": "stop", "low_level_debounce": 2})
    r.job(1)
    r.run_for(340)
    r.io.values["low_level"] = True
    r.run_for(10)
    assert r.ctl.cycle.state.phase.value == "fault"
    r.close()
    r2 = Rig(tmp_path, clock=clock, pump={"low_level_action": "stop", "low_level_debounce": 2})
    try:
        r2.io.values["low_level"] = True
        r2.run_for(400)
        assert r2.ctl.cycle.state.phase.value == "fault" and not r2.io.coils["pump_relay"]
        r2.io.values["low_level"] = False  # refilled
        r2.run_for(5)
        assert r2.ctl.cycle.state.phase.value == "pumping"
    finally:
        r2.close()


def test_no_valid_model_means_ordinary_mode_with_the_reason_and_an_alarm(tmp_path):
    bad = tmp_path / "broken.json"
    bad.write_text('{"format": "guidelube-fis", "format_version": 99}')
    r = Rig(tmp_path, models={"friction_z": str(bad)})
    try:
        r.job(2)
        r.run_for(20)
        first = r.cycles()[0]
        assert first["mode"] == "ordinary" and first["pri_s"] == 30.0
        assert "no valid friction_z model" in first["reasons"][0]
        alarms = {a["code"]: a["message"] for a in r.store.active_alarms()}
        assert "broken.json" in alarms["model_invalid"]
    finally:
        r.close()


class _Killed(BaseException):
    """The process dies here: nothing after it runs, no shutdown path."""


def test_kill_between_a_cycle_end_and_the_next_start_in_one_tick_loses_no_cycle_number(
        tmp_path):
    """A late tick (a stall, or the first tick after a restart) can see the pump phase and
    the pause both over: one tick ends cycle N and starts N+1. Cycle N's end is committed
    first; killed right after it, before N+1's record, the stored state must not already
    be N+1 pumping (a restart would then take N+1 as pumped and go on at N+2: a cycle
    number, and its lube event, never recorded)."""
    clock = SimulatedClock(1_800_000_000.0)
    r = Rig(tmp_path, clock=clock, mode="ordinary")
    r.job(1)
    r.run_for(10)  # cycle 1 pumping
    assert r.io.coils["pump_relay"] and r.cycles()[-1]["cycle_no"] == 1
    d = r.ctl.cycle.state.decision
    clock.advance(d.pri_s + d.pause_s + 5)  # a stall: the pump phase and the pause are over

    def killed(*a, **kw):
        raise _Killed

    r.store.begin_cycle = killed
    with pytest.raises(_Killed):
        r.ctl.step()  # cycle 1's end committed, killed before cycle 2's record
    assert [(c["cycle_no"], c["status"]) for c in r.cycles()] == [(1, "completed")]
    r.store.conn.close()
    r.ctl.relay._stop.set()
    r2 = Rig(tmp_path, clock=clock, mode="ordinary")
    try:
        r2.run_for(3 * (d.pri_s + d.pause_s))
        nos = [c["cycle_no"] for c in r2.cycles()]
        assert len(nos) >= 3 and nos == list(range(1, len(nos) + 1))
        assert r2.store.counters()["total"]["all"]["cycles"] == \
            sum(c["status"] != "pumping" for c in r2.cycles())
    finally:
        r2.close()


def test_a_reading_taken_by_this_poll_is_not_stale_however_long_the_poll_took(rig):
    """The age of a reading is judged at the tick's time: a poll of several modules that
    takes longer than stale_after_s (a module timing out; a loaded box on a x100 clock,
    where 50 ms of wall time is 5 machine seconds) still delivers this poll's values, not
    stale ones (which made sensor alarms and an ordinary fallback out of a slow poll)."""
    r = rig()
    r.job(3)
    read = r.io.read_all
    stale_after = r.cfg.supervision.stale_after_s

    def slow_read_all():  # each reading stamped at its read, then the poll goes on
        out = {n: replace(v, mono=r.clock.monotonic()) for n, v in read().items()}
        r.clock.advance(stale_after + 1.0)
        return out

    r.io.read_all = slow_read_all
    r.run_for(3 * 340)
    assert not {"sensor_z_current", "untrusted_inputs"} & r.store.active_codes()
    done = [c for c in r.cycles() if c["status"] == "completed"]
    assert done and done[-1]["mode"] == "smart" and done[-1]["level"] == 3


class _Welded(ScriptedMachine):
    """The pump module acknowledges OFF writes and does not apply them while `welded`."""

    welded = False

    def write_coil(self, name, on):
        if name == "pump_relay" and not on and self.welded:
            self.writes.append((self.clock.time(), name, on))
            return self._Reading(name, True, "", self._Quality.good, self.clock.time())
        return super().write_coil(name, on)


def test_a_phase_whose_off_does_not_read_back_is_recorded_with_the_on_time_until_it_does(
        tmp_path):
    """Oil is what the relay did after the phase too: a welded relay's phase was recorded
    at its OFF request (30 s) while the relay ran on until the module dropped it."""
    r = Rig(tmp_path, mode="ordinary")
    try:
        r.io = _Welded(r.clock)
        r.ctl.close()
        r.store = StateStore(r.cfg.state.db_path, machine="m1")
        r.ctl = Controller(r.cfg, r.io, r.clock, r.store, ModelSet.load(r.cfg.models),
                           mode="ordinary")
        r.ctl.start()
        r.job(1)
        while not r.io.coils["pump_relay"]:
            r.run_for(1)
        r.io.welded = True
        r.run_for(45)  # the 30 s phase is over; its OFF does not read back
        assert r.io.coils["pump_relay"]
        assert [c["status"] for c in r.cycles()] == ["pumping"]  # not recorded yet
        assert "relay_unconfirmed" in r.store.active_codes()
        r.io.welded = False  # the module's watchdog dropped it (or the weld let go)
        r.run_for(5)
        c = r.cycles()[0]
        assert c["status"] == "completed"
        # ON from the phase's start until the OFF read back: 30 s and about 15 more
        assert 44.0 <= c["on_s"] <= 52.0, c
        assert c["oil_ml"] == pytest.approx(c["on_s"] * 1.8, rel=1e-6)
    finally:
        r.close()


def test_a_pump_without_pressure_is_cut_at_pressure_alarm_s_even_with_a_slower_poll(tmp_path):
    """The pressure deadline was judged at polls: with a 19 s poll and pressure_alarm_s 15
    a dry pump ran 19 s. The loop now ticks at the deadline, reading every signal afresh."""
    r = Rig(tmp_path, mode="ordinary", controller={"poll_period_s": 19.0},
            pump={"pressure_alarm_s": 15.0})
    try:
        r.io.pressure_follows_pump = False
        r.io.values["pressure"] = False
        r.job(1)
        r.ctl.run(for_s=120)
        phases = pump_phases(r.io)
        assert phases, r.io.writes
        assert phases[0] == pytest.approx(15.0, abs=0.01), phases
        store = StateStore(r.cfg.state.db_path, machine="m1")  # run() closed its own
        try:
            assert "pressure_not_reached" in {a["code"] for a in store.active_alarms()}
        finally:
            store.close()
    finally:
        r.close()


@pytest.mark.parametrize("code", ["records_lost", "cycle_record_repaired", "state_reset"])
def test_alarm_ack_clears_an_alarm_that_reports_a_past_event(rig, code):
    # a third cold attack: records_lost, latched across restarts, stayed active after
    # alarm-ack (no rule judges a past event), the alarm output lit for good
    r = rig()
    r.store.raise_alarm(code, "a past event", r.clock.time())
    assert r.ctl.handle_command("alarm-ack", {})["ok"]
    assert code not in r.store.active_codes()
