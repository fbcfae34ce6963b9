"""Issue 9 (never dry, never silent), the time, relay, alarm-output and storage rules of
docs/controller.md: each test is one finding of the issue, reproduced first on the code
before the fix. In-process on a SimulatedClock (scripted signals or the simulator over
Modbus TCP loopback); the restart and clock-step cases on real `guidelube run` processes
are in test_controller_time_process.py."""

from __future__ import annotations

import contextlib

import pytest
from controller_support import sim_controller_data
from guidelube.clock import SimulatedClock
from guidelube.config import parse_config
from guidelube.inputs import open_inputs
from guidelube.state import StateStore

pytest.importorskip("guidelube_tools.sim.server")
from guidelube_tools.sim.schedule import default_schedule  # noqa: E402
from guidelube_tools.sim.server import SimServer  # noqa: E402

START = 1_800_000_000.0


def test_a_failed_arming_of_the_module_watchdog_is_an_alarm_not_an_info_line(tmp_path):
    from guidelube.commands.run import WATCHDOG_ALARM, arm_watchdogs

    clock = SimulatedClock(START)
    sim = SimServer(parse_config(sim_controller_data(tmp_path, 1)).io, clock=clock,
                    schedule=default_schedule(job_s=600.0))
    sim.start()
    io = store = None
    try:
        cfg = parse_config(sim_controller_data(tmp_path, sim.port, io={"devices": {
            "pump": {"timeout_s": 0.1, "retries": 0}}}))
        io = open_inputs(cfg.io, clock)
        io.open()
        store = StateStore(cfg.state.db_path)
        sim.inject("device-offline:pump")  # the WAGO node does not answer the arming
        reports = arm_watchdogs(io, store, clock.time())
        assert [r.status for r in reports if r.device == "pump"] == ["failed"]
        alarm = {a["code"]: a for a in store.active_alarms()}[WATCHDOG_ALARM]
        assert alarm["message"].startswith("pump: ") and alarm["details"]["devices"] == ["pump"]
        sim.clear("device-offline:pump")
        clock.advance(60.0)  # past the adapter's backoff of the silent node
        assert [r.status for r in arm_watchdogs(io, store, clock.time())
                if r.device == "pump"] == ["armed"]
        assert WATCHDOG_ALARM not in store.active_codes()
    finally:
        if io is not None:
            io.close()
        if store is not None:
            store.close()
        sim.stop()


# -- the alarm output (finding 4) and the relay's alarm (finding 3), scripted signals ----
class LoopRig:
    def __init__(self, tmp_path, **sections):
        from controller_support import ScriptedMachine, base_config
        from guidelube.controller.loop import Controller
        from guidelube.controller.models import ModelSet

        self.cfg = base_config(tmp_path, **sections)
        self.clock = SimulatedClock(START)
        self.io = ScriptedMachine(self.clock)
        self.store = StateStore(self.cfg.state.db_path, machine="m1")
        self.ctl = Controller(self.cfg, self.io, self.clock, self.store,
                              ModelSet.load(self.cfg.models), mode="smart")
        self.ctl.start()
        self.ctl.handle_command("job", {"speed_rpm": 500.0, "doc_mm": 1.0,
                                        "feed_mm_rev": 0.25})

    def run_for(self, seconds: float) -> None:
        end = self.clock.monotonic() + seconds
        while self.clock.monotonic() < end:
            self.ctl.step()
            self.clock.advance(self.cfg.controller.poll_period_s)

    def close(self) -> None:
        self.ctl.close()


@pytest.fixture
def loop_rig(tmp_path):
    rigs = []

    def make(**sections):
        rigs.append(LoopRig(tmp_path / f"r{len(rigs)}", **sections))
        return rigs[-1]

    yield make
    for r in rigs:
        r.close()


def test_alarm_output_comes_back_every_poll_after_the_module_watchdog_resets_it(loop_rig):
    r = loop_rig(pump={"low_level_debounce": 2})
    r.io.values["low_level"] = True
    r.run_for(5)
    assert "low_level" in r.store.active_codes() and r.io.coils["alarm_output"]
    r.io.coils["alarm_output"] = False  # the I/O module's watchdog reset its outputs
    r.run_for(1)
    assert r.io.coils["alarm_output"], "alarm output left OFF through an active alarm"


