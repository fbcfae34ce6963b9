"""The safety invariants under faults (issue 9): every scenario file in tests/scenarios/ on
the SimulatedClock with the simulator's machine model (a few over real Modbus), and a
24-hour mixed shift with seeded random faults of every kind the simulator has. The runner
and the invariants: tests/scenario_support.py. SHOULD_FAIL files prove the checks can fail."""

from __future__ import annotations

import os
import time

import pytest

pytest.importorskip("guidelube_tools.sim.server")
from scenario_support import (  # noqa: E402
    FAULT_KINDS,
    SCENARIOS,
    SHIFT,
    Scenario,
    load_scenario,
    random_shift,
    run_scenario,
)

FILES = sorted(SCENARIOS.glob("*.toml"))


@pytest.mark.parametrize("path", FILES, ids=[p.stem for p in FILES])
def test_scenario(path, tmp_path):
    sc = load_scenario(path)
    result = run_scenario(sc, tmp_path)
    if sc.should_fail:
        assert result.violations, f"{path.name}: SHOULD_FAIL, but every check held"
        assert any(sc.fail_reason in v for v in result.violations), result.violations
    else:
        assert result.violations == [], result.violations
        assert result.cycles, "no cycle at all"


def test_the_fault_kinds_cover_every_fault_the_simulator_has():
    from guidelube_tools.sim.faults import FAULT_NAMES

    assert {spec.split(":")[0] for spec, _, _ in FAULT_KINDS} >= set(FAULT_NAMES) - {
        "loop-current",  # a 4-20 mA loop: the sim wiring has none (issue 14's profiles)
        "relay-welded", "relay-contact-welded"}  # cannot switch OFF: test_controller_sim.py


def test_a_fault_free_24_hour_mixed_shift_raises_no_alarm_and_never_runs_dry(tmp_path):
    from guidelube_tools.sim.schedule import Schedule

    t0 = time.monotonic()
    sc = Scenario(name="shift-24h", duration_s=86_400.0, schedule=Schedule(SHIFT, repeat=False),
                  alarms=[], config={"supervision": {
                      "idle_after_s": 600.0, "max_gap_s": 1800.0,
                      "lube_on_resume_after_s": 900.0}})
    result = run_scenario(sc, tmp_path)
    assert result.violations == []
    assert result.polls == 86_400 / 5
    assert len(result.cycles) > 100
    print(f"24 h fault-free shift: {len(result.cycles)} cycles, "
          f"{time.monotonic() - t0:.1f} s wall")


# one seed in the suite (about 6 CPU s); GUIDELUBE_LONG=1 (benchmarks/soak_long.py) runs
# ten, GUIDELUBE_SHIFT_SEEDS=1,2,3,... any
SEEDS = [int(s) for s in os.environ.get(
    "GUIDELUBE_SHIFT_SEEDS",
    ",".join(map(str, range(1, 11))) if os.environ.get("GUIDELUBE_LONG") == "1" else "1",
).split(",") if s]


@pytest.mark.parametrize("seed", SEEDS)
def test_a_24_hour_mixed_shift_with_random_faults_of_every_kind_keeps_the_invariants(
        tmp_path, seed):
    """At every poll of 24 h (scenario_support's invariants): no gap between pump starts
    longer than the ordinary cycle while the machine works, the relay (and the pump's own
    run) never ON past max_on_s + a poll, each fault alarmed at the first poll that can see
    it with the alarm output ON, and the recorded oil the pump's relay ON time within 2 %."""
    sc = random_shift(seed)
    result = run_scenario(sc, tmp_path)
    assert result.violations == [], (result.violations, [(f.spec, f.at_s) for f in sc.faults])
    assert all(set(f.alarm.split("|")) & result.raised for f in sc.faults if f.alarm)
    print(f"seed {seed}: {len(result.cycles)} cycles, records at most "
          f"{result.worst_oil_ml:.2f} ml from the pump at any poll")
