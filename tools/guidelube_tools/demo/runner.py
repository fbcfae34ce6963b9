"""The full demo: the simulated lathe and the controller as the separate processes they are
in a plant, talking Modbus TCP over loopback on a shared fast clock, with a live view, the
end table per level against ordinary mode, a PNG plot and a JSON report.

    guidelube sim  (process 1) <--Modbus TCP 127.0.0.1--> guidelube run  (process 2)
            ^ stdin "state" (live view)                          | state DB (SQLite WAL)
            +------------------------ this process --------------+

Nothing here decides anything: the numbers in the table are the controller's own cycle
records, read back from its state database after the run.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import socket
import sqlite3
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from guidelube.errors import GuidelubeError, InputError

from guidelube_tools.sim.roles import SIGNAL_ROLES
from guidelube_tools.toml_write import dumps

REPO_SIM_IO = Path(__file__).resolve().parent.parent / "sim" / "sim_io.toml"
SIGNALS = SIGNAL_ROLES  # the simulator's wiring, role by role (sim/roles.py)
SOURCE_LEVELS = [  # (name, speed, doc, feed): the source's five validation levels
    ("finishing", 1000.0, 0.5, 0.1), ("level 2", 750.0, 0.5, 0.25),
    ("medium turning", 500.0, 1.0, 0.25), ("level 4", 500.0, 1.5, 0.4),
    ("rough turning", 250.0, 1.5, 0.5),
]


@dataclass
class DemoOptions:
    mode: str = "smart"
    models: str = "faithful"
    speed: float = 100.0
    job_s: float = 660.0
    duration_s: float | None = None
    schedule: Path | None = None
    faults: list[str] = field(default_factory=list)
    mqtt_url: str | None = None
    report: Path | None = None
    plot: Path | None = None
    live: bool = True
    workdir: Path | None = None


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _models_section(spec: str) -> dict[str, str]:
    if spec in ("faithful", "default"):
        return {"friction_z": spec, "current_z": spec}
    d = Path(spec)
    f, c = d / "friction.json", d / "current.json"
    if not (f.is_file() and c.is_file()):
        raise InputError(f"--models {spec}: a directory needs friction.json and current.json")
    return {"friction_z": str(f.resolve()), "current_z": str(c.resolve())}


def write_schedule(path: Path, jobs: list[Any], warmup_s: float) -> float:
    """The simulator's schedule: an idle warm-up (the controller boots while the machine
    stands), then the jobs once. Returns the machine time the jobs take."""
    lines = ["repeat = false", "", "[[job]]", 'name = "warm-up"', 'kind = "idle"',
             f"duration_s = {warmup_s!r}", ""]
    for j in jobs:
        lines += ["[[job]]", f"name = {json.dumps(j.name)}", f"duration_s = {j.duration_s!r}"]
        if j.idle:
            lines += ['kind = "idle"', ""]
            continue
        lines += [f"speed_rpm = {j.speed_rpm!r}", f"doc_mm = {j.doc_mm!r}",
                  f"feed_mm_rev = {j.feed_mm_rev!r}", f"cut_length_mm = {j.cut_length_mm!r}", ""]
    path.write_text("\n".join(lines))
    return float(sum(j.duration_s for j in jobs))


def _jobs(opts: DemoOptions) -> list[Any]:
    from guidelube_tools.sim.schedule import Job, default_cut_length_mm, load_schedule

    if opts.schedule is not None:
        if not opts.schedule.is_file():
            raise InputError(f"--schedule {opts.schedule}: no such file")
        return list(load_schedule(opts.schedule).jobs)
    if not opts.job_s > 0:
        raise InputError(f"--job-s = {opts.job_s}: must be > 0")
    return [Job(name, opts.job_s, s, d, f, default_cut_length_mm(d))
            for name, s, d, f in SOURCE_LEVELS]


def controller_config(work: Path, port: int, opts: DemoOptions) -> dict[str, Any]:
    import tomllib

    data = tomllib.loads(REPO_SIM_IO.read_text())
    data["io"]["buses"]["sim"]["port"] = port
    # On a fast clock a wall-time hiccup of the box (a busy CPU) is many machine seconds:
    # generous Modbus timeouts and staleness keep a loaded laptop from looking like a
    # sensor fault, and a generous module watchdog (the simulated coupler counts its time in
    # machine seconds: the default 10 s is 0.1 s of wall time at x100) keeps it from
    # dropping the pump in the middle of a cycle. A plant config keeps the defaults.
    for dev in data["io"]["devices"].values():
        dev.update({"timeout_s": 3.0, "retries": 2, "watchdog_timeout_s": 60.0})
    data.update({
        "supervision": {"stale_after_s": 60.0},
        "machine": {"site": "demo", "machine_id": "demo-lathe"},
        "models": _models_section(opts.models),
        "state": {"db_path": str(work / "state.db")},
        "cutting": {"source": "plc"},
        "pump": {"min_off_s": 2.0},
        "controller": {"mode": opts.mode, "poll_period_s": 1.0, "signals": dict(SIGNALS)},
    })
    if opts.mqtt_url:
        data["mqtt"] = {"url": opts.mqtt_url}
    return data


class _Sim:
    """The simulator process; `state()` asks it over stdin (its own command channel)."""

    def __init__(self, args: list[str], env: dict[str, str]) -> None:
        self.proc = subprocess.Popen(
            args, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
            text=True, bufsize=1, env=env)
        self._lock = threading.Lock()
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline()
        if not line:
            err = self.proc.stderr.read() if self.proc.stderr else ""
            raise GuidelubeError(f"the simulator did not start: {err.strip()[-300:]}")
        self.ready = json.loads(line)

    def state(self) -> dict[str, Any] | None:
        with self._lock:
            if self.proc.poll() is not None or self.proc.stdin is None:
                return None
            try:
                self.proc.stdin.write("state\n")
                self.proc.stdin.flush()
                assert self.proc.stdout is not None
                line = self.proc.stdout.readline()
                return json.loads(line) if line else None
            except (OSError, ValueError):
                return None

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        for f in (self.proc.stdin, self.proc.stdout, self.proc.stderr):
            if f is not None:
                f.close()


def _read_db(db: Path) -> dict[str, Any]:
    if not db.exists():
        return {"cycles": [], "oil_ml": 0.0}
    conn = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=2)
    conn.row_factory = sqlite3.Row
    try:
        cycles = [dict(r) for r in conn.execute("SELECT * FROM cycles ORDER BY cycle_no")]
        total = conn.execute(
            "SELECT oil_ml FROM counters WHERE scope = 'total'").fetchone()
        alarms = [dict(r) for r in conn.execute(
            "SELECT code, message FROM alarms WHERE cleared_at IS NULL")]
    except sqlite3.OperationalError:
        return {"cycles": [], "oil_ml": 0.0, "alarms": []}
    finally:
        conn.close()
    for c in cycles:
        for k in ("inputs", "reasons", "shadow"):
            if c.get(k):
                c[k] = json.loads(c[k])
    return {"cycles": cycles, "oil_ml": float(total[0]) if total else 0.0, "alarms": alarms}


def _ordinary_oil_so_far(elapsed_s: float, on_s: float, off_s: float, flow: float) -> float:
    period = on_s + off_s
    full, rest = divmod(max(0.0, elapsed_s), period)
    return (full * on_s + min(rest, on_s)) * flow / 60.0


class LiveView:
    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled
        self._live: Any = None
        self._last_plain = 0.0

    def __enter__(self) -> LiveView:
        if self.enabled and sys.stdout.isatty():
            try:
                from rich.live import Live

                self._live = Live(refresh_per_second=4, transient=False)
                self._live.__enter__()
            except ImportError:
                self._live = None
        return self

    def __exit__(self, *exc: object) -> None:
        if self._live is not None:
            self._live.__exit__(None, None, None)

    def update(self, row: dict[str, Any]) -> None:
        if not self.enabled:
            return
        if self._live is not None:
            from rich.table import Table

            t = Table(title=f"guidelube demo - {row['clock']}  ({row['mode']} mode)",
                      show_header=False)
            t.add_column("what")
            t.add_column("value")
            for k, v in row["fields"]:
                t.add_row(k, v)
            self._live.update(t)
            return
        now = time.monotonic()
        if now - self._last_plain >= 2.0:  # not a terminal: one line every 2 s
            self._last_plain = now
            line = f"[{row['clock']}] " + "  ".join(
                f"{k.strip()}={v}" for k, v in row["fields"][:10])
            sys.stdout.write(line + "\n")
            sys.stdout.flush()


def _fmt(v: Any, spec: str = ".2f", unit: str = "") -> str:
    if isinstance(v, str):  # what the simulator serves for a fault: "offline", "open circuit"
        return v
    if (v is None or isinstance(v, bool) or not isinstance(v, int | float)
            or not math.isfinite(v)):
        return "-"
    return f"{v:{spec}}{unit}"


def _number(v: Any) -> float | None:
    """A served value as a number, None for a fault's text or nothing."""
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        return None
    return float(v)


