"""`guidelube run`, `status` and `export cuts` as a user runs them: a real controller
process on a scaled clock against the simulator, then the commands on its database."""

from __future__ import annotations

import contextlib
import csv
import json
import sqlite3
import subprocess
import sys
import textwrap
import time

import pytest
from controller_support import sim_controller_data, toml_dumps
from guidelube.clock import ScaledClock
from guidelube.config import parse_config

pytest.importorskip("guidelube_tools.sim.server")
from guidelube_tools.sim.schedule import default_schedule  # noqa: E402
from guidelube_tools.sim.server import SimServer  # noqa: E402

# x50: at x100 a pump phase of 10-28 machine seconds is 0.1-0.28 s of wall time, and a
# loaded CI machine's scheduling delays judged phases shortened or pressure not reached
SPEED = 50.0
# what the controller process has no use for (importlib.metadata's own imports among them)
RARELY_USED = ("csv", "zipfile", "email.message", "importlib.resources", "importlib.abc",
               "importlib.metadata._meta")


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "guidelube.cli", *args],
                          capture_output=True, text=True, timeout=60)


@pytest.fixture(scope="module")
def ran(tmp_path_factory):
    """One controller run of 12 simulated minutes; its config and database."""
    tmp = tmp_path_factory.mktemp("run")
    origin = time.time()
    clock = ScaledClock(SPEED, origin)
    sim = SimServer(parse_config(sim_controller_data(tmp, 1)).io, clock=clock,
                    schedule=default_schedule(job_s=600.0), initial_film=0.7)
    sim.start()
    try:
        cfg = tmp / "lathe.toml"
        cfg.write_text(toml_dumps(sim_controller_data(tmp, sim.port, controller={
            "poll_period_s": 1.0})))
        # the controller process reports which modules it imported, after a real run
        probe = textwrap.dedent(f"""
            import sys
            from guidelube.cli import main
            rc = main(["run", "--config", {str(cfg)!r}, "--speed", "{SPEED}",
                       "--clock-origin", "{origin!r}", "--duration", "720"])
            heavy = sorted(m for m in sys.modules
                           if m.split(".")[0] in ("scipy", "matplotlib", "skfuzzy", "rich", "numpy"))
            print("HEAVY=" + ",".join(heavy))
            import json, linecache
            print("LOADED=" + json.dumps({{
                "commands": sorted(m for m in sys.modules if m.startswith("guidelube.commands.")),
                "metadata": type(sys.modules.get("importlib.metadata")).__name__,
                "stdlib": sorted(m for m in sys.modules if m in {RARELY_USED!r}),
                # a traceback logged during the run would put its files there: only the
                # config modules' sources are looked for
                "sources": sorted(k for k in linecache.cache if "/guidelube/config/" in k),
            }}))
            sys.exit(rc)
        """)
        proc = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                              timeout=90)
        relay_after = sim.served()["pump_relay"]
    finally:
        sim.stop()
    return tmp, cfg, proc, relay_after


def test_run_exits_cleanly_with_the_relay_off_after_its_duration(ran):
    _, _, proc, relay_after = ran
    assert proc.returncode == 0, proc.stderr
    assert relay_after is False


def test_controller_process_imports_no_scipy_matplotlib_skfuzzy_rich_or_numpy(ran):
    # numpy too: the once-per-cycle model evaluation is plain math (memory budget)
    _, _, proc, _ = ran
    line = [x for x in proc.stdout.splitlines() if x.startswith("HEAVY=")]
    assert line == ["HEAVY="], proc.stdout


def _loaded(proc: subprocess.CompletedProcess) -> dict:
    line = [x for x in proc.stdout.splitlines() if x.startswith("LOADED=")]
    assert len(line) == 1, proc.stdout
    return json.loads(line[0].removeprefix("LOADED="))


def test_controller_process_imports_only_the_run_command_module(ran):
    # `guidelube run` registers its own command only: decide, fis, io, config never load
    assert _loaded(ran[2])["commands"] == ["guidelube.commands.run"]


def test_controller_process_does_not_load_importlib_metadata(ran):
    # pydantic's plugin loader imports it at the top for entry_points(), which the
    # controller never calls (plugins disabled): a stand-in until someone really uses it
    loaded = _loaded(ran[2])
    assert loaded["metadata"] == "_DeferredModule"
    assert loaded["stdlib"] == []


def test_controller_process_reads_no_source_of_its_config_modules(ran):
    # the config fields' docstrings are read for the JSON schema only, not at import
    # (pydantic's use_attribute_docstrings parsed every config class's source)
    assert _loaded(ran[2])["sources"] == []


