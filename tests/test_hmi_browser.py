"""The local web page as an operator uses it: Debian's chromium (headless, through
chromium-driver) against `guidelube run` with [hmi] and `guidelube sim`, both as processes.

Set GUIDELUBE_HMI_SCREENSHOTS=DIR to keep a PNG of each page (docs/hmi-*.png come from
this)."""

from __future__ import annotations

import http.server
import json
import os
import threading
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip("selenium")
pytest.importorskip("guidelube_tools.sim.server")
if not (os.access("/usr/bin/chromium", os.X_OK) and os.access("/usr/bin/chromedriver", os.X_OK)):
    pytest.skip("chromium and chromium-driver are not installed (scripts/test installs them)",
                allow_module_level=True)

from hmi_support import Rig, browser, close_browser, login, wait_until  # noqa: E402
from selenium.webdriver.common.by import By  # noqa: E402

HOSTILE_JOB = '<img src=x onerror="window.pwned=1">"&\'</dd><script>window.pwned=2</script>'


@pytest.fixture(scope="module")
def rig(tmp_path_factory: Any) -> Any:
    # a one-minute pause: several cycles in the History (and its screenshot) while testing
    r = Rig(tmp_path_factory.mktemp("hmi"), speed=5.0, poll_period_s=1.0,
            control={"pause_s": 60.0, "ordinary_off_s": 60.0})
    r.start()
    yield r
    r.stop()


@pytest.fixture(scope="module")
def driver() -> Any:
    d = browser()
    yield d
    close_browser(d)


def _shot(driver: Any, name: str, width: int = 1280) -> None:
    folder = os.environ.get("GUIDELUBE_HMI_SCREENSHOTS")
    if folder:
        Path(folder).mkdir(parents=True, exist_ok=True)
        driver.set_window_size(width, 900)
        height = driver.execute_script("return document.documentElement.scrollHeight")
        driver.set_window_size(width, max(900, min(int(height) + 140, 3000)))
        driver.save_screenshot(str(Path(folder) / f"hmi-{name}.png"))
        driver.set_window_size(1280, 900)


def _fetch(driver: Any, path: str, body: dict[str, Any], token: str | None) -> dict[str, Any]:
    """A POST from the page's own origin, as the page's script would send it."""
    script = """
        const [path, body, token, done] = arguments;
        const headers = {"Content-Type": "application/json"};
        if (token) { headers["X-CSRF-Token"] = token; }
        fetch(path, {method: "POST", credentials: "same-origin", headers: headers,
                     body: JSON.stringify(body)})
          .then(r => r.text().then(t => done({status: r.status, body: t})))
          .catch(e => done({status: -1, body: String(e)}));
    """
    return driver.execute_async_script(script, path, body, token)


def _text(driver: Any, css: str) -> str | None:
    """textContent of the first match, read in one step (the live refresh swaps elements)."""
    return driver.execute_script(
        "const el = document.querySelector(arguments[0]); return el ? el.textContent : null",
        css)


def _attr(driver: Any, css: str, name: str) -> str | None:
    return driver.execute_script(
        "const el = document.querySelector(arguments[0]);"
        "return el ? el.getAttribute(arguments[1]) : null", css, name)


def _rows(driver: Any, table: str) -> dict[str, list[str]]:
    """The rows of a table by their first cell, read in one step."""
    rows = driver.execute_script(
        "return Array.from(document.querySelectorAll(arguments[0] + ' tr')).slice(1)"
        ".map(r => Array.from(r.cells).map(c => c.textContent))", table)
    return {r[0]: r for r in rows}


def _signal_rows(driver: Any) -> dict[str, list[str]]:
    return _rows(driver, "#signals")