def live_row(sim_state: dict[str, Any] | None, db: dict[str, Any], opts: DemoOptions,
             t0: float, control: Any) -> dict[str, Any]:
    vals = (sim_state or {}).get("served", {})
    job = (sim_state or {}).get("job") or {}
    now = float((sim_state or {}).get("time", t0))
    last = db["cycles"][-1] if db["cycles"] else None
    inputs = (last or {}).get("inputs") or {}
    shadow = (last or {}).get("shadow")
    shown = shadow if opts.mode == "shadow" and shadow else last
    ordinary = _ordinary_oil_so_far(now - t0, control.ordinary_on_s, control.ordinary_off_s,
                                    control.pump_flow_ml_min)
    temps = "/".join(_fmt(vals.get(f"temp_t{c}"), ".1f") for c in "abcd")
    cond = inputs.get("conditions") or {}
    # the decision shown is the last cycle's, taken for the job of its start: labelled so,
    # never read as a decision for the job now running beside it
    decided = ("-" if last is None else
               f"#{last.get('cycle_no')} for S {_fmt(cond.get('speed_rpm'), 'g')} rpm, DOC "
               f"{_fmt(cond.get('doc_mm'), 'g')} mm, f {_fmt(cond.get('feed_mm_rev'), 'g')}"
               + (" (smart, recorded in shadow)" if opts.mode == "shadow" and shadow else ""))
    # until a cut under those conditions was measured, the decision used I_dry for IM
    # (R = 1): that is not a measured IM and is not shown as one
    measured = not any("IM not measured" in str(r) for r in (last or {}).get("reasons") or [])
    im = _fmt(inputs.get("im_z_a"), ".2f", " A") if measured else "not measured yet (R = 1)"
    fields = [
        ("job now", f"{job.get('name', '-')}: S {_fmt(job.get('speed_rpm'), 'g')} rpm, DOC "
                    f"{_fmt(job.get('doc_mm'), 'g')} mm, f {_fmt(job.get('feed_mm_rev'), 'g')}"),
        ("Z current", _fmt(vals.get("z_current"), ".2f", " A")),
        ("X current", _fmt(vals.get("x_current"), ".2f", " A")),
        ("spindle", _fmt(vals.get("spindle_current"), ".2f", " A")),
        ("temps TA/TB/TC/TD", temps + " C"),
        ("last cycle's decision", decided),
        ("  F_dry", _fmt(inputs.get("f_dry_z_n"), ".1f", " N")),
        ("  I_dry", _fmt(inputs.get("i_dry_z_a"), ".2f", " A")),
        ("  IM", im),
        ("  R", _fmt((shown or {}).get("ratio"), ".2f")),
        ("  level", str((shown or {}).get("level") or "-")),
        ("  PRI", _fmt((shown or {}).get("pri_s"), "g", " s")),
        ("pump", "ON" if vals.get("pump_relay") is True else "off"),
        ("oil so far", f"{db['oil_ml']:.1f} ml (ordinary mode: {ordinary:.1f} ml)"),
        ("alarms", ", ".join(a["code"] for a in db.get("alarms", [])) or "none"),
    ]
    clock = time.strftime("%H:%M:%S", time.gmtime(max(0.0, now - t0)))
    return {"clock": f"t+{clock}", "mode": opts.mode, "fields": fields, "time": now,
            "z_current": _number(vals.get("z_current")), "pump": vals.get("pump_relay") is True,
            "oil_ml": db["oil_ml"], "ordinary_oil_ml": ordinary}


