"""A broken 4-20 mA loop (NAMUR NE 43) is a sensor fault for the controller, as an open
thermocouple is: the Z current wired as a 4-20 mA transmitter on the WAGO node's 750-455,
the loop broken in the simulator (the module reads 0x0003), the real adapter between them,
one SimulatedClock."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from controller_support import sim_controller_data
from guidelube.clock import SimulatedClock
from guidelube.config import parse_config
from guidelube.controller.loop import Controller
from guidelube.controller.models import ModelSet
from guidelube.inputs import open_inputs
from guidelube.state import StateStore

pytest.importorskip("guidelube_tools.sim.server")
from guidelube_tools.sim.schedule import default_schedule  # noqa: E402
from guidelube_tools.sim.server import SimServer  # noqa: E402

# a 4-20 mA transmitter over 0..15 A on channel 0 of the WAGO node's 750-455
# and the pump motor's current, a signal no controller role reads, on channel 1
Z_ON_4_20 = {"io": {"signals": {
    "z_current": {
        "device": "pump", "group": "ai", "channel": 0, "input_range": "4-20mA",
        "scale": 15 / 16, "offset": -3.75, "unit": "A", "valid_min": 0.0, "valid_max": 15.0,
    },
    "pump_current": {
        "device": "pump", "group": "ai", "channel": 1, "scale": 5 / 16, "offset": -1.25,
        "unit": "A",
    },
}}}


@pytest.fixture
def rig(tmp_path: Path) -> Iterator[dict[str, Any]]:
    clock = SimulatedClock(1_800_000_000.0)
    sim = SimServer(parse_config(sim_controller_data(tmp_path, 1, **Z_ON_4_20)).io,
                    clock=clock, schedule=default_schedule(job_s=3600.0), initial_film=0.7)
    sim.start()
    cfg = parse_config(sim_controller_data(tmp_path, sim.port, **Z_ON_4_20))
    io = open_inputs(cfg.io, clock)
    io.open()
    store = StateStore(cfg.state.db_path, machine="lathe-1")
    ctl = Controller(cfg, io, clock, store, ModelSet.load(cfg.models), mode="smart")
    ctl.start()

    def run_for(seconds: float) -> None:
        end = clock.time() + seconds
        while clock.time() < end:
            ctl.step()
            clock.advance(cfg.controller.poll_period_s)

    try:
        yield {"sim": sim, "store": store, "ctl": ctl, "run_for": run_for, "io": io}
    finally:
        try:
            ctl.close()
        finally:
            sim.stop()


def test_a_broken_current_loop_raises_the_sensor_alarm_and_is_not_used(rig: dict[str, Any]) -> None:
    rig["run_for"](20)
    assert "sensor_z_current" not in rig["store"].active_codes()
    rig["sim"].inject("loop-current:z_current")  # 0 mA: the 750-455 reads 0x0003
    rig["run_for"](20)
    alarms = {a["code"]: a for a in rig["store"].active_alarms()}
    assert "sensor_z_current" in alarms, alarms
    assert "loop_fault" in alarms["sensor_z_current"]["message"]
    assert rig["ctl"].view["z_current_a"] is None
    rig["sim"].clear("loop-current:z_current")
    rig["run_for"](20)
    assert "sensor_z_current" not in rig["store"].active_codes()


def test_a_broken_loop_no_role_reads_still_raises_an_alarm(rig: dict[str, Any]) -> None:
    rig["run_for"](10)
    assert "sensor_loop" not in rig["store"].active_codes()
    rig["sim"].inject("loop-current:pump_current:22")  # a short: above 21 mA
    rig["run_for"](10)
    alarms = {a["code"]: a for a in rig["store"].active_alarms()}
    assert "sensor_loop" in alarms, alarms
    assert alarms["sensor_loop"]["message"].startswith("4-20 mA loop pump_current ")
    assert "sensor_z_current" not in alarms
    rig["sim"].clear("loop-current:pump_current")
    rig["run_for"](10)
    assert "sensor_loop" not in rig["store"].active_codes()
