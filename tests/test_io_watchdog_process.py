"""The last line, proven with real processes: `guidelube run` against the simulator's WAGO
750-352, whose watchdog is emulated from the coupler's manual (sim/wago.py: it starts only on
a changed non-zero write to 0x1003 after the time and the mask, and only the function codes in
the mask retrigger it), not from the profile the box reads.

The controller arms it (0x1006 reads 1, read by a client of our own), a pump cycle switches
the relay ON, the controller is killed with SIGKILL, and the coupler drops the relay within
the watchdog's time-out, measured on the simulator's clock. With a second Modbus client
polling the coupler all along (an HMI, a SCADA), the watchdog still expires: only the box's
own trigger writes feed it.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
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
TIMEOUT_S = 3.0  # the watchdog's time, on the controller's (and the simulator's) clock
POLL_S = 0.5


class _Poller(threading.Thread):
    """Another Modbus master: reads the coupler's outputs, inputs and watchdog status."""

    def __init__(self, port: int, device_id: int) -> None:
        super().__init__(name="second-master", daemon=True)
        self.port, self.device_id = port, device_id
        self.stop = threading.Event()
        self.reads = 0

    def run(self) -> None:
        client = ModbusTcpClient("127.0.0.1", port=self.port)
        client.connect()
        try:
            while not self.stop.wait(0.1):
                client.read_coils(512, count=2, device_id=self.device_id)
                client.read_input_registers(0, count=8, device_id=self.device_id)
                client.read_holding_registers(WD_RUNNING, count=1, device_id=self.device_id)
                self.reads += 1
        finally:
            client.close()


def _wd_running(client: ModbusTcpClient, device_id: int) -> int | None:
    rr = client.read_holding_registers(WD_RUNNING, count=1, device_id=device_id)
    return None if rr.isError() else int(rr.registers[0])


@pytest.mark.timeout(180)
@pytest.mark.parametrize("second_master", [False, True], ids=["alone", "with-a-second-master"])
def test_run_arms_the_wago_watchdog_and_sigkill_with_the_relay_on_drops_it_within_the_timeout(
    tmp_path: Path, second_master: bool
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
    poller = _Poller(sim.port, pump_id) if second_master else None
    proc = subprocess.Popen(
        [sys.executable, "-m", "guidelube.cli", "run", "--config", str(cfg_path),
         "--speed", str(SPEED), "--clock-origin", repr(origin)],
        stdout=log, stderr=log)
    try:
        if poller is not None:
            poller.start()
        end = time.monotonic() + 60.0
        while _wd_running(ours, pump_id) != 1:
            assert proc.poll() is None, "controller exited"
            assert time.monotonic() < end, "the watchdog never read running (0x1006 = 1)"
            time.sleep(0.05)
        assert sim.state()["watchdogs"]["pump"]["timeout_s"] == pytest.approx(TIMEOUT_S)
        while not sim.served()["pump_relay"]:
            assert proc.poll() is None, "controller exited"
            assert time.monotonic() < end, "no pump cycle switched the relay ON"
            time.sleep(0.02)
        os.kill(proc.pid, signal.SIGKILL)
        killed_at = clock.time()
        proc.wait(timeout=10)
        assert sim.served()["pump_relay"] is True  # nothing but the coupler can drop it now
        while sim.served()["pump_relay"]:
            assert clock.time() - killed_at < 4 * TIMEOUT_S, "the relay stayed ON"
            time.sleep(0.02)
        dropped_after_s = clock.time() - killed_at
        st = sim.state()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        if poller is not None:
            poller.stop.set()
            poller.join(5)
        ours.close()
        sim.stop()
        log.close()
    # the coupler's deadline is the box's last trigger write + the time-out, and the last
    # write came at most when it was killed; a sampling step of the simulator's clock above
    assert dropped_after_s <= TIMEOUT_S + 0.2 * SPEED, dropped_after_s
    assert st["watchdogs"]["pump"]["state"] == "run out" and st["watchdogs"]["pump"]["trips"] == 1
    if poller is not None:
        # the other master kept polling through the whole time-out
        assert poller.reads > 2 * TIMEOUT_S / SPEED / 0.1 * 0.5