def test_now_page_shows_the_live_values_of_the_running_controller(rig: Rig, driver: Any):
    driver.get(rig.base + "/")
    state = rig.state()
    assert (_text(driver, "#mode") or "").startswith("mode smart")
    rows = _signal_rows(driver)
    assert set(state["signals"]) == set(rows)
    # signal, role, value, unit, quality, detail
    wait_until(lambda: _signal_rows(driver).get("z_current", [""] * 6)[4] == "good", 20,
               "z_current good on the page")
    assert _signal_rows(driver)["z_current"][3] == "A"
    assert "z_current" in _signal_rows(driver)["z_current"][1]
    # the page refreshes itself: the poll counter it shows follows the controller's own
    first = _attr(driver, "#now-poll", "data-ticks")
    wait_until(lambda: _attr(driver, "#now-poll", "data-ticks") != first, 15, "a live refresh")
    shown = int(_attr(driver, "#now-poll", "data-ticks") or 0)
    assert abs(shown - rig.state()["ticks"]) <= 10
    # the simulator's first job is the source's level 1: 1000 rpm, 0.5 mm, 0.1 mm/rev
    wait_until(lambda: _text(driver, "#speed") == "1000 rpm", 20, "the PLC's speed")
    assert _text(driver, "#doc") == "0.50 mm"
    assert _text(driver, "#source") == "from the PLC signals"
    assert _text(driver, "#pump") in ("pump ON", "pump OFF")
    # the decision, as the controller made it
    wait_until(lambda: rig.state()["decision"] is not None, 30, "a first decision")
    d = rig.state()["decision"]
    wait_until(lambda: _text(driver, "#pri") == f"{d['pri_s']:.1f} s", 15, "the PRI shown")
    _shot(driver, "now")
    _shot(driver, "now-tablet", width=800)  # a tablet held upright


def test_a_command_without_login_is_refused_and_changes_nothing(rig: Rig, driver: Any):
    driver.get(rig.base + "/")
    before = rig.state()["mode"]
    reply = _fetch(driver, "/api/cmd/mode", {"mode": "shadow"}, None)
    assert reply["status"] == 401, reply
    assert "login" in json.loads(reply["body"])["error"]
    status, _ = rig.post("/api/cmd/mode", b'{"mode": "shadow"}',
                         {"Content-Type": "application/json"})
    assert status == 401
    # the Actions page itself sends an anonymous browser to the login
    driver.get(rig.base + "/actions")
    assert "/login" in driver.current_url
    assert rig.state()["mode"] == before == "smart"


def _submit(driver: Any, form: str, values: dict[str, str]) -> str:
    """Fill a command form of the Actions page, send it, return its reply line."""
    for name, value in values.items():
        field = driver.find_element(By.CSS_SELECTOR, f"#{form} [name={name}]")
        field.clear()
        field.send_keys(value)
    driver.find_element(By.CSS_SELECTOR, f"#{form} button[type=submit]").click()
    wait_until(lambda: (_text(driver, f"#{form} output") or "sending").strip() not in
               ("", "sending ..."), 15, f"the reply to {form}")
    return _text(driver, f"#{form} output") or ""


