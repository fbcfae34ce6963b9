"""A box whose module watchdog did not arm does not pretend: `guidelube run` against the
simulator's WAGO coupler with a site profile that never writes the trigger register (the
sequence of two rounds ago) keeps running, and `io_watchdog_not_armed` is active in the
state `guidelube status` reads, with the reason, until a start arms it."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest
from controller_support import sim_controller_data, toml_dumps
from guidelube.clock import ScaledClock
from guidelube.config import parse_config
from guidelube.io.profiles import profile_dir

pytest.importorskip("guidelube_tools.sim.server")
from guidelube_tools.sim.server import SimServer  # noqa: E402

SPEED = 5.0


def _status(cfg: Path) -> dict:
    out = subprocess.run([sys.executable, "-m", "guidelube.cli", "status", "--config", str(cfg),
                          "--json"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


def _active_codes(status: dict) -> dict[str, str]:
    alarms = status.get("alarms") or status.get("active_alarms") or []
    return {a["code"]: a.get("message", "") for a in alarms if a.get("active", True)}


@pytest.mark.timeout(180)
def test_a_watchdog_that_did_not_arm_is_an_active_alarm_in_the_state_until_a_start_arms_it(
    tmp_path: Path,
) -> None:
    origin = time.time()
    clock = ScaledClock(SPEED, origin)
    sim = SimServer(parse_config(sim_controller_data(tmp_path, 1)).io, clock=clock)
    sim.start()
    assert sim.port is not None
    site = tmp_path / "profiles"
    site.mkdir()
    data = json.loads((profile_dir() / "wago-750-352-lube.json").read_text())
    del data["watchdog"]["trigger_address"]  # time and mask only: the coupler never starts
    (site / "wago-750-352-lube.json").write_text(json.dumps(data))
    box = sim_controller_data(tmp_path, sim.port, controller={"poll_period_s": 1.0})
    box["io"]["profile_dir"] = str(site)
    cfg = tmp_path / "box.toml"
    cfg.write_text(toml_dumps(box))
    run = [sys.executable, "-m", "guidelube.cli", "run", "--config", str(cfg), "--speed",
           str(SPEED), "--clock-origin", repr(origin), "--duration", "10"]
    try:
        first = subprocess.run(run, capture_output=True, text=True, timeout=120)
        assert first.returncode == 0, first.stderr  # the box runs on: not fatal
        assert sim.state()["watchdogs"]["pump"]["state"] == "off"
        codes = _active_codes(_status(cfg))
        assert "io_watchdog_not_armed" in codes, codes
        assert "reads 0, expected 1 (running)" in codes["io_watchdog_not_armed"]
        # the packaged profile arms it: the next start judges the alarm again and clears it
        del box["io"]["profile_dir"]
        cfg.write_text(toml_dumps(box))
        second = subprocess.run(run, capture_output=True, text=True, timeout=120)
        assert second.returncode == 0, second.stderr
        assert "io_watchdog_not_armed" not in _active_codes(_status(cfg))
    finally:
        sim.stop()
