"""The shadow ledger (guidelube.state.shadow) over real cycle records, and every place that
shows it without a controller: `guidelube status` (text, --json, --shadow-report), the web
page's History body. Status never crashes on what the database can hold (Hypothesis)."""

from __future__ import annotations

import json
import math
import sqlite3
import subprocess
import sys
import xml.etree.ElementTree as ET
from datetime import datetime, timedelta

import pytest
from guidelube.hmi import pages
from guidelube.hmi.history import HistoryReader
from guidelube.state import CycleEnd, StateStore, local_day
from guidelube.state.shadow import period_starts, shadow_curve, shadow_ledger, undecided_reason
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

FLOW = 36.0  # ml/min
TIMER_PRI = 30.0
NOW = datetime(2027, 3, 10, 15, 0).timestamp()  # a Wednesday afternoon, local time


def _smart(level: int, pri: float) -> dict:
    return {"level": level, "base_pri_s": pri, "ratio": 1.0, "pri_s": pri,
            "oil_ml": pri * FLOW / 60.0, "mode": "smart", "pause_s": 60.0,
            "unmargined_level": level, "friction_margin_n": 0.0, "margin_raised": False}


TIMER = {"level": None, "base_pri_s": TIMER_PRI, "ratio": 1.0, "pri_s": TIMER_PRI,
         "oil_ml": 18.0, "mode": "ordinary", "pause_s": 60.0}


def _cycle(store: StateStore, n: int, at: float, shadow: dict | None, reasons: list[str],
           *, on_s: float = TIMER_PRI, run_mode: str = "shadow",
           cond: tuple = (1000, 0.5, 0.1)) -> None:
    store.begin_cycle(cycle_no=n, started_at=at, decision=TIMER, run_mode=run_mode,
                      shadow=shadow, inputs={"conditions": dict(zip(
                          ("speed_rpm", "doc_mm", "feed_mm_rev"), cond, strict=True))},
                      reasons=reasons, cycle_state={"mode": run_mode})
    store.end_cycle(CycleEnd(n, at + on_s, "completed", on_s, on_s * FLOW / 60.0, "ordinary",
                             None, local_day(at)), {"mode": run_mode})


@pytest.fixture
def db(tmp_path):
    """Shadow cycles: 3 today at level 1, 2 on Monday at level 3, 1 ten days ago at level
    5; 3 undecided (untrusted input, extrapolated, no model); 1 smart-mode cycle that is no
    shadow cycle."""
    path = tmp_path / "state.db"
    store = StateStore(path, machine="lathe-1")
    today = period_starts(NOW)["today"]
    monday = period_starts(NOW)["this_week"]
    n = 0
    for k in range(3):
        n += 1
        _cycle(store, n, today + 3600 * (k + 1), _smart(1, 10.0), [])
    for k in range(2):
        n += 1
        _cycle(store, n, monday + 3600 * (k + 1), _smart(3, 18.0), [])
    n += 1
    _cycle(store, n, today - 10 * 86_400 + 60, _smart(5, 26.0), [], cond=(2600, 2.5, 0.3))
    for why in ("ordinary fallback: z_current: stale (last good read 4 s ago)",
                "ordinary fallback: friction_z: speed_rpm = 9000 far outside the trained "
                "range 800..2600",
                "ordinary fallback: no valid current_z model"):
        n += 1
        _cycle(store, n, today + 4 * 3600 + n, None, [why])
    n += 1
    _cycle(store, n, today + 9000, None, [], run_mode="smart")
    store.close()
    return path


def _sums(path):
    """The figures recomputed straight from the records (what the ledger must equal)."""
    conn = sqlite3.connect(path)
    pumped = smart = 0.0
    cycles = 0
    for oil, shadow in conn.execute(
            "SELECT oil_ml, shadow FROM cycles WHERE run_mode = 'shadow'"):
        if shadow is not None:
            cycles += 1
            pumped += oil
            smart += json.loads(shadow)["oil_ml"]
    conn.close()
    return cycles, pumped, smart