def test_job_lube_now_and_reservoir_from_the_actions_page(rig: Rig, driver: Any):
    login(driver, rig.base)
    reply = _submit(driver, "form-job", {"speed_rpm": "9000", "doc_mm": "1",
                                         "feed_mm_rev": "0.25", "job_id": "far out"})
    assert reply.startswith("done - warning:") and "far outside the trained range" in reply
    # past max_on_s: the form will not send it, and the controller refuses it if sent
    field = driver.find_element(By.CSS_SELECTOR, "#form-lube-now [name=seconds]")
    field.send_keys("9999")
    assert driver.execute_script("return arguments[0].validity.rangeOverflow", field)
    field.clear()
    token = driver.find_element(By.CSS_SELECTOR, "#form-lube-now input[name=csrf]"
                                ).get_attribute("value")
    max_on_s = rig.state()["max_on_s"]
    reply = _fetch(driver, "/api/cmd/lube-now", {"seconds": max_on_s + 1}, token)
    assert reply["status"] == 409 and "max_on_s" in reply["body"], reply
    before = rig.state()["cycle_no"]
    wait_until(lambda: rig.state()["phase"] != "pumping", 30, "no pump cycle running")
    # right after a phase the relay guard rests the pump for min_off_s and says so; the
    # operator sends it again once it may run
    replies: list[str] = []
    wait_until(lambda: replies.append(_submit(driver, "form-lube-now", {"seconds": "3"}))
               or replies[-1] == "done" or "relay guard" not in replies[-1], 20,
               "a lube-now the relay guard lets through")
    assert replies[-1] == "done", replies
    wait_until(lambda: rig.state()["cycle_no"] > before, 15, "the manual cycle")
    assert _submit(driver, "form-reservoir-refilled", {"capacity_ml": "5000"}) == "done"
    driver.get(rig.base + "/history")
    assert "of 5000 ml" in (_text(driver, "main") or "")
    assert "lube-now command" in (_text(driver, "#cycles") or "")


def test_login_mode_change_and_alarm_acknowledgement_work(rig: Rig, driver: Any):
    driver.get(rig.base + "/login?next=/actions")
    _shot(driver, "login")
    driver.find_element(By.ID, "password").send_keys("not the password")
    driver.find_element(By.CSS_SELECTOR, "#login-form button[type=submit]").click()
    # the login page answers the POST with a new page: wait for it, not for the click
    wait_until(lambda: "Wrong password" in (_text(driver, "#login-error") or ""), 15,
               "the wrong-password line")
    login(driver, rig.base)
    cookie = driver.get_cookie("guidelube_session")
    assert cookie["httpOnly"] is True and cookie["sameSite"] == "Strict"
    # mode
    driver.find_element(By.CSS_SELECTOR, "#mode-select option[value=ordinary]").click()
    driver.find_element(By.CSS_SELECTOR, "#form-mode button[type=submit]").click()
    wait_until(lambda: driver.find_element(By.CSS_SELECTOR, "#form-mode output").text
               .startswith("done"), 15, "the mode reply")
    assert rig.state()["mode"] == "ordinary"
    # an alarm from the simulated machine: the reservoir's low-level switch
    assert rig.sim_command("fault low-level").startswith("ok")
    wait_until(lambda: any(a["code"] == "low_level" for a in rig.state()["alarms"]), 30,
               "the low_level alarm")
    driver.get(rig.base + "/actions")
    _shot(driver, "actions")
    button = driver.find_element(By.CSS_SELECTOR, "#form-alarm-ack button[value=low_level]")
    button.click()
    wait_until(lambda: [a for a in rig.state()["alarms"]
                        if a["code"] == "low_level" and a["acked_at"]], 15, "the ack")
    assert rig.sim_command("clear all").startswith("ok")
    # the Now page shows it acknowledged
    driver.get(rig.base + "/")
    alarms = _text(driver, "#alarms") or ""
    assert "low_level" in alarms and "acknowledged" in alarms


