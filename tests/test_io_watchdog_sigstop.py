"""The last line against a box that hangs instead of dying: `guidelube run` against the
simulator's WAGO 750-352 (its watchdog emulated from the manual, sim/wago.py) is SIGSTOPped
with the relay ON. Its TCP connection stays open, so only the trigger writes the box no longer
makes can let the coupler drop the relay: it must drop within the time-out. SIGCONT then lets
the box find the run-out watchdog and restart it (0x1006 reads 1 again) without dying."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from controller_support import sim_controller_data, toml_dumps
from guidelube.clock import ScaledClock
from guidelube.config import parse_config

pytest.importorskip("guidelube_tools.sim.server")
from guidelube_tools.sim.schedule import default_schedule  # noqa: E402
from guidelube_tools.sim.server import SimServer  # noqa: E402
from guidelube_tools.sim.wago import WD_RUNNING  # noqa: E402 - the manual's 0x1006
from pymodbus.client import ModbusTcpClient  # noqa: E402

SPEED = 2.0
TIMEOUT_S = 3.0
POLL_S = 0.5


def _wd_running(client: ModbusTcpClient, device_id: int) -> int | None:
    rr = client.read_holding_registers(WD_RUNNING, count=1, device_id=device_id)
    return None if rr.isError() else int(rr.registers[0])


@pytest.mark.timeout(240)
def test_a_sigstopped_box_with_the_relay_on_is_dropped_by_the_coupler_and_rearms_on_sigcont(
    tmp_path: Path,
) -> None:
    origin = time.time()
    clock = ScaledClock(SPEED, origin)
    sim = SimServer(parse_config(sim_controller_data(tmp_path, 1)).io, clock=clock,
                    schedule=default_schedule(job_s=300.0), initial_film=0.7)
    sim.start()
    assert sim.port is not None
    pump_id = sim.by_name["pump"].device_id
    data = sim_controller_data(
        tmp_path, sim.port,
        control={"pause_s": 4.0, "ordinary_off_s": 4.0},
        pump={"min_off_s": 0.0},
        controller={"poll_period_s": POLL_S})
    data["io"]["devices"]["pump"]["watchdog_timeout_s"] = TIMEOUT_S
    cfg_path = tmp_path / "controller.toml"
    cfg_path.write_text(toml_dumps(data))
    log = (tmp_path / "controller.log").open("w")
    ours = ModbusTcpClient("127.0.0.1", port=sim.port)
    assert ours.connect()
    proc = subprocess.Popen(
        [sys.executable, "-m", "guidelube.cli", "run", "--config", str(cfg_path),
         "--speed", str(SPEED), "--clock-origin", repr(origin)],
        stdout=log, stderr=log)
    stopped = False
    try:
        end = time.monotonic() + 90.0
        while _wd_running(ours, pump_id) != 1:
            assert proc.poll() is None, "controller exited"
            assert time.monotonic() < end, "the watchdog never read running (0x1006 = 1)"
            time.sleep(0.05)
        while not sim.served()["pump_relay"]:
            assert proc.poll() is None, "controller exited"
            assert time.monotonic() < end, "no pump cycle switched the relay ON"
            time.sleep(0.02)
        os.kill(proc.pid, signal.SIGSTOP)
        stopped = True
        stopped_at = clock.time()
        while sim.served()["pump_relay"]:
            assert clock.time() - stopped_at < 4 * TIMEOUT_S, "the relay stayed ON"
            time.sleep(0.02)
        dropped_after_s = clock.time() - stopped_at
        assert sim.state()["watchdogs"]["pump"]["state"] == "run out"
        os.kill(proc.pid, signal.SIGCONT)
        stopped = False
        end = time.monotonic() + 60.0
        while _wd_running(ours, pump_id) != 1:
            assert proc.poll() is None, "controller exited after SIGCONT"
            assert time.monotonic() < end, "the box never restarted the run-out watchdog"
            time.sleep(0.05)
        assert proc.poll() is None
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=60)
    finally:
        if stopped:
            os.kill(proc.pid, signal.SIGCONT)
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        ours.close()
        sim.stop()
        log.close()
    assert dropped_after_s <= TIMEOUT_S + 0.2 * SPEED, dropped_after_s
    assert rc == 0, (tmp_path / "controller.log").read_text()[-3000:]
    assert sim.served()["pump_relay"] is False