def test_status_json_reports_counters_cycles_models_and_mode(ran):
    _, cfg, _, _ = ran
    r = _cli("status", "--config", str(cfg), "--json")
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert doc["mode"] == "smart"
    total = doc["counters"]["total"]["all"]
    assert total["cycles"] >= 3
    closed = [c for c in doc["last_cycles"] if c["status"] != "pumping"]
    assert closed and all(c["oil_ml"] > 0 for c in closed)
    assert set(doc["models"]) == {"friction_z", "current_z"}
    assert doc["active_alarms"] == []
    refill = doc["refill"]  # the forecast: no full day of use yet in this short run
    assert refill["reservoir_ml"] < refill["reservoir_low_ml"] * 10 and refill["refill_days"] is None


def test_status_text_names_oil_alarms_and_last_cycles(ran):
    _, cfg, _, _ = ran
    r = _cli("status", "--config", str(cfg))
    assert r.returncode == 0, r.stderr
    assert "oil:" in r.stdout and "active alarms: none" in r.stdout
    assert "last cycles:" in r.stdout and "level" in r.stdout


def test_export_cuts_writes_one_row_per_cutting_window_for_the_trainer(ran, tmp_path):
    _, cfg, _, _ = ran
    out = tmp_path / "cuts.csv"
    r = _cli("export", "cuts", "--config", str(cfg), "--since", "0", str(out))
    assert r.returncode == 0, r.stderr
    rows = list(csv.DictReader(out.open()))
    assert len(rows) >= 5
    first = rows[0]
    for col in ("speed_rpm", "doc_mm", "feed_mm_rev", "IZ_lubricated_A", "IX_lubricated_A",
                "spindle_A", "mode", "since_lube_s", "T_temp_ta_C"):
        assert col in first
    assert {(r["speed_rpm"], r["doc_mm"], r["feed_mm_rev"]) for r in rows} <= {
        ("1000", "0.5", "0.1"), ("750", "0.5", "0.25"), ("500", "1", "0.25"),
        ("500", "1.5", "0.4"), ("250", "1.5", "0.5")}
    assert all(1.0 < float(r["IZ_lubricated_A"]) < 4.0 for r in rows)
    # ISO 8601 with the zone's offset: the same instant as started_at wherever it is read
    from datetime import datetime

    for row in rows:
        t = datetime.fromisoformat(row["time"])
        assert t.tzinfo is not None and t.timestamp() == int(float(row["started_at"]))
        assert row["since_lube_s"] == "" or float(row["since_lube_s"]) >= 0
    later = _cli("export", "cuts", "--config", str(cfg), "--since", "2100-01-01", "-")
    assert later.returncode == 0 and len(later.stdout.strip().splitlines()) == 1  # header


def test_status_on_a_missing_database_is_one_line(tmp_path):
    r = _cli("status", "--db", str(tmp_path / "nope.db"))
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0
    assert "no state database" in r.stderr and "Traceback" not in r.stderr


def test_export_with_a_bad_since_is_one_line(tmp_path, ran):
    _, cfg, _, _ = ran
    r = _cli("export", "cuts", "--config", str(cfg), "--since", "yesterday", "x.csv")
    assert r.returncode == 2 and "--since 'yesterday'" in r.stderr


def test_run_with_a_bad_config_is_one_line_and_touches_nothing(tmp_path):
    cfg = tmp_path / "bad.toml"
    cfg.write_text('[pump]\nmax_on_s = 900\n[state]\ndb_path = "%s"\n' % (tmp_path / "s.db"))
    r = _cli("run", "--config", str(cfg))
    assert r.returncode == 2
    assert r.stderr.strip() == "guidelube: bad.toml [pump] max_on_s = 900: must be <= 600"
    assert not (tmp_path / "s.db").exists()


