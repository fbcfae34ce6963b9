"""The lubrication cycle state machine: schedule, faults, fallback, restart, properties."""

from __future__ import annotations

from collections.abc import Callable

from guidelube.config.control import ControlConfig
from guidelube.core.control_law import Decision, decide, oil_ml
from guidelube.core.cycle import CycleState, LubricationCycle, Phase, Transition
from hypothesis import given, settings
from hypothesis import strategies as st

CONTROL = ControlConfig()


def tick(c: LubricationCycle, now: float, decide: Callable[[], Decision | None]) -> list[Transition]:
    """One tick as the controller runs it: time passes, then a decision is asked for only
    when a cycle is due and not in fallback, and the cycle starts with it."""
    out = c.advance(now)
    started = c.start(now, decide() if c.wants_decision else None)
    return out + ([started] if started is not None else [])


def smart(pri_s: float = 24.0) -> Decision:
    return Decision(level=4, base_pri_s=25.0, ratio=0.98, pri_s=pri_s,
                    oil_ml=oil_ml(pri_s, 108), mode="smart", pause_s=300.0)


def test_cycle_runs_pump_for_pri_then_pauses_then_repeats():
    c = LubricationCycle(CONTROL)
    started = tick(c, 0.0, smart)
    assert [t.kind for t in started] == ["cycle_started"] and c.pump_on
    assert tick(c, 23.9, smart) == [] and c.pump_on
    done = tick(c, 24.0, smart)
    assert [t.kind for t in done] == ["cycle_completed"]
    assert done[0].on_s == 24.0 and done[0].oil_ml == 43.2
    assert not c.pump_on and c.state.phase is Phase.PAUSING and c.state.until == 324.0
    assert tick(c, 323.0, smart) == []
    again = tick(c, 324.0, smart)
    assert [t.kind for t in again] == ["cycle_started"] and again[0].cycle_no == 2


def test_decision_is_taken_only_at_cycle_start():
    calls = []

    def counting() -> Decision:
        calls.append(1)
        return smart()

    c = LubricationCycle(CONTROL)
    for now in range(0, 324):
        tick(c, float(now), counting)
    assert len(calls) == 1


def test_fallback_uses_the_makers_timer_from_the_next_cycle():
    c = LubricationCycle(CONTROL)
    tick(c, 0.0, smart)
    c.set_fallback("z_current stale")
    assert c.state.decision.mode == "smart"  # the running cycle is not changed
    tick(c, 24.0, smart)
    started = tick(c, 324.0, smart)
    assert started[0].decision.mode == "ordinary" and started[0].decision.pri_s == 30.0
    tick(c, 354.0, smart)
    assert c.state.until == 354.0 + 300.0
    c.set_fallback(None)
    assert tick(c, 654.0, smart)[0].decision.mode == "smart"


def test_fault_mid_cycle_stops_the_pump_and_counts_only_delivered_oil():
    c = LubricationCycle(CONTROL)
    tick(c, 0.0, smart)
    out = c.fault(10.0, "pressure not reached")
    assert [t.kind for t in out] == ["cycle_aborted", "fault"]
    assert out[0].on_s == 10.0 and out[0].oil_ml == 18.0
    assert not c.pump_on and tick(c, 500.0, smart) == []
    assert [t.kind for t in c.clear_fault(600.0)] == ["fault_cleared"]
    assert tick(c, 600.0, smart)[0].kind == "cycle_started"


def test_a_decision_longer_than_the_largest_interval_is_clamped():
    c = LubricationCycle(CONTROL)
    out = tick(c, 0.0, lambda: smart(900.0))
    assert out[0].decision.pri_s == CONTROL.max_pri_s == 30.0
    assert c.state.until == 30.0


def test_skipped_cycle_stays_idle_and_asks_again():
    c = LubricationCycle(CONTROL)
    assert tick(c, 0.0, lambda: None) == []
    assert c.state.phase is Phase.IDLE
    assert tick(c, 1.0, smart)[0].kind == "cycle_started"


def test_restart_mid_pause_resumes_the_remaining_pause():
    c = LubricationCycle(CONTROL)
    tick(c, 0.0, smart)
    tick(c, 24.0, smart)
    saved = c.state.to_dict(100.0)
    # restarted on the same boot 50 s later, on a monotonic clock that went on
    restored = LubricationCycle(CONTROL, CycleState.from_dict(saved, 150.0, 50.0))
    assert restored.state == c.state
    assert tick(restored, 200.0, smart) == [] and not restored.pump_on
    assert tick(restored, 324.0, smart)[0].cycle_no == 2


def test_restart_mid_pump_resumes_remaining_time_without_a_new_cycle():
    c = LubricationCycle(CONTROL)
    tick(c, 0.0, smart)
    restored = LubricationCycle(CONTROL, CycleState.from_dict(c.state.to_dict(0.0), 0.0, 0.0))
    assert tick(restored, 10.0, smart) == [] and restored.pump_on
    done = tick(restored, 24.0, smart)
    assert [t.kind for t in done] == ["cycle_completed"] and done[0].cycle_no == 1