def level_results(cycles: list[dict[str, Any]], mode: str, control: Any) -> list[dict[str, Any]]:
    """Per job's conditions, the steady decision: the last completed cycle there. `oil_ml`
    is the decision's dose (PRI x flow, the source's table); `pumped_oil_ml` the record's,
    what the relay did (its confirmed ON time: within a poll of the PRI)."""
    from guidelube.core.control_law import oil_ml, ordinary_decision

    ordinary = ordinary_decision(control)
    groups: dict[tuple[float, float, float], list[dict[str, Any]]] = {}
    for c in cycles:
        cond = (c.get("inputs") or {}).get("conditions") or {}
        key = (cond.get("speed_rpm"), cond.get("doc_mm"), cond.get("feed_mm_rev"))
        if c["status"] != "completed" or None in key:
            continue
        groups.setdefault(key, []).append(c)  # type: ignore[arg-type]
    out = []
    for i, (key, cs) in enumerate(groups.items(), start=1):
        last = cs[-1]
        basis = last.get("shadow") if mode == "shadow" and last.get("shadow") else last
        level = basis.get("level") or last.get("level")
        # the PLC serves float32: 0.1 comes back as 0.10000000149
        name = next((n for n, s, d, f in SOURCE_LEVELS
                     if all(abs(a - b) < 1e-4 for a, b in zip((s, d, f), key, strict=True))),
                    f"job {i}")
        pri = float(basis["pri_s"])
        oil = oil_ml(pri, control.pump_flow_ml_min)
        inputs = last.get("inputs") or {}
        out.append({
            "level": int(level) if level is not None else i,
            "name": name,
            "speed_rpm": round(key[0], 4), "doc_mm": round(key[1], 4),
            "feed_mm_rev": round(key[2], 4),
            "friction_n": inputs.get("f_dry_z_n"), "dry_current_a": inputs.get("i_dry_z_a"),
            "current_a": inputs.get("im_z_a"), "ratio": basis.get("ratio"),
            "pri_s": pri, "oil_ml": round(oil, 6),
            "pumped_pri_s": float(last["pri_s"]), "pumped_oil_ml": round(float(last["oil_ml"]), 6),
            "ordinary_pri_s": ordinary.pri_s, "ordinary_oil_ml": ordinary.oil_ml,
            "saving_pct": float(f"{100.0 * (1 - oil / ordinary.oil_ml):.2g}"),
            "cycles": len(cs),
        })
    return sorted(out, key=lambda r: r["level"])