@contextlib.contextmanager
def _pumping(tmp_path):
    """A `guidelube run` process in the middle of a pump phase against the simulator at x20:
    (the process, the simulator). Killed on the way out if a test left it running."""
    origin = time.time()
    sim = SimServer(parse_config(sim_controller_data(tmp_path, 1)).io,
                    clock=ScaledClock(20.0, origin), schedule=default_schedule(job_s=600.0),
                    initial_film=0.7)
    sim.start()
    proc = None
    try:
        cfg = tmp_path / "lathe.toml"
        cfg.write_text(toml_dumps(sim_controller_data(tmp_path, sim.port, pump={
            "min_off_s": 0.0})))
        proc = subprocess.Popen(
            [sys.executable, "-m", "guidelube.cli", "run", "--config", str(cfg), "--speed",
             "20", "--clock-origin", repr(origin)], stdout=subprocess.PIPE,
            stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 30
        while not sim.served()["pump_relay"] and time.monotonic() < deadline:
            time.sleep(0.02)
        assert sim.served()["pump_relay"], "the pump never started"
        yield proc, sim
    finally:
        if proc is not None and proc.poll() is None:
            proc.kill()
        if proc is not None:
            proc.communicate()
        sim.stop()


@pytest.mark.parametrize("sig", ["SIGTERM", "SIGINT", "SIGHUP", "SIGQUIT"])
def test_signal_while_pumping_switches_the_relay_off_records_the_phase_and_exits_0(
        tmp_path, sig):
    """A clean stop mid-pump left its cycle `pumping` with 0 oil until the next start
    repaired it: the shutdown path closes the phase with the relay's confirmed ON time and
    stores its event/lube before it exits."""
    import signal as signals

    with _pumping(tmp_path) as (proc, sim):
        deadline = time.monotonic() + 30
        while sim.state()["pump_on_time_s"] < 4.0 and time.monotonic() < deadline:
            time.sleep(0.02)  # polling the simulator: 4 machine s into the phase
        proc.send_signal(getattr(signals, sig))
        out, err = proc.communicate(timeout=20)
        assert proc.returncode == 0, err
        assert sim.served()["pump_relay"] is False
        real_on_s = sim.state()["pump_on_time_s"]
    db = sqlite3.connect(tmp_path / "state.db")
    try:
        rows = db.execute("SELECT cycle_no, status, on_s, oil_ml FROM cycles").fetchall()
        lube = [json.loads(p) for (p,) in db.execute(
            "SELECT payload FROM outbox WHERE kind = 'lube'")]
    finally:
        db.close()
    assert len(rows) == 1 and rows[0][1] == "aborted", rows
    assert abs(rows[0][2] - real_on_s) <= 2.0, (rows, real_on_s)  # within a poll
    assert rows[0][3] == pytest.approx(rows[0][2] * 1.8, rel=1e-6)
    assert [e["cycle_no"] for e in lube] == [1], lube


def test_signals_that_would_kill_the_box_mid_pump_are_ignored_and_sigquit_stops_it_cleanly(
        tmp_path):
    """SIGUSR1/2, SIGXCPU, real-time signals (ignored) and SIGQUIT (a stop) killed the box
    mid-pump by their default action, without its shutdown path: the relay stayed ON until
    the module's watchdog dropped it, the cycle left `pumping`."""
    import signal as signals

    with _pumping(tmp_path) as (proc, sim):
        for sig in (signals.SIGUSR1, signals.SIGUSR2, signals.SIGUSR1, signals.SIGXCPU,
                    signals.SIGRTMIN + 2):
            proc.send_signal(sig)
            time.sleep(0.1)
        assert proc.poll() is None, "an ignorable signal killed the box"
        proc.send_signal(signals.SIGQUIT)
        _, err = proc.communicate(timeout=20)
        assert proc.returncode == 0, err
        assert sim.served()["pump_relay"] is False
        assert err.count("SIGUSR1 ignored") == 1 and err.count("SIGUSR2 ignored") == 1, err
        assert "SIGXCPU ignored" in err and "SIGRTMIN+2 ignored" in err
        assert "stopped (SIGQUIT)" in err


def test_a_damaged_state_file_is_moved_aside_the_relay_switched_off_first_and_run_goes_on(
        tmp_path):
    # issue 21: nothing at start is fatal but a config the box cannot run; a damaged state
    # database is kept for analysis and the controller runs on (it used to exit 2 here)
    clock = ScaledClock(1.0)
    sim = SimServer(parse_config(sim_controller_data(tmp_path, 1)).io, clock=clock,
                    schedule=default_schedule(job_s=600.0))
    sim.start()
    try:
        sim.machine.set_relay(True)  # left ON by whatever ran before
        # the maker's timer pumps at once, and a planned end lets the phase finish: a short
        # ordinary phase keeps the run short
        data = sim_controller_data(tmp_path, sim.port, control={"ordinary_on_s": 2.0})
        (tmp_path / "state.db").write_bytes(b"not a database " * 200)
        cfg = tmp_path / "lathe.toml"
        cfg.write_text(toml_dumps(data))
        r = _cli("run", "--config", str(cfg), "--duration", "3")
        assert r.returncode == 0, r.stderr
        assert "Traceback" not in r.stderr
        assert sim.served()["pump_relay"] is False
        assert list(tmp_path.glob("state.db.damaged-*")), sorted(p.name for p in tmp_path.iterdir())
    finally:
        sim.stop()