@pytest.mark.parametrize("fault", ["sensor", "over_temperature"])
def test_every_alarm_drives_the_alarm_output(loop_rig, fault):
    r = loop_rig()
    r.run_for(5)
    assert not r.store.active_codes() and not r.io.coils["alarm_output"]
    if fault == "sensor":
        r.io.bad["z_current"] = "timeout"
        code = "sensor_z_current"
    else:
        r.io.values["TC"] = 80.0  # above over_temperature_c = 45
        code = "over_temperature"
    r.run_for(2)
    assert code in r.store.active_codes()
    assert r.io.coils["alarm_output"]


def test_alarm_output_named_as_the_pump_relay_never_switches_the_pump(loop_rig):
    from guidelube.config.controller import ControllerConfig

    r = loop_rig(pump={"low_level_debounce": 1})
    # the config check refuses this wiring; the runtime refuses it again (a config built
    # past the check, as here, must still never switch the pump outside its guard)
    ctl_cfg = r.cfg.controller
    signals = ctl_cfg.signals.model_copy(update={"alarm_output": "pump_relay"})
    r.ctl.sig = signals
    r.ctl.cfg = r.cfg.model_copy(update={"controller": ControllerConfig.model_construct(
        **(dict(ctl_cfg) | {"signals": signals}))})
    r.ctl.alarm_output.signal = signals.alarm_output  # the output part drives this name
    r.io.values["low_level"] = True  # an alarm: the alarm path would want its output ON
    r.run_for(40)  # the first cycle pumps and ends; then the pause
    assert "low_level" in r.store.active_codes()
    phase = r.ctl.cycle.state.phase.value
    assert phase == "pausing" and not r.io.coils["pump_relay"]
    writes = [on for _, name, on in r.io.writes if name == "pump_relay"]
    # the guard's writes only: OFF at start, ON for the cycle, OFF at its end
    assert writes == [False, True, False], writes


def test_a_relay_not_read_back_is_an_alarm_that_drives_the_alarm_output(loop_rig):
    r = loop_rig()
    r.run_for(40)  # one cycle done, pausing: relay OFF and read back
    assert r.ctl.cycle.state.phase.value == "pausing"
    assert r.ctl.relay.request(True)  # commanded ON: an OFF not read back may leave it ON
    real = r.io.write_coil

    def relay_read_back_fails(name, on):
        reading = real(name, on)
        if name != "pump_relay":
            return reading
        from guidelube.io.quality import Quality, Reading

        return Reading(name, None, "", Quality.timeout, reading.timestamp,
                       "no reply to read-back")

    r.io.write_coil = relay_read_back_fails
    r.ctl.relay.request(False)
    r.ctl.relay.force_off("test")  # an OFF that does not read back
    r.run_for(2)
    alarm = {a["code"]: a for a in r.store.active_alarms()}.get("relay_unconfirmed")
    assert alarm is not None and "OFF not read back" in alarm["message"]
    assert "no reply to read-back" in alarm["message"]
    assert r.io.coils["alarm_output"]
    r.io.write_coil = real
    r.run_for(2)
    assert "relay_unconfirmed" not in r.store.active_codes()


def test_an_off_not_answered_for_a_relay_read_back_off_and_not_commanded_on_is_no_alarm(
        loop_rig):
    """A relay read back OFF and not commanded ON since stays OFF when an OFF write gets
    no answer (nothing but the box switches it ON): not possibly ON, no alarm."""
    r = loop_rig()
    r.run_for(40)  # one cycle done, pausing: relay OFF and read back
    assert r.ctl.cycle.state.phase.value == "pausing"
    real = r.io.write_coil

    def no_reply(name, on):
        if name != "pump_relay":
            return real(name, on)
        from guidelube.io.quality import Quality, Reading

        return Reading(name, None, "", Quality.timeout, r.clock.time(), "no reply")

    r.io.write_coil = no_reply
    r.ctl.relay.force_off("test")
    r.run_for(2)
    assert not r.ctl.relay.is_on
    assert "relay_unconfirmed" not in r.store.active_codes()