def plot_data(samples: list[dict[str, Any]], cycles: list[dict[str, Any]], t0: float,
              control: Any) -> dict[str, Any]:
    """What the demo's plot draws, in machine minutes: the job bands (each run of cycles
    under the same cutting conditions, labelled with its level), the pump's ON time per
    cycle (s), and both cumulative oil curves over the same span (0 to the run's end)."""
    ts = [(s["time"] - t0) / 60 for s in samples if s["z_current"] is not None]
    ends = [((c.get("ended_at") or c["started_at"]) - t0) / 60 for c in cycles]
    end = max([0.0, *ts, *ends])
    bands: list[list[Any]] = []
    for c in cycles:
        cond = (c.get("inputs") or {}).get("conditions") or {}
        key = (cond.get("speed_rpm"), cond.get("doc_mm"), cond.get("feed_mm_rev"))
        level = c.get("level") or (c.get("shadow") or {}).get("level")
        start = (c["started_at"] - t0) / 60
        if bands and bands[-1][3] == key:
            if bands[-1][2] is None and level is not None:
                bands[-1][2] = level
            continue
        if bands:
            bands[-1][1] = start
        bands.append([start, end, level, key])
    pump = [((c["started_at"] - t0) / 60, (c["on_s"] or c["pri_s"]) / 60,
             float(c["on_s"] or c["pri_s"])) for c in cycles]
    xs, ys, acc = [0.0], [0.0], 0.0
    for c in cycles:
        if c["status"] != "completed":
            continue
        acc += float(c["oil_ml"])
        xs.append((c["ended_at"] - t0) / 60)
        ys.append(acc)
    xs.append(end)  # held to the run's end: both curves span the same time
    ys.append(acc)
    grid = [end * k / 200 for k in range(200)] + [end]
    ordinary = [_ordinary_oil_so_far(g * 60, control.ordinary_on_s, control.ordinary_off_s,
                                     control.pump_flow_ml_min) for g in grid]
    return {"current": (ts, [s["z_current"] for s in samples if s["z_current"] is not None]),
            "bands": [(a, b, f"level {lv}" if lv is not None else f"job {i + 1}")
                      for i, (a, b, lv, _) in enumerate(bands)],
            "pump": pump, "oil": (xs, ys), "ordinary": (grid, ordinary), "end": end}


