"""A box as processes, for tests that look at it from outside: the simulator in this process
on a scaled clock (SimServer) and a real `guidelube run` process wired to it, which can be
killed (SIGKILL) and started again on the same state database."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from controller_support import sim_controller_data, toml_dumps
from guidelube.clock import ScaledClock
from guidelube.config import parse_config
from guidelube_tools.sim.schedule import default_schedule
from guidelube_tools.sim.server import SimServer

SPEED = 20.0


class ProcessBox:
    def __init__(self, tmp_path: Path, **sections: dict[str, Any]) -> None:
        self.tmp = tmp_path
        self.origin = time.time()
        self.clock = ScaledClock(SPEED, self.origin)
        self.sim = SimServer(parse_config(sim_controller_data(tmp_path, 1)).io, clock=self.clock,
                             schedule=default_schedule(job_s=300.0), initial_film=0.7)
        self.sim.start()
        sections.setdefault("control", {"pause_s": 20.0, "ordinary_off_s": 20.0})
        sections.setdefault("pump", {"min_off_s": 0.0})
        sections.setdefault("controller", {"poll_period_s": 0.5})
        self.data = sim_controller_data(tmp_path, self.sim.port, **sections)
        self.config = tmp_path / "box.toml"
        self.config.write_text(toml_dumps(self.data))
        self.db = Path(self.data["state"]["db_path"])
        self.proc: subprocess.Popen[bytes] | None = None
        self.runs = 0

    def start(self) -> subprocess.Popen[bytes]:
        self.runs += 1
        log = (self.tmp / f"run-{self.runs}.log").open("w")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "guidelube.cli", "run", "--config", str(self.config),
             "--speed", str(SPEED), "--clock-origin", repr(self.origin)],
            stdout=log, stderr=subprocess.STDOUT, env=dict(os.environ))
        log.close()
        return self.proc

    def log(self) -> str:
        return (self.tmp / f"run-{self.runs}.log").read_text()

    def kill(self) -> None:
        assert self.proc is not None
        os.kill(self.proc.pid, signal.SIGKILL)
        self.proc.wait(timeout=30)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)
        self.sim.stop()