# -- storage errors (the storage part of finding 9) ------------------------------------
class FullDiskStore(StateStore):
    """The real store, whose disk fills up on demand: every transaction fails as SQLite
    fails on a full disk (SQLITE_FULL), before anything is written."""

    full = False

    def transaction(self):  # type: ignore[override]
        import sqlite3
        from contextlib import contextmanager

        if self.full:
            @contextmanager
            def failing():
                raise sqlite3.OperationalError("database or disk is full")
                yield  # pragma: no cover

            return failing()
        return super().transaction()


def test_a_full_disk_at_the_cycle_end_keeps_the_relay_off_lubricates_and_records_later(
        tmp_path):
    from controller_support import ScriptedMachine, base_config
    from guidelube.controller.loop import Controller
    from guidelube.controller.models import ModelSet

    cfg = base_config(tmp_path)
    clock = SimulatedClock(START)
    io = ScriptedMachine(clock)
    store = FullDiskStore(cfg.state.db_path, machine="m1")
    ctl = Controller(cfg, io, clock, store, ModelSet.load(cfg.models), mode="smart")
    ctl.start()
    try:
        ctl.handle_command("job", {"speed_rpm": 500.0, "doc_mm": 1.0, "feed_mm_rev": 0.25})

        def run_for(seconds: float) -> None:
            end = clock.monotonic() + seconds
            while clock.monotonic() < end:
                ctl.step()
                clock.advance(1.0)

        run_for(5)
        assert ctl.cycle.pump_on and io.coils["pump_relay"]
        first_pri = ctl.cycle.state.decision.pri_s
        store.full = True  # the disk fills while cycle 1 pumps: its end cannot be committed
        run_for(60)
        assert ctl.cycle.state.phase.value == "pausing"
        assert not io.coils["pump_relay"], "relay not OFF after a failed end-of-cycle commit"
        assert "storage_error" in store.active_codes() and io.coils["alarm_output"]
        run_for(300)  # cycle 2 is due while the disk is still full: still lubricated
        ons = [t for t, name, on in io.writes if name == "pump_relay" and on]
        assert len(ons) == 2
        assert ctl.cycle.state.decision.mode == "ordinary"  # the maker's timer
        assert store.cycles(limit=10)[0]["cycle_no"] == 1  # nothing new on the disk yet
        store.full = False  # space again
        run_for(40)
        assert "storage_error" not in store.active_codes() and not io.coils["alarm_output"]
        cycles = list(reversed(store.cycles(limit=10)))
        assert [(c["cycle_no"], c["status"]) for c in cycles[:2]] == [
            (1, "completed"), (2, "completed")]
        assert cycles[0]["on_s"] == first_pri and cycles[0]["oil_ml"] > 0
        assert cycles[1]["pri_s"] == 30.0
        total = store.counters()["total"]["all"]
        assert total["cycles"] == len([c for c in cycles if c["status"] != "pumping"])
        assert total["oil_ml"] == pytest.approx(sum(c["oil_ml"] or 0 for c in cycles))
        history = [(a["code"], a["cleared_at"] is not None) for a in store.alarms()]
        assert ("storage_error", True) in history
    finally:
        ctl.close()


@pytest.mark.parametrize("step_s", [-3600.0, 3600.0, -30 * 365 * 86400.0])
def test_a_wall_step_while_pumping_changes_no_duration_only_stamps(loop_rig, step_s, caplog):
    """In-process twin of the process tests (SimulatedClock.step_wall): the pump phase and
    the pause keep their lengths on the monotonic clock, the web page's time left too."""
    import logging

    from guidelube.hmi.snapshot import build_snapshot

    r = loop_rig()
    r.run_for(5)
    pri = r.ctl.cycle.state.decision.pri_s
    with caplog.at_level(logging.WARNING, logger="guidelube.controller.loop"):
        r.clock.step_wall(step_s)
        r.run_for(1)
    assert r.ctl.wall_steps == [step_s]
    assert any("wall clock stepped" in m for m in caplog.messages)
    assert 0.0 < build_snapshot(r.ctl)["time_left_s"] <= pri
    r.run_for(pri)
    first = r.store.cycles(limit=5)[-1]
    assert first["status"] == "completed" and first["on_s"] == pri
    assert not r.io.coils["pump_relay"]
    r.run_for(250)  # inside the 300 s pause: no new cycle whichever way the wall went
    assert len(r.store.cycles(limit=5)) == 1
    r.run_for(60)
    assert len(r.store.cycles(limit=5)) == 2


