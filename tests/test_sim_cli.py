"""`guidelube sim` as the separate process it is in a demo: started, waited for on its ready
line, read by a raw Modbus client, controlled on stdin, stopped by SIGTERM; bad arguments
are one line on stderr with exit code 2."""

from __future__ import annotations

import json
import os
import re
import selectors
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from pymodbus.client import ModbusTcpClient

GUIDELUBE = Path(sys.executable).parent / "guidelube"


class SimProcess:
    def __init__(self, *args: str) -> None:
        self.proc = subprocess.Popen(
            [str(GUIDELUBE), "sim", *args],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        self._buf = b""
        self._sel = selectors.DefaultSelector()
        assert self.proc.stdout is not None
        self._sel.register(self.proc.stdout, selectors.EVENT_READ)

    def line(self, timeout_s: float = 20.0) -> str:
        """The next stdout line (waiting on the pipe, not sleeping)."""
        assert self.proc.stdout is not None
        fd = self.proc.stdout.fileno()
        deadline = time.monotonic() + timeout_s
        while b"\n" not in self._buf:
            left = deadline - time.monotonic()
            if left <= 0 or not self._sel.select(left):
                raise AssertionError(f"no output within {timeout_s} s: {self._buf!r}")
            chunk = os.read(fd, 65536)
            if not chunk:
                err = self.proc.stderr.read() if self.proc.stderr else ""
                raise AssertionError(f"simulator exited: {err}")
            self._buf += chunk
        line, _, self._buf = self._buf.partition(b"\n")
        return line.decode()

    def send(self, text: str) -> str:
        assert self.proc.stdin is not None
        self.proc.stdin.write(text + "\n")
        self.proc.stdin.flush()
        return self.line()

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(timeout=15)
        finally:
            self._sel.close()
            for f in (self.proc.stdin, self.proc.stdout, self.proc.stderr):
                if f is not None:
                    f.close()


@pytest.fixture
def sim_proc() -> Iterator[tuple[SimProcess, int]]:
    p = SimProcess("--port", "0", "--speed", "50")
    try:
        ready = p.line()
        m = re.fullmatch(r"serving Modbus TCP on 127\.0\.0\.1:(\d+)", ready)
        assert m, ready
        assert p.line().startswith("devices (name=id): ai=1, tc=2, pump=3, plc=10")
        yield p, int(m.group(1))
    finally:
        if p.proc.poll() is None:
            p.stop()


def test_sim_process_serves_until_sigterm_and_exits_0(sim_proc: tuple[SimProcess, int]) -> None:
    p, port = sim_proc
    c = ModbusTcpClient("127.0.0.1", port=port, timeout=2.0, retries=1)
    try:
        assert c.connect()
        rr = c.read_holding_registers(0, count=4, device_id=2)
        assert not rr.isError()
        # the K thermocouples read about 22 C: 22 / 1370 * 65535 counts
        assert all(abs(r - 22.0 / 1370 * 65535) < 0.5 / 1370 * 65535 for r in rr.registers)
        assert not c.write_coil(0, True, device_id=3).isError()
    finally:
        c.close()
    state = json.loads(p.send("state"))
    assert state["values"]["pump_relay"] is True
    assert p.stop() == 0
    assert p.proc.returncode == 0


def test_sim_process_faults_at_run_time_on_stdin(sim_proc: tuple[SimProcess, int]) -> None:
    p, port = sim_proc
    c = ModbusTcpClient("127.0.0.1", port=port, timeout=2.0, retries=1)
    try:
        assert c.connect()
        assert c.read_discrete_inputs(1, count=1, device_id=3).bits[0] is False
        assert p.send("fault low-level") == "ok: fault low-level"
        assert c.read_discrete_inputs(1, count=1, device_id=3).bits[0] is True
        assert p.send("fault melted").startswith("error: fault 'melted': unknown")
        assert p.send("clear low-level") == "ok: cleared low-level"
        assert c.read_discrete_inputs(1, count=1, device_id=3).bits[0] is False
        assert p.send("clear low-level") == "error: fault low-level is not active"
        assert p.send("dance").startswith("error: unknown command 'dance'")
        assert p.send("refill 1000") == "ok: reservoir 1000 ml"
    finally:
        c.close()
    assert p.stop() == 0


def test_sim_process_fault_from_the_command_line(tmp_path: Path) -> None:
    before = time.time()
    p = SimProcess("--port", "0", "--fault", "thermocouple-open:temp_ta", "--json")
    try:
        ready = json.loads(p.line())["ready"]
        assert ready["faults"] == ["thermocouple-open:temp_ta"]
        # the schedule starts when the simulator does (the demo counts its run from it)
        assert before <= ready["schedule_start"] <= time.time()
        port = int(ready["tcp"].rsplit(":", 1)[1])
        c = ModbusTcpClient("127.0.0.1", port=port, timeout=2.0, retries=1)
        try:
            assert c.connect()
            assert c.read_holding_registers(0, count=1, device_id=2).registers == [65535]
        finally:
            c.close()
    finally:
        assert p.stop() == 0


def run_process(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [str(GUIDELUBE), "sim", *args],
        capture_output=True,
        text=True,
        timeout=60,
        stdin=subprocess.DEVNULL,
    )


def run(*args: str) -> subprocess.CompletedProcess[str]:
    """`guidelube sim ARGS` through the CLI's own main() in this process (the same code path
    as the console script, without the seconds a process start costs); for arguments that
    fail or exit before serving."""
    import contextlib
    import io

    from guidelube.cli import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main(["sim", *args])
        except SystemExit as exc:  # argparse's --help
            code = int(exc.code or 0)
    return subprocess.CompletedProcess(["sim", *args], code, out.getvalue(), err.getvalue())


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--fault", "melted"], r"guidelube: fault 'melted': unknown \(know: "),
        (["--fault", "device-offline:xx"], r"guidelube: fault 'device-offline:xx': no device 'xx'"),
        (["--speed", "0"], r"guidelube: --speed 0.0: must be within 0..10000"),
        (["--no-tcp"], r"guidelube: --no-tcp needs --rtu LINK"),
        (
            ["--schedule", "/nonexistent/s.toml"],
            r"guidelube: /nonexistent/s.toml: cannot read schedule",
        ),
    ],
)
def test_bad_arguments_are_one_line_errors_with_exit_2(args: list[str], message: str) -> None:
    r = run("--port", "0", *args)
    assert r.returncode == 2, r
    assert re.match(message, r.stderr), r.stderr
    assert r.stderr.count("\n") == 1 and "Traceback" not in r.stderr
    assert r.stdout == ""


