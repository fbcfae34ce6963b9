"""Test helpers of the web page: the simulator and `guidelube run` as processes with an
[hmi] section, and a headless Debian chromium driven through chromium-driver.

The browser is /usr/bin/chromium with /usr/bin/chromedriver (scripts/test installs both from
the system packages); Selenium Manager is never asked for a driver or a browser.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from controller_support import sim_controller_data, toml_dumps
from mqtt_helpers import free_port
from test_controller_kill import _ready

CHROMIUM = "/usr/bin/chromium"
CHROMEDRIVER = "/usr/bin/chromedriver"
PASSWORD = "lube-operator-7"
CHROMIUM_ARGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                 "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync",
                 "--window-size=1280,900")


def wait_until(predicate: Any, timeout_s: float = 20.0, what: str = "condition") -> Any:
    """Poll (real time: these are processes) until predicate() is truthy; return it."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.05)


class Rig:
    """`guidelube sim` + `guidelube run` (with [hmi]) as processes on one scaled clock."""

    def __init__(self, tmp: Path, *, speed: float = 10.0, poll_period_s: float = 0.5,
                 hmi: dict[str, Any] | None = None, **sections: dict[str, Any]) -> None:
        self.tmp = tmp
        self.speed = speed
        self.poll_period_s = poll_period_s
        self.hmi_port = free_port()
        (tmp / "operator.pw").write_text(PASSWORD + "\n")
        self.hmi = {"listen": f"127.0.0.1:{self.hmi_port}",
                    "password_file": str(tmp / "operator.pw"), **(hmi or {})}
        self.sections = sections
        self.sim: subprocess.Popen[str] | None = None
        self.run: subprocess.Popen[bytes] | None = None
        self.base = f"http://127.0.0.1:{self.hmi_port}"

    def start(self, *, wait_for_page: bool = True) -> Rig:
        """Both processes up (and the page answering); on any failure both are stopped
        before the error goes on, so a failed start leaves no process behind."""
        try:
            return self._start(wait_for_page)
        except BaseException:
            self.stop()
            raise

    def _start(self, wait_for_page: bool) -> Rig:
        origin = time.time()
        clock = ["--speed", str(self.speed), "--clock-origin", repr(origin)]
        self.sim = subprocess.Popen(
            [sys.executable, "-m", "guidelube.cli", "sim", "--port", "0", *clock],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, bufsize=1)
        assert self.sim.stdout is not None
        ready = self.sim.stdout.readline()
        assert ready.startswith("serving Modbus TCP on"), ready
        self.sim.stdout.readline()  # the devices line
        port = int(ready.strip().rsplit(":", 1)[1])
        controller = {"poll_period_s": self.poll_period_s,
                      **self.sections.pop("controller", {})}
        data = sim_controller_data(self.tmp, port, hmi=self.hmi, controller=controller,
                                   **self.sections)
        self.config = self.tmp / "controller.toml"
        self.config.write_text(toml_dumps(data))
        notify = str(self.tmp / "notify.sock")
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        sock.bind(notify)
        sock.settimeout(0.05)
        self.log_path = self.tmp / "controller.log"
        self.run = subprocess.Popen(
            [sys.executable, "-m", "guidelube.cli", "run", "--config", str(self.config),
             *clock], stderr=self.log_path.open("w"),
            env=dict(os.environ, NOTIFY_SOCKET=notify))
        try:
            _ready(sock, self.run)
        finally:
            sock.close()
        if wait_for_page:
            wait_until(lambda: self.get("/api/state")[0] == 200, what="the first snapshot")
        return self

    def stop(self) -> None:
        if self.run is not None and self.run.poll() is None:
            self.run.send_signal(signal.SIGTERM)
            try:
                self.run.wait(15)
            except subprocess.TimeoutExpired:
                self.run.kill()
                self.run.wait(5)
        if self.sim is not None and self.sim.poll() is None:
            self.sim.terminate()
            self.sim.wait(10)

    def log(self) -> str:
        return self.log_path.read_text() if self.log_path.exists() else ""

    def sim_command(self, line: str) -> str:
        assert self.sim is not None and self.sim.stdin and self.sim.stdout
        self.sim.stdin.write(line + "\n")
        self.sim.stdin.flush()
        return self.sim.stdout.readline().strip()

    # -- plain HTTP (urllib: no browser, no cookies unless given) --------------------------
    def get(self, path: str) -> tuple[int, bytes]:
        try:
            with urllib.request.urlopen(self.base + path, timeout=10) as r:
                return r.status, r.read()
        except urllib.error.HTTPError as exc:
            return exc.code, exc.read()
        except urllib.error.URLError:  # not listening yet
            return 0, b""

    def state(self) -> dict[str, Any]:
        status, body = self.get("/api/state")
        assert status == 200, body
        return json.loads(body)

    def post(self, path: str, body: bytes, headers: dict[str, str]) -> tuple[int, bytes]:
        req = urllib.request.Request(self.base + path, data=body, headers=headers,
                                     method="POST")
        try:
            with urllib.request.urlopen(req, timeout=10) as r:
                return r.status, r.read()
        except urllib.error.HTTPError as exc:
            return exc.code, exc.read()


def browser() -> Any:
    """A headless chromium with a fresh profile (its folder goes with the driver)."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for a in CHROMIUM_ARGS:
        options.add_argument(a)
    profile = tempfile.mkdtemp(prefix="guidelube-chromium-")
    options.add_argument(f"--user-data-dir={profile}")
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=options)
    driver.set_page_load_timeout(20)
    driver.profile_dir = profile
    return driver


def close_browser(driver: Any) -> None:
    import shutil

    try:
        driver.quit()
    finally:
        shutil.rmtree(driver.profile_dir, ignore_errors=True)


def login(driver: Any, base: str, password: str = PASSWORD, next_path: str = "/actions") -> None:
    from selenium.webdriver.common.by import By

    driver.get(f"{base}/login?next={next_path}")
    driver.find_element(By.ID, "password").send_keys(password)
    driver.find_element(By.CSS_SELECTOR, "#login-form button[type=submit]").click()
    # the login page's own URL ends with ?next=/actions: wait for the path itself, loaded
    wait_until(lambda: urlsplit(driver.current_url).path == next_path
               and driver.execute_script("return document.readyState") == "complete",
               10, "the page after login")