def test_ledger_sums_the_decided_shadow_cycles_per_period_and_level(db):
    conn = sqlite3.connect(db)
    led = shadow_ledger(conn, NOW)
    cycles, pumped, smart = _sums(db)
    assert led["cycles"] == cycles == 6
    assert led["pumped_ml"] == pytest.approx(pumped, abs=0.05) and pumped == pytest.approx(108)
    assert led["smart_ml"] == pytest.approx(smart, abs=0.05)
    assert led["saving_pct"] == pytest.approx(100 * (1 - led["smart_ml"] / led["pumped_ml"]))
    per = led["periods"]
    assert per["today"]["cycles"] == 3 and per["today"]["smart_ml"] == pytest.approx(18.0)
    # Monday's two are in this week and in the last 7 days; the level-5 one only in the total
    assert per["this_week"]["cycles"] == 5 and per["last_7_days"]["cycles"] == 5
    assert per["total"]["cycles"] == 6
    assert {k: v["cycles"] for k, v in led["levels"].items()} == {"1": 3, "3": 2, "5": 1}
    assert led["undecided"] == 3
    assert led["undecided_reasons"] == {"untrusted_input": 1, "extrapolated": 1,
                                        "no_model": 1, "other": 0}
    assert led["undecided_pumped_ml"] == pytest.approx(54.0)
    # the last cycles side by side: the newest undecided ones first, then decided ones
    last = led["last_cycles"]
    assert [c["smart_level"] for c in last][:4] == [None, None, None, 1]
    assert last[3]["smart_pri_s"] == 10.0 and last[3]["pri_s"] == TIMER_PRI
    # the cumulative curve ends at the ledger's figures
    curve = shadow_curve(conn)
    assert curve[-1][1] == pytest.approx(led["pumped_ml"], abs=0.05)
    assert curve[-1][2] == pytest.approx(led["smart_ml"], abs=0.05)
    conn.close()


def test_ledger_survives_a_restart_because_it_is_read_from_the_records(db):
    store = StateStore(db, machine="lathe-1")
    before = store.shadow(NOW)
    store.close()
    store = StateStore(db, machine="lathe-1")  # the controller started again
    _cycle(store, 100, NOW - 60, _smart(2, 14.0), [])
    after = store.shadow(NOW)
    store.close()
    assert after["cycles"] == before["cycles"] + 1
    assert after["pumped_ml"] == pytest.approx(before["pumped_ml"] + 18.0, abs=0.05)
    assert after["smart_ml"] == pytest.approx(before["smart_ml"] + 14 * FLOW / 60, abs=0.05)


def test_undecided_reasons_are_read_from_the_recorded_reasons():
    assert undecided_reason(["ordinary fallback: no friction_z model configured"]) == "no_model"
    assert undecided_reason(["ordinary fallback: recovering (1/3 healthy)"]) == \
        "untrusted_input"
    assert undecided_reason(["spindle stopped and no cut seen yet: ordinary"]) == "other"


def _status(db, *extra):
    return subprocess.run([sys.executable, "-m", "guidelube.cli", "status", "--db", str(db),
                           *extra], capture_output=True, text=True, timeout=60)


def test_status_json_and_text_carry_the_same_shadow_figures(db):
    js = _status(db, "--json")
    assert js.returncode == 0, js.stderr
    sh = json.loads(js.stdout)["shadow"]
    for key in ("cycles", "pumped_ml", "smart_ml", "saving_pct", "undecided", "periods",
                "levels", "undecided_reasons"):
        assert key in sh
    assert set(sh["periods"]) == {"today", "this_week", "last_7_days", "total"}
    text = _status(db)
    assert text.returncode == 0, text.stderr
    line = (f"shadow: {sh['cycles']} cycles, pumped {sh['pumped_ml']:.1f} ml, smart would "
            f"have pumped {sh['smart_ml']:.1f} ml ({sh['saving_pct']:.1f} % less)")
    assert line in text.stdout.splitlines()
    assert "undecided (smart would have used the timer): 3 cycles (untrusted input 1, " \
        "extrapolated 1, no model 1)" in text.stdout
    # the last cycles: what ran beside what smart would have chosen
    assert "smart undecided (no model)" in text.stdout


def test_shadow_report_writes_markdown_and_an_svg_chart(db, tmp_path):
    out = tmp_path / "report" / "trial.md"
    out.parent.mkdir()
    r = _status(db, "--shadow-report", str(out))
    assert r.returncode == 0, r.stderr
    md = out.read_text()
    sh = json.loads(_status(db, "--json").stdout)["shadow"]
    assert f"| total | {sh['cycles']} | {sh['pumped_ml']:.1f} | {sh['smart_ml']:.1f} |" in md
    assert "| 1000 | 0.5 | 0.1 | 5 |" in md  # the job at 1000 rpm: level 1 x3, level 3 x2
    assert "| untrusted input | 1 |" in md and "| no model | 1 |" in md
    assert "![cumulative oil" in md and "(trial.svg)" in md
    svg = ET.parse(out.with_suffix(".svg")).getroot()  # well-formed XML
    assert svg.tag.endswith("svg")
    assert len(svg.findall(".//{http://www.w3.org/2000/svg}polyline")) == 2


def test_shadow_report_to_an_unwritable_place_is_one_line_rc_1(db, tmp_path):
    r = _status(db, "--shadow-report", str(tmp_path / "no" / "such" / "dir" / "r.md"))
    assert r.returncode != 0
    assert "cannot write the shadow report" in r.stderr and "Traceback" not in r.stderr