def test_restart_on_the_same_boot_counts_the_downtime_and_after_a_reboot_lubricates_at_once(
        tmp_path):
    """The stored state is remaining seconds with the boot identity: a restarted process on
    the same boot goes on where the monotonic clock is (the down time counts); after a
    reboot (another boot identity, wall clock 30 years behind) the pause is over at once."""
    from controller_support import ScriptedMachine, base_config
    from guidelube.controller.loop import Controller
    from guidelube.controller.models import ModelSet

    cfg = base_config(tmp_path)
    clock = SimulatedClock(START)

    def controller():
        store = StateStore(cfg.state.db_path, machine="m1")
        ctl = Controller(cfg, ScriptedMachine(clock), clock, store,
                         ModelSet.load(cfg.models), mode="ordinary")
        ctl.start()
        return ctl, store

    def run(ctl, seconds):
        end = clock.monotonic() + seconds
        while clock.monotonic() < end:
            ctl.step()
            clock.advance(1.0)

    ctl, store = controller()
    run(ctl, 100)  # cycle 1: 30 s ON, pause until 330
    ctl.close()
    clock.advance(100.0)  # down 100 s, same boot
    ctl, store = controller()
    run(ctl, 120)  # at 320: still pausing
    assert len(store.cycles()) == 1
    run(ctl, 20)  # 330 passed: cycle 2
    assert len(store.cycles()) == 2
    run(ctl, 40)  # cycle 2 done, pausing
    ctl.close()
    clock.reboot(60.0, wall_step_s=-30 * 365 * 86400.0)
    ctl, store = controller()
    run(ctl, 3)
    assert len(store.cycles()) == 3, "no lubrication after a reboot with a stale clock"
    ctl.close()


@contextlib.contextmanager
def modbus_controller(tmp_path, **sections):
    """The controller in process on a SimulatedClock, talking Modbus TCP to the simulator:
    (clock, sim, cfg, ctl); closed and stopped on the way out."""
    from guidelube.controller.loop import Controller
    from guidelube.controller.models import ModelSet

    clock = SimulatedClock(START)
    sim = SimServer(parse_config(sim_controller_data(tmp_path, 1)).io, clock=clock,
                    schedule=default_schedule(job_s=3600.0), initial_film=0.7)
    sim.start()
    ctl = None
    try:
        cfg = parse_config(sim_controller_data(tmp_path, sim.port, **sections))
        io = open_inputs(cfg.io, clock)
        io.open()
        ctl = Controller(cfg, io, clock, StateStore(cfg.state.db_path), ModelSet.load(
            cfg.models))
        ctl.start()
        yield clock, sim, cfg, ctl
    finally:
        if ctl is not None:
            ctl.close()
        sim.stop()


def test_alarm_output_reset_by_the_module_comes_back_at_the_next_poll_over_modbus(tmp_path):
    with modbus_controller(tmp_path, pump={"low_level_debounce": 1}) as (clock, sim, cfg, ctl):

        def run_for(seconds: float) -> None:
            end = clock.monotonic() + seconds
            while clock.monotonic() < end:
                ctl.step()
                clock.advance(cfg.controller.poll_period_s)

        sim.inject("low-level")
        run_for(6)
        assert "low_level" in ctl.store.active_codes() and sim.served()["alarm_output"]
        sim.machine.set_alarm_output(False)  # what the module's watchdog does to it
        run_for(cfg.controller.poll_period_s * 2)  # read OFF at one poll, written at it
        assert sim.served()["alarm_output"]


