"""Controller footprint: start-up time, resident memory (RSS, PSS) and CPU of `guidelube
run` at its default poll rate (0.5 s, real clock) against the floor, a minimal pymodbus +
paho polling script that sends the same requests (benchmarks/floor_poll.py), in one run,
both polling the simulator (`guidelube sim`) on loopback, in two configurations in the
same run: without MQTT (the config has no [mqtt]: the controller never imports paho, the
floor holds an unconnected paho client) and with MQTT (both connect to a Mosquitto of
their own on loopback, started here with its own config on a free port, as the tests do).

    .venv/bin/python benchmarks/controller_bench.py [--seconds 30] [--starts 5] [--box DIR]

--box DIR measures the controller as the box installs it: a venv in DIR with only the edge
wheel (no guidelube-tools, no dev tools), made on first use with the versions of
deploy/constraints.txt. Without it, the current interpreter's install is measured.

Start-up: spawn -> READY=1 on $NOTIFY_SOCKET (controller) or the "ready" line (floor), wall
time and the CPU time (user + system) the process used up to then.
Memory: VmRSS and VmHWM from /proc/PID/status, Pss from /proc/PID/smaps_rollup, after the
window. CPU: utime + stime from /proc/PID/stat over the window, % of one core.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "tests"))
from controller_support import sim_controller_data, toml_dumps  # noqa: E402
from mqtt_helpers import Broker  # noqa: E402
from procstat import cpu_s, mem_kib  # noqa: E402


def box_python(box: Path) -> str:
    py = box / "bin" / "python"
    if not py.exists():
        wheels = Path(tempfile.mkdtemp(prefix="guidelube-wheel-"))
        subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w",
                        str(wheels), str(REPO)], check=True)
        subprocess.run([sys.executable, "-m", "venv", str(box)], check=True)
        subprocess.run([str(py), "-m", "pip", "install", "-q", "-c",
                        str(REPO / "deploy/constraints.txt"), *map(str, wheels.glob("*.whl"))],
                       check=True)
    return str(py)


def read_plan(cfg_path: Path) -> list[dict[str, object]]:
    """The requests one controller poll sends (the adapter's own grouping)."""
    from guidelube.config import load_config
    from guidelube.io.signals import group_blocks, resolve_signals

    cfg = load_config(cfg_path)
    specs = resolve_signals(cfg.io)
    plan = []
    for dev_name, dev in cfg.io.devices.items():
        sigs = [s for s in specs.values() if s.device == dev_name]
        for block in group_blocks(sigs, dev, True):
            plan.append({"function": block.function, "start": block.start,
                         "count": block.count, "device_id": dev.device_id})
    return plan


def start_floor(py: str, port: int, plan: str, mqtt_port: int | None,
                config: Path | None = None) -> tuple[subprocess.Popen[str], float]:
    t0 = time.monotonic()
    extra = [str(mqtt_port)] if mqtt_port is not None else []
    if config is not None:
        extra += ["--config", str(config)]
    p = subprocess.Popen([py, str(REPO / "benchmarks/floor_poll.py"), "127.0.0.1", str(port),
                          "0.5", plan, *extra], stdout=subprocess.PIPE, text=True)
    assert p.stdout is not None
    p.stdout.readline()
    return p, time.monotonic() - t0


def start_controller(py: str, cfg: Path, sock: socket.socket,
                     path: str) -> tuple[subprocess.Popen[bytes], float]:
    env = dict(os.environ, NOTIFY_SOCKET=path)
    t0 = time.monotonic()
    p = subprocess.Popen([py, "-m", "guidelube.cli", "run", "--config", str(cfg),
                          "--log-level", "warning"], env=env,
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    while True:
        if sock.recv(4096).startswith(b"READY=1"):
            return p, time.monotonic() - t0


def stop(p: subprocess.Popen) -> None:
    p.terminate()
    p.wait(timeout=20)


def measure(py: str, cfg: Path, plan: str, sock: socket.socket, path: str, port: int,
            mqtt_port: int | None, args: argparse.Namespace) -> dict[str, object]:
    """One configuration: start-ups taking turns, then both side by side for the window."""
    floor_starts, ctl_starts = [], []
    # CPU time (user + system) spent up to ready: less at the mercy of a loaded box than the
    # wall time (a process waiting for a core does not count)
    floor_cpu, ctl_cpu = [], []
    pyd_starts, pyd_cpu = [], []
    for _ in range(args.starts):  # taking turns, so a load spike hits all
        p, t = start_floor(py, port, plan, mqtt_port)
        floor_cpu.append(cpu_s(p.pid))
        floor_starts.append(t)
        stop(p)
        p, t = start_floor(py, port, plan, mqtt_port, cfg)
        pyd_cpu.append(cpu_s(p.pid))
        pyd_starts.append(t)
        stop(p)
        c, t = start_controller(py, cfg, sock, path)
        ctl_cpu.append(cpu_s(c.pid))
        ctl_starts.append(t)
        stop(c)
    floor, _ = start_floor(py, port, plan, mqtt_port)
    pyd, _ = start_floor(py, port, plan, mqtt_port, cfg)
    ctl, _ = start_controller(py, cfg, sock, path)
    time.sleep(3.0)  # let them settle
    c0, f0, p0, w0 = cpu_s(ctl.pid), cpu_s(floor.pid), cpu_s(pyd.pid), time.monotonic()
    time.sleep(args.seconds)
    c1, f1, p1, w1 = cpu_s(ctl.pid), cpu_s(floor.pid), cpu_s(pyd.pid), time.monotonic()
    ctl_mem, floor_mem, pyd_mem = mem_kib(ctl.pid), mem_kib(floor.pid), mem_kib(pyd.pid)
    for p in (ctl, floor, pyd):
        stop(p)
    wall = w1 - w0
    res: dict[str, Any] = {
        "window_s": round(wall, 1),
        "controller": {"startup_s_median": statistics.median(ctl_starts),
                       "startup_s_all": ctl_starts,
                       "startup_cpu_s_median": statistics.median(ctl_cpu),
                       "cpu_pct": 100 * (c1 - c0) / wall,
                       **ctl_mem},
        "floor": {"startup_s_median": statistics.median(floor_starts),
                  "startup_s_all": floor_starts,
                  "startup_cpu_s_median": statistics.median(floor_cpu),
                  "cpu_pct": 100 * (f1 - f0) / wall,
                  **floor_mem},
    }
    # the floor that also validates the config with pydantic (floor_poll.py --config): the
    # part of the controller's footprint that its validator takes
    res["floor_with_config"] = {"startup_s_median": statistics.median(pyd_starts),
                                "startup_s_all": pyd_starts,
                                "startup_cpu_s_median": statistics.median(pyd_cpu),
                                "cpu_pct": 100 * (p1 - p0) / wall, **pyd_mem}
    res["ratio"] = {k: round(res["controller"][k] / res["floor"][k], 2)
                    for k in ("startup_s_median", "startup_cpu_s_median", "VmRSS", "Pss",
                              "VmHWM")}
    return res


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--starts", type=int, default=5)
    ap.add_argument("--box", type=Path, help="measure an edge-wheel-only venv in this directory")
    args = ap.parse_args()
    py = box_python(args.box) if args.box else sys.executable
    tmp = Path(tempfile.mkdtemp(prefix="guidelube-bench-"))
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    sim = subprocess.Popen([sys.executable, "-m", "guidelube.cli", "sim", "--port", str(port),
                            "--json"], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    broker = Broker(tmp / "broker")
    path = str(tmp / "notify.sock")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    res: dict[str, Any] = {
        "python": platform.python_version(),
        "interpreter": py,
        "machine": platform.machine(),
        "load_average_before": os.getloadavg(),
    }
    try:
        assert sim.stdout is not None
        sim.stdout.readline()
        broker.start()
        configs: dict[str, dict[str, Any]] = {
            "no_mqtt": {},
            "mqtt": {"mqtt": {"host": "127.0.0.1", "port": broker.port}},
        }
        for name, extra in configs.items():
            # the default poll period; the controller's own telemetry period
            data = sim_controller_data(tmp / name, port, controller={"poll_period_s": 0.5},
                                       **extra)
            cfg = tmp / name / "controller.toml"
            cfg.write_text(toml_dumps(data))
            plan = json.dumps(read_plan(cfg))
            res["requests_per_poll"] = len(json.loads(plan))
            res[name] = measure(py, cfg, plan, sock, path, port,
                                broker.port if "mqtt" in extra else None, args)
    finally:
        sock.close()
        broker.stop()
        stop(sim)
    res["load_average_after"] = os.getloadavg()
    print(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
