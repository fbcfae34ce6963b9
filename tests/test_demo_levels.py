"""`guidelube demo`: the simulator and the controller as separate processes over Modbus TCP
loopback on a fast clock. The default run (the source's five levels, faithful models)
reproduces the source's PRIs and oil, prints the savings table, writes the plot and the
report, well under a minute."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest


@pytest.mark.timeout(110)
@pytest.mark.timeout(300)
def test_demo_reproduces_source_levels_end_to_end_and_writes_report_and_plot(tmp_path):
    report = tmp_path / "r.json"
    png = tmp_path / "demo.png"
    # the demo's own x100 (a job change inside a late poll once gave a level-2 job the
    # next job's current: a change of conditions now ends the cutting window)
    res = subprocess.run(
        [sys.executable, "-m", "guidelube.cli", "demo", "--no-live", "--report", str(report),
         "--plot", str(png)],
        capture_output=True, text=True, timeout=250)
    assert res.returncode == 0, res.stderr
    doc = json.loads(report.read_text())
    levels = doc["levels"]
    assert [lv["level"] for lv in levels] == [1, 2, 3, 4, 5]
    assert [lv["pri_s"] for lv in levels] == [10, 15, 20, 24, 28]
    assert [lv["oil_ml"] for lv in levels] == [18, 27, 36, 43.2, 50.4]
    assert {(lv["ordinary_pri_s"], lv["ordinary_oil_ml"]) for lv in levels} == {(30, 54)}
    assert [lv["saving_pct"] for lv in levels] == [67, 50, 33, 20, 6.7]
    for pct in ("67%", "50%", "33%", "20%", "6.7%"):
        assert pct in res.stdout
    assert doc["oil_ml"] < doc["ordinary_oil_ml"]
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_demo_with_a_models_dir_lacking_files_is_a_one_line_error(tmp_path):
    res = subprocess.run(
        [sys.executable, "-m", "guidelube.cli", "demo", "--no-live", "--no-plot", "--models",
         str(tmp_path)], capture_output=True, text=True, timeout=60)
    assert res.returncode == 2
    assert res.stderr.strip() == (
        f"guidelube: --models {tmp_path}: a directory needs friction.json and current.json")


def test_demo_with_a_missing_schedule_is_a_one_line_error(tmp_path):
    res = subprocess.run(
        [sys.executable, "-m", "guidelube.cli", "demo", "--no-live", "--no-plot",
         "--schedule", str(tmp_path / "none.toml")], capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and "no such file" in res.stderr
    assert "Traceback" not in res.stderr


@pytest.mark.timeout(120)
@pytest.mark.parametrize("fault", ["device-offline:ai", "thermocouple-open:temp_tc"])
def test_demo_with_a_sensor_fault_runs_and_its_total_holds_every_cycle(tmp_path, fault):
    """Issue 9 finding 11: these faults crashed the runner (a served "offline" formatted as
    a number). (A run that ends in a pump phase now finishes it: the total holds every
    cycle; that is tested deterministically in test_controller_supervision.py.)"""
    import sqlite3

    from guidelube_tools.demo.runner import DemoOptions, run_demo

    report = run_demo(DemoOptions(job_s=150.0, duration_s=700.0, faults=[fault], live=True,
                                  workdir=tmp_path / "work"))
    conn = sqlite3.connect(tmp_path / "work" / "state.db")
    try:
        statuses = [s for (s,) in conn.execute("SELECT status FROM cycles")]
        oil = sum(o for (o,) in conn.execute("SELECT oil_ml FROM cycles"))
    finally:
        conn.close()
    # with the current module offline each poll waits out the demo's generous timeouts
    # (3 s x 3 attempts of wall time, 900 s of machine time at x100): few cycles, maybe none
    assert "pumping" not in statuses  # a last pump phase was finished, not left open
    assert report["cycles"] == len(statuses)
    assert report["oil_ml"] == pytest.approx(oil)
    codes = {a["code"] for a in report["alarms"]}
    assert ("sensor_z_current" if fault.startswith("device") else "sensor_temperature") in codes


def test_live_view_labels_the_last_cycles_decision_and_shows_no_unmeasured_im():
    """The live view showed the job now running beside the previous cycle's decision with
    nothing saying so, and `IM=1.23 A` (I_dry, R = 1) before any IM was measured."""
    pytest.importorskip("guidelube_tools.demo.runner")
    from guidelube.config.control import ControlConfig
    from guidelube_tools.demo.runner import DemoOptions, live_row

    sim = {"time": 1000.0, "served": {"z_current": 2.5, "pump_relay": False},
           "job": {"name": "level 2", "speed_rpm": 1400, "doc_mm": 1.0, "feed_mm_rev": 0.15}}
    cycle = {"cycle_no": 3, "level": 1, "ratio": 1.0, "pri_s": 10.0, "shadow": None,
             "inputs": {"conditions": {"speed_rpm": 1000.0, "doc_mm": 0.5, "feed_mm_rev": 0.1},
                        "f_dry_z_n": 510.3, "i_dry_z_a": 1.23, "im_z_a": 1.23},
             "reasons": ["z: IM not measured under these conditions yet: R = 1"]}
    db = {"cycles": [cycle], "oil_ml": 6.0, "alarms": []}
    fields = dict(live_row(sim, db, DemoOptions(), 0.0, ControlConfig())["fields"])
    assert fields["job now"].startswith("level 2: S 1400 rpm")
    assert fields["last cycle's decision"] == "#3 for S 1000 rpm, DOC 0.5 mm, f 0.1"
    assert fields["  IM"] == "not measured yet (R = 1)"
    assert "1.23" not in fields["  IM"] and fields["  I_dry"] == "1.23 A"
    measured = dict(cycle, reasons=[], inputs=dict(cycle["inputs"], im_z_a=1.51))
    fields = dict(live_row(sim, dict(db, cycles=[measured]), DemoOptions(), 0.0,
                           ControlConfig())["fields"])
    assert fields["  IM"] == "1.51 A"


def test_demo_plot_has_job_bands_a_pump_scale_and_both_oil_curves_over_one_span(tmp_path):
    """out/demo.png had no job/level bands, no y scale on the pump panel, and the guidelube
    oil curve stopped at the last cycle while the timer's ran to the end."""
    pytest.importorskip("matplotlib")
    from guidelube.config.control import ControlConfig
    from guidelube_tools.demo.runner import plot, plot_data

    def cyc(n, t, cond, level, on_s=10.0):
        return {"cycle_no": n, "started_at": t, "ended_at": t + on_s, "on_s": on_s,
                "pri_s": on_s, "oil_ml": on_s * 0.6, "status": "completed", "level": level,
                "inputs": {"conditions": dict(zip(("speed_rpm", "doc_mm", "feed_mm_rev"),
                                                  cond, strict=True))}}
    a, b = (1000, 0.5, 0.1), (1400, 1.0, 0.15)
    cycles = [cyc(1, 60, a, 1), cyc(2, 400, a, 1), cyc(3, 700, b, 2, 14.0),
              cyc(4, 1000, b, 2, 14.0)]
    samples = [{"time": float(t), "z_current": 1.5} for t in range(0, 1500, 10)]
    d = plot_data(samples, cycles, 0.0, ControlConfig())
    assert [label for *_, label in d["bands"]] == ["level 1", "level 2"]
    assert d["bands"][0][1] == d["bands"][1][0] == pytest.approx(700 / 60)
    assert [on for *_, on in d["pump"]] == [10.0, 10.0, 14.0, 14.0]  # the pump panel's scale
    assert d["oil"][0][-1] == pytest.approx(1490 / 60)  # the last sample, not the last cycle
    assert d["ordinary"][0][-1] == pytest.approx(d["oil"][0][-1])
    out = tmp_path / "demo.png"
    plot(out, samples, cycles, 0.0, ControlConfig())
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
