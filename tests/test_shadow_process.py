"""Issue 24's proof, as a plant would see it: `guidelube sim` and `guidelube run --mode
shadow` as processes on one scaled clock for 40 minutes of machine time; then
`guidelube status --json` equals the sums over the recorded cycles, the text status prints
the shadow line, and the web page's History shows the same figures in a real browser
(Debian's headless chromium; without it, the same page fetched over HTTP)."""

from __future__ import annotations

import html
import json
import os
import re
import sqlite3
import subprocess
import sys
from typing import Any

import pytest

pytest.importorskip("guidelube_tools.sim.server")
from hmi_support import Rig, browser, close_browser, wait_until  # noqa: E402

MACHINE_S = 40 * 60.0
HAVE_CHROMIUM = (os.access("/usr/bin/chromium", os.X_OK)
                 and os.access("/usr/bin/chromedriver", os.X_OK))


def _status(db: Any, *extra: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "guidelube.cli", "status", "--db", str(db),
                           *extra], capture_output=True, text=True, timeout=120)


def _shadow(db: Any) -> dict[str, Any]:
    r = _status(db, "--json")
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)["shadow"]


def _record_sums(db: Any, first_n: int | None = None) -> tuple[int, float, float]:
    """(cycles, pumped, would-have) over the ended shadow cycles with a recorded decision
    (the first `first_n` of them, in order), straight from the records."""
    conn = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    n, pumped, smart = 0, 0.0, 0.0
    for oil, shadow in conn.execute("SELECT oil_ml, shadow FROM cycles WHERE run_mode ="
                                    " 'shadow' AND status != 'pumping' AND shadow IS NOT NULL"
                                    " ORDER BY cycle_no"):
        if first_n is not None and n == first_n:
            break
        n += 1
        pumped += oil
        smart += json.loads(shadow)["oil_ml"]
    conn.close()
    return n, pumped, smart


def _page_figures(rig: Rig, driver: Any) -> tuple[str, dict[str, list[str]]]:
    """The History page's shadow line and oil-table rows, as a browser renders them."""
    if driver is not None:
        driver.get(rig.base + "/history")
        summary = driver.execute_script(
            "const el = document.querySelector('#shadow-summary');"
            "return el ? el.textContent : null")
        rows = driver.execute_script(
            "return Array.from(document.querySelectorAll('#oil tr')).slice(1)"
            ".map(r => Array.from(r.cells).map(c => c.textContent))")
        return summary or "", {r[0]: r for r in rows}
    status, body = rig.get("/history")
    assert status == 200
    text = body.decode()
    m = re.search(r"<p id=shadow-summary>(.*?)</p>", text)
    rows = {}
    for tr in re.findall(r"<tr[^>]*>(.*?)</tr>", text):
        cells = [html.unescape(re.sub(r"<[^>]+>", "", c))
                 for c in re.findall(r"<td[^>]*>(.*?)</td>", tr)]
        if cells:
            rows[cells[0]] = cells
    return html.unescape(m.group(1)) if m else "", rows


LINE = re.compile(r"shadow: (\d+) cycles, pumped ([\d.]+) ml, smart would have pumped "
                  r"([\d.]+) ml \(([\d.]+) % less\)")


@pytest.mark.timeout(900)
def test_forty_minute_shadow_run_status_and_history_page_agree_with_the_records(tmp_path):
    rig = Rig(tmp_path, speed=60.0, poll_period_s=1.0, controller={"mode": "shadow"},
              control={"pause_s": 60.0, "ordinary_off_s": 60.0})
    driver = browser() if HAVE_CHROMIUM else None
    try:
        rig.start()
        db = tmp_path / "state.db"
        t0 = rig.state()["time"]
        wait_until(lambda: rig.state()["time"] >= t0 + MACHINE_S, 900,
                   "40 minutes of machine time")
        # the page while the controller runs: its figures are those of the first N decided
        # shadow cycles on record (records only grow), N the count it shows
        summary, rows = _page_figures(rig, driver)
        m = LINE.fullmatch(summary)
        assert m, summary
        n, pumped, smart = _record_sums(db, int(m.group(1)))
        assert n == int(m.group(1)) >= 15
        assert float(m.group(2)) == pytest.approx(pumped, abs=0.11)
        assert float(m.group(3)) == pytest.approx(smart, abs=0.11)
        assert float(m.group(4)) == pytest.approx(
            100 * (1 - float(m.group(3)) / float(m.group(2))), abs=0.051)
        total = rows["shadow, smart would have: total"]
        assert total[1:] == [m.group(1), f"{m.group(3)} ml", f"{m.group(2)} ml",
                             f"{m.group(4)} %"]
    finally:
        rig.stop()
        if driver is not None:
            close_browser(driver)
    assert "Traceback" not in rig.log()
    sh = _shadow(db)
    n, pumped, smart = _record_sums(db)
    assert n == sh["cycles"] >= 15  # a cycle every 90 s of machine time, minus the first
    assert sh["pumped_ml"] == pytest.approx(pumped, abs=0.5)
    assert sh["smart_ml"] == pytest.approx(smart, abs=0.5)
    assert sh["saving_pct"] == pytest.approx(100 * (1 - sh["smart_ml"] / sh["pumped_ml"]))
    assert 0 < sh["saving_pct"] < 100  # smart would have pumped less, not nothing
    assert sh["periods"]["total"]["cycles"] == sh["cycles"]
    text = _status(db)
    assert text.returncode == 0, text.stderr
    assert (f"shadow: {sh['cycles']} cycles, pumped {sh['pumped_ml']:.1f} ml, smart would "
            f"have pumped {sh['smart_ml']:.1f} ml ({sh['saving_pct']:.1f} % less)"
            ) in text.stdout.splitlines()
    assert "smart would have: level " in text.stdout