def test_history_page_shows_the_shadow_rows_summary_and_chart(db):
    reader = HistoryReader(db)
    sh = reader.shadow(NOW)
    body = pages.history_body([], reader.cycles(20), "", {"remaining_ml": 1.0,
                              "capacity_ml": 2.0}, sh, pages.shadow_chart_svg(
                                  reader.shadow_curve()))
    reader.close()
    assert pages.e(pages.shadow_summary(sh)) in body
    assert f"{sh['smart_ml']:.1f} ml" in body and f"{sh['pumped_ml']:.1f} ml" in body
    assert 'id="shadow-total"' in body and 'id="shadow-chart"' in body
    assert "smart: level 1, 10.0 s" in body  # the would-be decision under the PRI


def test_now_says_what_smart_would_have_chosen_in_shadow_mode():
    snap = {"mode": "shadow", "effective_mode": "shadow", "phase": "pausing",
            "decision": TIMER, "shadow": _smart(2, 14.0)}
    html = pages.now_fragment(snap, [])
    assert "shadow: smart would have chosen level 2, PRI 14.0 s" in html
    assert "the timer pumps PRI 30.0 s" in html
    assert "shadow:" not in pages.now_fragment(snap | {"mode": "smart"}, [])


# -- status never crashes ---------------------------------------------------------------
finite_or_inf = st.floats(min_value=0.0, allow_nan=False)
some_time = st.one_of(st.none(), st.floats(min_value=-1e10, max_value=1e11,
                                           allow_nan=False))


@settings(max_examples=60, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(capacity=st.floats(allow_nan=False), used=finite_or_inf, refilled=some_time,
       days=st.lists(st.tuples(st.integers(-400, 3), st.floats(min_value=0.0,
                     max_value=1e9, allow_nan=False)), max_size=6))
def test_status_never_crashes_on_any_reservoir_and_day_counters(tmp_path_factory, capacity,
                                                               used, refilled, days):
    """Every reservoir the table can hold (capacity 0, negative, inf; used past capacity;
    no day of use yet, so refill_days 0.0 with daily_use_ml None) and any day counters:
    status prints, rc 0, and the text says what the JSON says."""
    from guidelube.commands.run import refill_line, status_lines

    path = tmp_path_factory.mktemp("st") / "state.db"
    StateStore(path).close()
    conn = sqlite3.connect(path)
    conn.execute("UPDATE reservoir SET capacity_ml = ?, used_ml = ?, refilled_at = ?",
                 (capacity, used, refilled))
    for offset, oil in days:
        day = (datetime.now() + timedelta(days=offset)).strftime("%Y-%m-%d")
        conn.execute("INSERT OR REPLACE INTO counters VALUES ('day', ?, ?, 0, 1)", (day, oil))
    conn.commit()
    conn.close()
    import contextlib
    import io

    from guidelube.cli import main

    for extra in ([], ["--json"]):
        buf = io.StringIO()
        with contextlib.redirect_stdout(buf):
            assert main(["status", "--db", str(path), *extra]) == 0
        if extra:
            doc = json.loads(buf.getvalue())  # valid JSON: no NaN, no Infinity
        else:
            text = buf.getvalue()
    assert refill_line(doc["refill"]) in text.splitlines()
    assert status_lines(doc) == text.splitlines()
    refill = doc["refill"]
    if refill["refill_days"] is not None and math.isfinite(refill["refill_days"]) and \
            refill["refill_days"] > 0:
        assert f"{refill['refill_days']:.1f} days" in text


def test_status_text_at_the_low_level_before_a_day_of_use_is_recorded(tmp_path):
    """The state of issue 29 item 5: refill_days 0.0, daily_use_ml None (was a TypeError)."""
    path = tmp_path / "state.db"
    StateStore(path, reservoir_ml=1000.0).close()
    conn = sqlite3.connect(path)
    conn.execute("UPDATE reservoir SET used_ml = 950")
    conn.commit()
    conn.close()
    r = _status(path)
    assert r.returncode == 0, r.stderr
    assert "refill: now: the estimate is at or below the low level (100 ml)" in r.stdout
    doc = json.loads(_status(path, "--json").stdout)
    assert doc["refill"]["refill_days"] == 0.0 and doc["refill"]["daily_use_ml"] is None


def test_history_reads_the_ledger_again_only_when_a_cycle_was_recorded(db):
    """The page's ledger is cached between cycles (a long shadow trial costs its read once
    per cycle, not per request), and a new cycle shows at the next request."""
    reader = HistoryReader(db)
    first = reader.shadow(NOW)
    assert reader.shadow(NOW) is first  # nothing recorded since: the same reading
    store = StateStore(db, machine="lathe-1")
    _cycle(store, 200, NOW - 30, _smart(4, 22.0), [])
    store.close()
    after = reader.shadow(NOW)
    reader.close()
    assert after["cycles"] == first["cycles"] + 1
    assert after["levels"]["4"]["cycles"] == 1
