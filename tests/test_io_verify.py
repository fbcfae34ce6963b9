"""`guidelube io verify` against the simulator, both as processes, with scripted confirmations
(--yes, or answers piped to stdin): it passes on the packaged profiles, and with a wrong site
profile (the old WAGO arming sequence, a register block one address off) it fails, exits
non-zero and names the block. The simulator runs in real time here (the check is about real
seconds: pulses of at most 1 s, a watchdog test time of 1 s), so each run takes a few seconds.
"""

from __future__ import annotations

import json
import re
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest
from guidelube.io.profiles import profile_dir
from test_sim_cli import GUIDELUBE, SimProcess

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def sim() -> Iterator[int]:
    p = SimProcess("--port", "0")
    try:
        m = re.fullmatch(r"serving Modbus TCP on 127\.0\.0\.1:(\d+)", p.line())
        assert m is not None
        p.line()  # devices
        yield int(m.group(1))
    finally:
        assert p.stop() == 0


def box(tmp_path: Path, port: int, profile_dir_line: str = "") -> Path:
    text = (REPO / "deploy" / "examples" / "sim.toml").read_text()
    text, n = re.subn(r"(?m)^port = 5020$", f"port = {port}", text)
    assert n == 1
    if profile_dir_line:
        text, n = re.subn(
            r"(?m)^\[io\.buses\.sim\]$", f"[io]\n{profile_dir_line}\n\n[io.buses.sim]", text
        )
        assert n == 1
    cfg = tmp_path / "box.toml"
    cfg.write_text(text)
    return cfg


def verify(cfg: Path, *args: str, stdin: str = "") -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [str(GUIDELUBE), "io", "verify", "--config", str(cfg), "--watchdog-timeout", "1",
         "--pulse", "0.2", *args],
        input=stdin, capture_output=True, text=True, timeout=60,
    )


def test_verify_passes_on_the_simulator_when_the_engineer_confirms_and_writes_both_reports(
    sim: int, tmp_path: Path
) -> None:
    reports = tmp_path / "reports"
    reports.mkdir()
    r = verify(box(tmp_path, sim), "--with-pump", "--report", str(reports), stdin="y\n" * 8)
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.splitlines()[-1] == (
        "PASS: 26 passed, 0 unconfirmed, 0 failed, 0 declined, 0 not checked")
    (md,) = reports.glob("io-verify-*.md")
    (js,) = reports.glob("io-verify-*.json")
    report = json.loads(js.read_text())
    assert report["passed"] is True and report["format"] == "guidelube.io-verify"
    steps = {(s["kind"], s["name"]): s for s in report["steps"]}
    temp = steps[("signal", "temp_ta")]
    assert temp["block"] == "adam-6018 group tc" and temp["quality"] == "good"
    assert temp["where"] == "holding_register 0, status coil 120"
    assert temp["raw"] == [round(temp["value"] * 65535 / 1370)]
    assert steps[("output", "pump_relay")]["status"] == "pass"
    wd = steps[("watchdog", "pump")]
    assert wd["status"] == "pass" and wd["state_after"] == "expired"
    assert wd["output"] == "alarm_output" and wd["output_after"]["value"] is False
    text = md.read_text()
    assert "result: **PASS**" in text and "| pump | pass | wago-750-352-lube watchdog |" in text


def test_yes_reports_switching_seen_addressing_not_confirmed_as_its_own_state_not_a_pass(
    sim: int, tmp_path: Path
) -> None:
    r = verify(box(tmp_path, sim), "--yes", "--with-pump", "--json")
    assert r.returncode == 3, r.stdout + r.stderr
    report = json.loads(r.stdout)
    assert report["passed"] is False
    assert report["counts"]["unconfirmed"] == 2 and report["counts"]["fail"] == 0
    steps = {(s["kind"], s["name"]): s for s in report["steps"]}
    for out in ("pump_relay", "alarm_output"):
        assert steps[("output", out)]["status"] == "unconfirmed"
        assert "switching seen, addressing not confirmed" in steps[("output", out)]["detail"]
    text = verify(box(tmp_path, sim), "--yes").stdout
    assert "UNCONFIRMED: 24 passed, 1 unconfirmed, 0 failed, 0 declined, 1 not checked" in text


def test_piped_answers_are_the_confirmations_and_a_no_is_not_a_pass(
    sim: int, tmp_path: Path
) -> None:
    # alarm_output: pulse? yes; seen? no. Watchdog drop test: yes. The pump is not asked.
    r = verify(box(tmp_path, sim), stdin="y\nn\ny\n")
    assert r.returncode == 1, r.stdout + r.stderr
    assert "Pulse alarm_output ON for 0.2 s? [y/N]" in r.stdout
    assert "Pulse pump_relay" not in r.stdout
    assert r.stdout.splitlines()[-2] == (
        "FAIL: 24 passed, 0 unconfirmed, 1 failed, 0 declined, 1 not checked")
    assert ("failed block wago-750-352-lube group relay (alarm_output): the engineer did not "
            "see it switch (no)") in r.stdout


def test_no_answer_switches_nothing(sim: int, tmp_path: Path) -> None:
    r = verify(box(tmp_path, sim), "--json")  # stdin empty: every question is a no
    assert r.returncode == 1
    report = json.loads(r.stdout)
    statuses = {(s["kind"], s["name"]): s["status"] for s in report["steps"]}
    assert statuses[("output", "alarm_output")] == "declined"
    assert statuses[("output", "pump_relay")] == "not_checked"
    assert statuses[("watchdog", "pump")] == "declined"


