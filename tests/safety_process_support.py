"""Issue 21's process rig: `guidelube sim` and `guidelube run` as the two processes they are
on a plant, on one scaled clock (--speed, --clock-origin), Modbus over loopback.

The simulator is driven on its stdin (`fault SPEC`, `clear SPEC`, `state`) and tells what
the machine really did (pump starts, ON seconds, oil delivered, the alarm output's state);
the controller's records are read from its state database (read-only, beside it). Nothing
waits on the wall clock for the controller: the rig polls the simulator's state until a
condition holds in machine seconds, with a wall-clock cap only as a test timeout.
"""

from __future__ import annotations

import json
import os
import selectors
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from controller_support import deep_update, sim_controller_data, toml_dumps

GUIDELUBE = Path(sys.executable).parent / "guidelube"
SPEED = 20.0  # machine seconds per wall second: a 1 s poll is 50 ms of wall time


class Sim:
    """`guidelube sim --json` on a free port, its clock at `origin` x `speed`."""

    def __init__(self, origin: float, *args: str, speed: float = SPEED) -> None:
        self.proc = subprocess.Popen(
            [str(GUIDELUBE), "sim", "--json", "--port", "0", "--speed", str(speed),
             "--clock-origin", repr(origin), *args],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self._buf = b""
        self._sel = selectors.DefaultSelector()
        assert self.proc.stdout is not None
        self._sel.register(self.proc.stdout, selectors.EVENT_READ)
        ready = json.loads(self.line())["ready"]
        self.port = int(ready["tcp"].rsplit(":", 1)[1])

    def line(self, timeout_s: float = 30.0) -> str:
        assert self.proc.stdout is not None
        fd = self.proc.stdout.fileno()
        deadline = time.monotonic() + timeout_s
        while b"\n" not in self._buf:
            left = deadline - time.monotonic()
            if left <= 0 or not self._sel.select(left):
                raise AssertionError(f"simulator: no output within {timeout_s} s")
            chunk = os.read(fd, 65536)
            if not chunk:
                err = self.proc.stderr.read() if self.proc.stderr else ""
                raise AssertionError(f"simulator exited: {err}")
            self._buf += chunk
        line, _, self._buf = self._buf.partition(b"\n")
        return line.decode()

    def send(self, text: str) -> Any:
        assert self.proc.stdin is not None
        self.proc.stdin.write(text + "\n")
        self.proc.stdin.flush()
        return json.loads(self.line())

    def fault(self, spec: str) -> None:
        reply = self.send(f"fault {spec}")
        assert reply["status"] == "ok", reply

    def clear(self, spec: str) -> None:
        reply = self.send(f"clear {spec}")
        assert reply["status"] == "ok", reply

    def state(self) -> dict[str, Any]:
        return dict(self.send("state"))

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self._sel.close()
        for f in (self.proc.stdin, self.proc.stdout, self.proc.stderr):
            if f is not None:
                f.close()


def write_config(tmp_path: Path, port: int, **sections: Any) -> Path:
    data = sim_controller_data(tmp_path, port)
    deep_update(data, {"controller": {"poll_period_s": 1.0},
                       "io": {"devices": {"pump": {"watchdog_timeout_s": 10.0}}}})
    deep_update(data, sections)
    path = tmp_path / "lathe.toml"
    path.write_text(toml_dumps(data))
    return path


class Run:
    """`guidelube run` as a process on the simulator's clock."""

    def __init__(self, config: Path, origin: float, *args: str, speed: float = SPEED) -> None:
        self.config = config
        self.proc = subprocess.Popen(
            [str(GUIDELUBE), "run", "--config", str(config), "--speed", str(speed),
             "--clock-origin", repr(origin), *args],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    def stop(self, timeout_s: float = 30.0) -> tuple[int, str]:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            _, err = self.proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            _, err = self.proc.communicate()
        return self.proc.returncode, err

    def wait(self, timeout_s: float = 120.0) -> tuple[int, str]:
        try:
            _, err = self.proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            _, err = self.proc.communicate()
            raise AssertionError(f"controller did not finish: {err[-2000:]}") from None
        return self.proc.returncode, err


def wait_for(sim: Sim, what: Any, *, machine_s: float, run: Run | None = None,
             wall_cap_s: float = 120.0) -> dict[str, Any]:
    """Poll the simulator's state until `what(state)` is true; fail after `machine_s`
    machine seconds (or the wall cap, or the controller's exit)."""
    start = sim.state()["time"]
    deadline = time.monotonic() + wall_cap_s
    while True:
        st = sim.state()
        if what(st):
            return st
        if st["time"] - start > machine_s or time.monotonic() > deadline:
            raise AssertionError(f"not within {machine_s:g} machine s: {_brief(st)}")
        if run is not None and run.proc.poll() is not None:
            raise AssertionError(f"controller exited {run.proc.returncode}: "
                                 f"{run.proc.stderr.read()[-2000:] if run.proc.stderr else ''}")
        time.sleep(0.02)


def wait_machine(sim: Sim, seconds: float, wall_cap_s: float = 60.0) -> dict[str, Any]:
    """Let `seconds` of machine time pass (polling the simulator's clock); its state then."""
    start = sim.state()["time"]
    return wait_for(sim, lambda s: s["time"] - start >= seconds, machine_s=seconds + 1e9,
                    wall_cap_s=wall_cap_s)


def _brief(st: dict[str, Any]) -> str:
    keys = ("time", "pump_starts", "pump_on_time_s", "oil_drained_ml", "faults")
    return json.dumps({k: st.get(k) for k in keys} | {"values": {
        k: st["values"].get(k) for k in ("pump_relay", "alarm_output", "z_current")}})


def db_rows(db: Path, sql: str, args: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    conn = sqlite3.connect(f"{db.resolve().as_uri()}?mode=ro", uri=True, timeout=10.0)
    try:
        return conn.execute(sql, args).fetchall()
    finally:
        conn.close()