def test_a_bad_argument_is_one_line_from_the_real_process() -> None:
    r = run_process("--port", "0", "--fault", "melted")
    assert r.returncode == 2
    assert r.stderr.startswith("guidelube: fault 'melted': unknown (know: ")
    assert r.stderr.count("\n") == 1 and r.stdout == ""


def test_bad_wiring_config_is_one_line_naming_the_key(tmp_path: Path) -> None:
    cfg = tmp_path / "wiring.toml"
    cfg.write_text('[io.buses.b]\ntype = "tcp"\nhost = "x"\n[io.devices.d]\nbus = "nope"\n')
    r = run("--port", "0", "--config", str(cfg))
    assert r.returncode == 2
    assert (
        r.stderr == 'guidelube: wiring.toml [io]: devices.d.bus = "nope": no such bus (have: b)\n'
    )
    assert r.stderr.count("\n") == 1
    cfg.write_text("[machine]\nsite = 'x'\n")
    r = run("--port", "0", "--config", str(cfg))
    assert r.stderr == "guidelube: wiring.toml: no [io] section: the simulator serves its wiring\n"


def test_a_port_in_use_is_one_line(sim_proc: tuple[SimProcess, int]) -> None:
    _, port = sim_proc
    r = run("--port", str(port))
    assert r.returncode == 2
    assert r.stderr == (
        f"guidelube: cannot serve Modbus TCP on 127.0.0.1:{port}: address in use or not available\n"
    )
    assert r.stderr.count("\n") == 1


def test_sim_help_and_fault_list() -> None:
    r = run("--help")
    assert r.returncode == 0 and "--clock-origin" in r.stdout and "--rtu" in r.stdout
    r = run("--list-faults")
    assert r.returncode == 0
    for name in ("pressure-never-builds", "thermocouple-open", "garbage-values"):
        assert name in r.stdout


def test_sim_process_serves_rtu_on_a_pty_link(tmp_path: Path) -> None:
    from pymodbus.client import ModbusSerialClient

    link = tmp_path / "rtu"
    p = SimProcess("--no-tcp", "--rtu", str(link))
    try:
        assert p.line() == f"serving Modbus RTU on {link}"
        c = ModbusSerialClient(port=str(link), baudrate=19_200, timeout=2.0, retries=1)
        try:
            assert c.connect()
            assert not c.read_holding_registers(100, count=6, device_id=10).isError()
        finally:
            c.close()
    finally:
        assert p.stop() == 0
    deadline = time.monotonic() + 5
    while link.is_symlink() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not link.is_symlink()