def test_restart_after_a_long_outage_starts_one_cycle_not_the_missed_ones():
    c = LubricationCycle(CONTROL)
    tick(c, 0.0, smart)
    restored = LubricationCycle(CONTROL, CycleState.from_dict(c.state.to_dict(0.0), 10_000.0,
                                                              10_000.0))
    out = tick(restored, 10_000.0, smart)
    assert [t.kind for t in out] == ["cycle_completed", "cycle_started"]
    assert out[1].cycle_no == 2 and restored.state.until == 10_024.0


def test_saved_state_holds_remaining_and_elapsed_seconds_never_a_deadline():
    c = LubricationCycle(CONTROL)
    tick(c, 5_000.0, smart)
    saved = c.state.to_dict(5_010.0)
    assert "until" not in saved and "since" not in saved
    assert saved["remaining_s"] == 14.0 and saved["elapsed_s"] == 10.0


def test_restart_on_another_boot_pumps_what_was_left_and_ends_a_pause_at_once():
    """After a reboot the monotonic clock restarted and the wall clock is not to be trusted:
    how long the box was down is unknown. The pump phase gets what was left of it; a pause
    is over (lubricate now rather than leave the guideway dry for an unknown time)."""
    c = LubricationCycle(CONTROL)
    tick(c, 0.0, smart)
    pumping = CycleState.from_dict(c.state.to_dict(10.0), 3.0, None)
    assert pumping.phase is Phase.PUMPING and pumping.until == 3.0 + 14.0
    tick(c, 24.0, smart)
    pausing = LubricationCycle(CONTROL, CycleState.from_dict(c.state.to_dict(30.0), 3.0, None))
    out = tick(pausing, 3.0, smart)
    assert [t.kind for t in out] == ["cycle_started"] and out[0].cycle_no == 2


def test_stored_remaining_time_is_clamped_to_the_phase_and_garbage_refused():
    c = LubricationCycle(CONTROL)
    tick(c, 0.0, smart)
    tick(c, 24.0, smart)
    saved = c.state.to_dict(30.0) | {"remaining_s": 1e12}
    s = CycleState.from_dict(saved, 0.0, 0.0)
    assert s.until == 300.0  # never longer than the pause itself
    import pytest

    with pytest.raises(ValueError, match="not a number of seconds"):
        CycleState.from_dict(saved | {"remaining_s": "soon"}, 0.0, 0.0)


def test_a_state_with_wall_deadlines_from_the_old_format_is_upgraded_and_clamped():
    from guidelube.core.cycle import upgrade_wall_deadlines

    old = {"phase": "pausing", "since": 1_000.0, "until": 1_300.0, "cycle_no": 3,
           "decision": smart().to_dict(), "fallback_reason": None, "fault_reason": None}
    # the wall clock came back a day behind: the old code would have waited a day
    s = CycleState.from_dict(upgrade_wall_deadlines(old, 1_000.0 - 86_400.0), 50.0, 0.0)
    assert s.phase is Phase.PAUSING and s.until - 50.0 <= 300.0 and s.cycle_no == 3


steps = st.lists(
    st.tuples(
        st.floats(min_value=0.0, max_value=400.0),  # time to the next tick
        st.floats(min_value=0.0, max_value=2000.0),  # friction
        st.floats(min_value=0.05, max_value=10.0),  # IM
        st.sampled_from(["tick", "tick", "tick", "fault", "clear", "fallback", "restore"]),
    ),
    min_size=1,
    max_size=80,
)


@settings(max_examples=200, deadline=None)
@given(steps)
def test_pump_is_never_on_longer_than_the_largest_interval_nor_started_in_a_pause(seq):
    c = LubricationCycle(CONTROL)
    now = 0.0
    pump_since = None
    for dt, f, im, action in seq:
        prev = c.state
        now += dt
        if action == "fault":
            c.fault(now, "injected")
        elif action == "clear":
            c.clear_fault(now)
        elif action == "fallback":
            c.set_fallback(None if prev.fallback_reason else "test")
        elif action == "restore":
            c = LubricationCycle(CONTROL, CycleState.from_dict(c.state.to_dict(now), now, 0.0))
        else:
            out = tick(c, now, lambda f=f, im=im: decide(f, im, 2.5))
            for t in out:
                if t.kind == "cycle_started":
                    # never during a pause that has not elapsed
                    assert not (prev.phase is Phase.PAUSING and now < prev.until)
                if t.kind in ("cycle_completed", "cycle_aborted"):
                    assert t.on_s <= CONTROL.max_pri_s + 1e-9
        s = c.state
        if s.phase is Phase.PUMPING:
            assert s.until - s.since <= CONTROL.max_pri_s + 1e-9
            pump_since = s.since if pump_since is None or prev.phase is not Phase.PUMPING else pump_since
        else:
            pump_since = None