def test_a_forged_cross_site_post_is_refused_and_changes_nothing(rig: Rig, driver: Any):
    # the operator is logged in (previous test); a page of another origin on the same host
    # (same site for SameSite: only the port differs) posts a command form
    login(driver, rig.base)
    target = rig.base + "/api/cmd/mode"
    page = (f'<html><body><form id=f method=post action="{target}" enctype="text/plain">'
            '<input name=\'{"mode": "shadow", "x": "\' value=\'"}\'></form>'
            "<script>document.getElementById('f').submit()</script></body></html>").encode()

    class Evil(http.server.BaseHTTPRequestHandler):
        # chromium may open a speculative connection it never uses: a read timeout ends
        # its handler thread, and server_close() below waits for the threads to end
        timeout = 1.0

        def do_GET(self) -> None:
            self.send_response(200)
            self.send_header("Content-Type", "text/html")
            self.send_header("Content-Length", str(len(page)))
            self.end_headers()
            self.wfile.write(page)

        def log_message(self, *a: Any) -> None:
            pass

    evil = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Evil)
    evil.daemon_threads = False  # joined by server_close (block_on_close)
    threading.Thread(target=evil.serve_forever, daemon=True).start()
    try:
        before = rig.state()["mode"]
        driver.get(f"http://127.0.0.1:{evil.server_address[1]}/")
        wait_until(lambda: driver.current_url.startswith(target), 10, "the forged POST")
        assert "cross-site request refused" in driver.page_source
    finally:
        evil.shutdown()
        evil.server_close()
    # the page's own origin, logged in, without the CSRF token: refused too
    driver.get(rig.base + "/")
    reply = _fetch(driver, "/api/cmd/mode", {"mode": "shadow"}, None)
    assert reply["status"] == 403 and "CSRF" in reply["body"]
    reply = _fetch(driver, "/api/cmd/mode", {"mode": "shadow"}, "a-guessed-token")
    assert reply["status"] == 403
    assert rig.state()["mode"] == before != "shadow"


def test_a_hostile_job_name_is_shown_escaped(rig: Rig, driver: Any):
    login(driver, rig.base)
    token = driver.find_element(By.CSS_SELECTOR, "#form-job input[name=csrf]").get_attribute(
        "value")
    reply = _fetch(driver, "/api/cmd/job", {"speed_rpm": 500, "doc_mm": 1.0,
                                            "feed_mm_rev": 0.25, "job_id": HOSTILE_JOB,
                                            "material": "<b>C45</b>"}, token)
    assert reply["status"] == 200, reply
    wait_until(lambda: (rig.state().get("job") or {}).get("job_id") == HOSTILE_JOB, 10,
               "the job in the snapshot")
    driver.get(rig.base + "/")
    wait_until(lambda: _text(driver, "#job-name") == HOSTILE_JOB, 10, "the job on the page")
    assert driver.execute_script("return window.pwned === undefined")
    assert not driver.find_elements(By.CSS_SELECTOR, "main img, main b")
    # and after a live refresh (the fragment is rendered by the same escaping code)
    first = _attr(driver, "#now-poll", "data-ticks")
    wait_until(lambda: _attr(driver, "#now-poll", "data-ticks") != first, 15, "a live refresh")
    assert _text(driver, "#job-name") == HOSTILE_JOB
    assert driver.execute_script("return window.pwned === undefined")
    assert not driver.find_elements(By.CSS_SELECTOR, "main img, main b")
    _shot(driver, "now-job")


def test_history_and_commissioning_pages_render_the_record_and_the_io(rig: Rig, driver: Any):
    wait_until(lambda: rig.state()["cycle_no"] >= 1, 30, "a first cycle")
    driver.get(rig.base + "/history")
    assert driver.find_elements(By.CSS_SELECTOR, "svg#chart polyline.current")
    assert driver.find_elements(By.CSS_SELECTOR, "svg#chart polyline.oil")
    oil = driver.find_element(By.ID, "oil").text
    assert "today" in oil and "maker's timer" in oil
    assert len(driver.find_elements(By.CSS_SELECTOR, "#cycles tr")) >= 2
    _shot(driver, "history")
    login(driver, rig.base, next_path="/commissioning")
    # signal, role, raw, scaled, unit, quality, age, detail
    rows = wait_until(lambda: _rows(driver, "#io"), 10, "the I/O table")
    assert {"z_current", "pump_relay"} <= set(rows)
    assert rows["pump_relay"][2] in ("0", "1") and rows["pump_relay"][3] in ("ON", "OFF")
    assert rows["z_current"][2] != "-" and rows["z_current"][5] == "good"
    assert driver.find_element(By.ID, "pump-test")
    _shot(driver, "commissioning")