def site_profile(tmp_path: Path, pid: str, edit: object) -> str:
    site = tmp_path / "profiles"
    site.mkdir(exist_ok=True)
    data = json.loads((profile_dir() / f"{pid}.json").read_text())
    edit(data)  # type: ignore[operator]
    (site / f"{pid}.json").write_text(json.dumps(data))
    return 'profile_dir = "profiles"'


def old_wago_sequence(data: dict) -> None:
    # mask before time, then WD_RESTART; the trigger register never written
    wd = data["watchdog"]
    wd["before"] = wd.pop("after")
    del wd["trigger_address"]
    wd["after"] = [{"function": "holding_register", "address": 4103, "value": 1,
                    "what": "WD_RESTART 0x1007: start", "verify": False}]


def tc_one_higher(data: dict) -> None:
    # the manual's 40001 read as register 1: every thermocouple one channel up
    data["groups"]["tc"]["address"] = 1


def test_the_old_wago_arming_sequence_fails_at_the_watchdog_block(
    sim: int, tmp_path: Path
) -> None:
    line = site_profile(tmp_path, "wago-750-352-lube", old_wago_sequence)
    r = verify(box(tmp_path, sim, line), "--yes")
    assert r.returncode == 1, r.stdout + r.stderr
    # the coupler starts only on a new trigger value: after these writes it reads 0
    assert re.search(
        r"failed block wago-750-352-lube watchdog \(pump\): arming failed: watchdog status "
        r"register 4102 reads 0, expected 1 \(running\) after writing register 4097, then "
        r"register 4096, then register 4103", r.stdout), r.stdout


def test_a_block_one_address_off_fails_at_that_block(sim: int, tmp_path: Path) -> None:
    line = site_profile(tmp_path, "adam-6018", tc_one_higher)
    r = verify(box(tmp_path, sim, line), "--yes")
    assert r.returncode == 1, r.stdout + r.stderr
    # temp_td now reads channel 4, which has no thermocouple: full scale, the over-range code
    assert re.search(r"failed block adam-6018 group tc \(temp_td\): out_of_range: over-range "
                     r"code 65535", r.stdout), r.stdout


def test_sigterm_inside_a_modbus_call_lets_it_finish_then_stops_with_outputs_off(
    sim: int, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    # SIGTERM raised at once wherever the check was, also inside a Modbus transaction or the
    # bus lock (the bus could stay held and the OFFs wait forever): now a signal that lands
    # in a call lets the call finish, then stops the check (exit 130) with every output OFF
    import os
    import signal

    from guidelube.cli import main
    from guidelube.io import adapter

    real = adapter.ModbusIO.read_all
    finished: list[bool] = []
    offs: list[str] = []
    real_write = adapter.ModbusIO.write_coil

    def read_all(self, **kw):  # type: ignore[no-untyped-def]
        os.kill(os.getpid(), signal.SIGTERM)  # delivered while this call is going on
        out = real(self, **kw)
        finished.append(True)
        return out

    def write_coil(self, name, value):  # type: ignore[no-untyped-def]
        r = real_write(self, name, value)
        if value is False:
            offs.append(name)
        return r

    monkeypatch.setattr(adapter.ModbusIO, "read_all", read_all)
    monkeypatch.setattr(adapter.ModbusIO, "write_coil", write_coil)
    before = signal.getsignal(signal.SIGTERM)
    rc = main(["io", "verify", "--config", str(box(tmp_path, sim)), "--yes", "--watchdog-timeout",
               "1", "--pulse", "0.2"])
    out = capsys.readouterr().out
    assert rc == 130 and finished == [True]
    assert "(interrupted)" in out
    assert "pump_relay" in offs  # the finally switched the outputs off
    assert signal.getsignal(signal.SIGTERM) is before


def test_a_vendor_set_watchdog_is_proven_by_silence_and_a_relay_still_on_fails_naming_the_setting(
    tmp_path: Path,
) -> None:
    # the simulator's ADAM-6060 has no host idle watchdog set (nothing emulates ADAM.NET's
    # setting): after the silence its relay still reads ON, and the check says what to set
    io_toml = tmp_path / "io.toml"
    p = SimProcess("--port", "0", "--profiles", "adam-6017,adam-6018,adam-6060",
                   "--write-config", str(io_toml))
    try:
        assert p.line().startswith("serving Modbus TCP on 127.0.0.1:")
        p.line()  # devices
        text = io_toml.read_text()
        text, n = re.subn(r"(?m)^(\[io\.devices\.adam-6060\]\n)", r"\1watchdog_timeout_s = 1.0\n",
                          text)
        assert n == 1, text
        io_toml.write_text(text)
        r = verify(io_toml, "--json", stdin="y\n" * 8)
    finally:
        assert p.stop() == 0
    assert r.returncode == 1, r.stdout + r.stderr
    steps = {(s["kind"], s["name"]): s for s in json.loads(r.stdout)["steps"]}
    wd = steps[("watchdog", "adam-6060")]
    assert wd["status"] == "fail", wd
    assert wd["output_after"]["value"] is True and wd["waited_s"] == 2.5
    assert "still reads ON" in wd["detail"] and "the module's watchdog is not set" in wd["detail"]
    assert "ADAM.NET: enable the host idle (communication WDT) timeout" in wd["detail"]
    assert "fail-safe value to OFF" in wd["detail"]