def plot(path: Path, samples: list[dict[str, Any]], cycles: list[dict[str, Any]],
         t0: float, control: Any) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    d = plot_data(samples, cycles, t0, control)
    fig, axes = plt.subplots(3, 1, figsize=(10, 8), sharex=True)
    for i, (a, b, label) in enumerate(d["bands"]):  # the job (and its level) behind each panel
        for ax in axes:
            ax.axvspan(a, b, color="0.92" if i % 2 == 0 else "0.97", zorder=0)
        axes[0].text((a + b) / 2, 1.0, label, transform=axes[0].get_xaxis_transform(),
                     ha="center", va="bottom", fontsize=8)
    axes[0].plot(*d["current"], lw=0.7)
    axes[0].set_ylabel("Z current (A)")
    for start, dur, on_s in d["pump"]:
        axes[1].bar(start, on_s, width=max(dur, d["end"] / 500), align="edge",
                    color="tab:blue")
    axes[1].set_ylabel("pump ON per cycle (s)")
    axes[1].set_ylim(bottom=0)
    axes[2].step(*d["oil"], where="post", label="guidelube (this run)")
    axes[2].plot(*d["ordinary"], "--", label="ordinary mode (maker's timer)")
    axes[2].set_ylabel("cumulative oil (ml)")
    axes[2].set_xlabel("machine time (min)")
    axes[2].set_xlim(0, d["end"] or 1)
    axes[2].legend()
    fig.suptitle("guidelube demo: Z current, pump ON time, cumulative oil (bands: jobs)",
                 y=0.995)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def run_demo(opts: DemoOptions) -> dict[str, Any]:
    from guidelube.config import parse_config

    if not (opts.speed > 0 and math.isfinite(opts.speed)):
        raise InputError(f"--speed = {opts.speed}: must be a number > 0")
    own_dir = opts.workdir is None
    work = Path(tempfile.mkdtemp(prefix="guidelube-demo-")) if own_dir else Path(opts.workdir)
    work.mkdir(parents=True, exist_ok=True)
    sim: _Sim | None = None
    ctl: subprocess.Popen[bytes] | None = None
    try:
        schedule = work / "schedule.toml"
        # the controller takes a few wall seconds to start; the machine stands meanwhile
        warmup_s = 5.0 * opts.speed
        jobs_s = write_schedule(schedule, _jobs(opts), warmup_s)
        # end just before the schedule does, so the run ends on a working machine
        duration = opts.duration_s if opts.duration_s is not None else max(1.0, jobs_s - 5)
        if not duration > 0:
            raise InputError(f"--duration = {duration}: must be > 0")
        port = _free_port()
        data = controller_config(work, port, opts)
        cfg_path = work / "controller.toml"
        cfg_path.write_text(dumps(data))
        cfg = parse_config(data, str(cfg_path))  # a bad --models DIR fails here, clearly
        origin = time.time()
        env = dict(os.environ)
        env.pop("NOTIFY_SOCKET", None)
        exe = [sys.executable, "-m", "guidelube.cli"]
        sim_args = [*exe, "sim", "--port", str(port), "--json", "--speed", str(opts.speed),
                    "--clock-origin", repr(origin), "--schedule", str(schedule)]
        for f in opts.faults:
            sim_args += ["--fault", f]
        sim = _Sim(sim_args, env)
        # the schedule runs from the simulator's start, which is some wall time after the
        # origin (seconds on a loaded box, hundreds of machine seconds at x100): the run's
        # end and the first job's time are counted from it, or the last job is cut short
        start = float(sim.ready["ready"]["schedule_start"])
        ctl_log = (work / "controller.log").open("wb")
        ctl = subprocess.Popen(
            [*exe, "run", "--config", str(cfg_path), "--speed", str(opts.speed),
             "--clock-origin", repr(origin), "--until", repr(start + warmup_s + duration),
             "--mode", opts.mode,
             "--log-level", "warning"],
            stdout=ctl_log, stderr=ctl_log, env=env)
        samples: list[dict[str, Any]] = []
        t0 = start + warmup_s  # machine time when the first job starts
        db_path = work / "state.db"
        with LiveView(opts.live) as view:
            while ctl.poll() is None:
                st = sim.state()
                row = live_row(st, _read_db(db_path), opts, t0, cfg.control)
                if row["time"] >= t0:
                    samples.append(row)
                view.update(row)
                time.sleep(0.1)
        ctl_log.close()
        if ctl.returncode != 0:
            tail = (work / "controller.log").read_text(errors="replace").strip()[-400:]
            raise GuidelubeError(f"the controller exited with {ctl.returncode}: {tail}")
        db = _read_db(db_path)
        levels = level_results(db["cycles"], opts.mode, cfg.control)
        report = {
            "mode": opts.mode, "models": opts.models, "speed": opts.speed,
            "duration_s": duration, "faults": opts.faults,
            "oil_ml": db["oil_ml"],
            "ordinary_oil_ml": _ordinary_oil_so_far(duration, cfg.control.ordinary_on_s,
                                                    cfg.control.ordinary_off_s,
                                                    cfg.control.pump_flow_ml_min),
            "cycles": len(db["cycles"]), "alarms": db["alarms"], "levels": levels,
        }
        if opts.plot is not None:
            plot(opts.plot, samples, db["cycles"], t0, cfg.control)
            report["plot"] = str(opts.plot)
        if opts.report is not None:
            opts.report.write_text(json.dumps(report, indent=2, default=str) + "\n")
        return report
    finally:
        if ctl is not None and ctl.poll() is None:
            ctl.terminate()
            try:
                ctl.wait(timeout=10)
            except subprocess.TimeoutExpired:
                ctl.kill()
                ctl.wait()
        if sim is not None:
            sim.stop()
        if own_dir:
            shutil.rmtree(work, ignore_errors=True)