def test_a_clock_years_ahead_at_start_up_does_not_prune_every_record(tmp_path):
    from controller_support import ScriptedMachine, base_config
    from guidelube.controller.loop import Controller
    from guidelube.controller.models import ModelSet

    cfg = base_config(tmp_path)
    clock = SimulatedClock(START)
    store = StateStore(cfg.state.db_path, machine="m1")
    ctl = Controller(cfg, ScriptedMachine(clock), clock, store, ModelSet.load(cfg.models))
    ctl.start()
    while not any(c["status"] == "completed" for c in store.cycles()):
        ctl.step()
        clock.advance(1.0)
    ctl.close()
    clock.reboot(60.0, wall_step_s=20 * 365 * 86400.0)  # the wall clock comes back in 2047
    store = StateStore(cfg.state.db_path, machine="m1")
    ctl = Controller(cfg, ScriptedMachine(clock), clock, store, ModelSet.load(cfg.models))
    ctl.start()
    try:
        assert [(c["cycle_no"], c["status"]) for c in store.cycles()][-1] == (1, "completed")
    finally:
        ctl.close()


def test_slow_relay_replies_read_back_fails_yet_the_pump_is_cut_and_alarmed(tmp_path):
    """The simulator's slow-replies fault on the pump module: writes take effect, their
    replies come after the timeout, so relay writes are not confirmed. Over real Modbus the
    relay is never ON past max_on_s plus a poll and the box says so (`relay_unconfirmed`).
    (The config keeps every phase within max_on_s, so the guard's own count, from the first
    ON request whatever the read-back, is proven where the loop is left out:
    test_controller_relay.py::test_unconfirmed_on_counts_from_the_first_request_and_is_cut_at_max_on.)"""
    from guidelube.controller.loop import Controller
    from guidelube.controller.models import ModelSet

    clock = SimulatedClock(START)
    sim = SimServer(parse_config(sim_controller_data(tmp_path, 1)).io, clock=clock,
                    schedule=default_schedule(job_s=3600.0), initial_film=0.7)
    sim.start()
    ctl = None
    try:
        cfg = parse_config(sim_controller_data(
            tmp_path, sim.port, controller={"poll_period_s": 5.0, "mode": "ordinary"},
            pump={"max_on_s": 30.0, "min_off_s": 0.0},
            io={"devices": {"pump": {"timeout_s": 0.1, "retries": 0}}}))
        io = open_inputs(cfg.io, clock)
        io.open()
        ctl = Controller(cfg, io, clock, StateStore(cfg.state.db_path), ModelSet.load(
            cfg.models), mode="ordinary")
        ctl.start()
        sim.inject("slow-replies:pump:0.15")
        on_s = 0.0
        for _ in range(14):  # 70 s: one 30 s pump phase and a part of its pause
            ctl.step()
            clock.advance(5.0)
            on_s += 5.0 if sim.served()["pump_relay"] else 0.0
        # raised (late replies may later confirm a write by chance, which clears it)
        assert "relay_unconfirmed" in {a["code"] for a in ctl.store.alarms()}
        assert on_s <= 30.0 + 5.0
        assert ctl.relay.trips <= 1
    finally:
        if ctl is not None:
            ctl.close()
        sim.stop()


def test_a_pump_relay_the_module_drops_mid_phase_is_written_on_again_and_alarmed(tmp_path):
    """The module (its watchdog, a reset) drops the relay after its ON read back: no request
    writes it again, so without this the guideway goes dry while the record counts the oil."""
    from guidelube.core.cycle import Phase

    with modbus_controller(tmp_path, controller={"poll_period_s": 1.0}) as (clock, sim, cfg,
                                                                            ctl):

        def poll() -> None:
            ctl.step()
            clock.advance(cfg.controller.poll_period_s)

        for _ in range(400):
            poll()
            if ctl.cycle.state.phase is Phase.PUMPING and sim.served()["pump_relay"]:
                break
        poll()  # a poll that reads the ON back
        assert ctl.cycle.state.phase is Phase.PUMPING and sim.served()["pump_relay"]
        sim.machine.set_relay(False)  # the module dropped it
        poll()
        assert sim.served()["pump_relay"], "relay left OFF by the module through the phase"
        assert "pump_relay_dropped" in ctl.store.active_codes()
        assert ctl.relay.reasserts == 1
        poll()  # read ON again: the alarm clears, and is on record
        assert "pump_relay_dropped" not in ctl.store.active_codes()
        assert any(a["code"] == "pump_relay_dropped" for a in ctl.store.alarms())
        while ctl.cycle.state.phase is Phase.PUMPING:
            poll()
        assert not sim.served()["pump_relay"]