def test_scaled_clock_with_a_shared_origin_agrees_with_the_controllers(tmp_path: Path) -> None:
    from guidelube.clock import ScaledClock

    origin = time.time() - 1000.0  # 1000 wall seconds ago: 100000 s on a 100x clock
    sched = tmp_path / "jobs.csv"
    sched.write_text("kind,name,speed_rpm,doc_mm,feed_mm_rev,duration_s\njob,a,630,1.2,0.3,7200\n")
    p = SimProcess(
        "--port", "0", "--speed", "100", "--clock-origin", repr(origin), "--schedule", str(sched)
    )
    try:
        p.line()
        p.line()
        controller_clock = ScaledClock(100.0, origin)
        first = json.loads(p.send("state"))
        # 300 s is 3 s of wall time at 100x; without the shared origin they differ by ~99000 s
        assert abs(first["time"] - controller_clock.time()) < 300.0
        assert first["time"] > origin + 90_000
        assert first["job"]["speed_rpm"] == 630.0 and first["values"]["depth_of_cut"] == 1.2
        second = json.loads(p.send("state"))
        assert second["time"] > first["time"]
    finally:
        assert p.stop() == 0


def test_sim_serves_where_the_wiring_says_unless_told_otherwise() -> None:
    import argparse

    from guidelube.config.io import IoConfig
    from guidelube.errors import ConfigError
    from guidelube_tools.commands.sim import _where

    def io(*ports: int) -> IoConfig:
        return IoConfig.model_validate(
            {
                "buses": {f"b{p}": {"type": "tcp", "host": "127.0.0.2", "port": p} for p in ports},
                "devices": {
                    f"d{p}": {"bus": f"b{p}", "device_id": i + 1} for i, p in enumerate(ports)
                },
            }
        )

    def ns(**kw: object) -> argparse.Namespace:
        base: dict[str, object] = {"host": None, "port": None, "bus": None, "no_tcp": False}
        return argparse.Namespace(**{**base, **kw})

    assert _where(io(5021), ns()) == ("127.0.0.2", 5021)
    assert _where(io(5021), ns(port=0, host="127.0.0.1")) == ("127.0.0.1", 0)
    assert _where(io(5021, 5022), ns(bus="b5022")) == ("127.0.0.2", 5022)
    with pytest.raises(
        ConfigError, match=r"several TCP buses \(b5021, b5022\): serve one with --bus"
    ):
        _where(io(5021, 5022), ns())
    assert _where(IoConfig(), ns()) == ("127.0.0.1", 5020)


def test_sim_config_resolves_profile_dir_against_the_config_file_and_write_config_keeps_it(
    tmp_path: Path,
) -> None:
    """`[io] profile_dir = "profiles"` is the config file's neighbour, wherever the simulator
    is started from (as `run` and `config check` read it); the written config names the
    same directory, so a controller started from it reads the same site profile."""
    import tomllib

    from guidelube.io.profiles import profile_dir

    box = tmp_path / "box"
    (box / "profiles").mkdir(parents=True)
    data = json.loads((profile_dir() / "adam-6060.json").read_text())
    data["id"] = "acme-relay"
    (box / "profiles" / "acme-relay.json").write_text(json.dumps(data))
    (box / "box.toml").write_text(
        '[io]\nprofile_dir = "profiles"\n'
        '[io.buses.b]\ntype = "tcp"\nhost = "127.0.0.1"\nport = 5020\n'
        '[io.devices.relays]\nbus = "b"\ndevice_id = 7\nprofile = "acme-relay"\n'
        '[io.signals.pump_relay]\ndevice = "relays"\ngroup = "relay"\nchannel = 0\n'
    )
    written = tmp_path / "elsewhere" / "served.toml"
    written.parent.mkdir()
    elsewhere = tmp_path / "cwd"
    elsewhere.mkdir()
    proc = subprocess.Popen(
        [str(GUIDELUBE), "sim", "--config", str(box / "box.toml"), "--port", "0",
         "--write-config", str(written), "--json"],
        cwd=elsewhere, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        stdin=subprocess.DEVNULL)
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert line, proc.stderr.read() if proc.stderr else ""
        assert json.loads(line)["ready"]["devices"] == {"relays": 7}
        io = tomllib.loads(written.read_text())["io"]
        assert Path(io["profile_dir"]) == (box / "profiles").resolve()
        from guidelube.config import load_config

        cfg = load_config(written)
        assert cfg.io.profile("acme-relay").id == "acme-relay"
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=15)
        for f in (proc.stdout, proc.stderr):
            if f is not None:
                f.close()
