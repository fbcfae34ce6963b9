"""`guidelube io read|watch` and `guidelube pump test` against pymodbus's server on loopback,
run through the real console script in a subprocess."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from guidelube.io.profiles import profile_dir
from io_support import ModbusTestServer, ServedDevice, free_port

GUIDELUBE = [sys.executable, "-m", "guidelube.cli"]


def write_config(tmp_path: Path, port: int, extra: str = "") -> Path:
    # timeout_s: the test server answers from a thread of this (loaded) pytest process; a
    # reply later than a short deadline made `pump test` exit 2 ("ON not confirmed") or spend
    # its one OFF retry, under load. Nothing here waits for a timeout to happen.
    cfg = tmp_path / "box.toml"
    cfg.write_text(
        textwrap.dedent(
            f"""
            [pump]
            max_on_s = 60

            [io.buses.cabinet]
            type = "tcp"
            host = "127.0.0.1"
            port = {port}
            connect_timeout_s = 0.5

            [io.devices.ai]
            bus = "cabinet"
            device_id = 1
            profile = "adam-6017"
            timeout_s = 2.0
            retries = 0

            [io.devices.tc]
            bus = "cabinet"
            device_id = 2
            profile = "adam-6018"
            timeout_s = 2.0
            retries = 0

            [io.devices.relay]
            bus = "cabinet"
            device_id = 3
            profile = "adam-6060"
            timeout_s = 2.0
            retries = 0

            [io.signals.z_current]
            device = "ai"
            group = "ai"
            channel = 0
            input_range = "+-5V"
            scale = 100.0
            unit = "A"

            [io.signals.temp_ta]
            device = "tc"
            group = "tc"
            channel = 0

            [io.signals.temp_tb]
            device = "tc"
            group = "tc"
            channel = 1

            [io.signals.pump_relay]
            device = "relay"
            group = "relay"
            channel = 0

            [io.signals.pressure_switch]
            device = "relay"
            group = "di"
            channel = 0
            """
        )
        + extra
    )
    return cfg


@pytest.fixture
def cabinet():
    devices = {
        1: ServedDevice(holding={0: 39321}),  # 1.0 V -> 100 A
        2: ServedDevice(holding={0: 1196, 1: 65535}, coils={121: True}),  # 25.0 C, burn-out
        3: ServedDevice(coils={0: True}),  # pressure switch closed (ADAM DI in coil space)
    }
    srv = ModbusTestServer(devices).start()
    yield srv
    srv.stop()


def run(*args: str, stdin: str | None = None, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run(
        [*GUIDELUBE, *args], capture_output=True, text=True, input=stdin, timeout=timeout
    )


def test_io_read_json_gives_every_signal_with_value_unit_quality(cabinet, tmp_path):
    cfg = write_config(tmp_path, cabinet.port)
    res = run("io", "read", "--config", str(cfg), "--json")
    assert res.returncode == 0, res.stderr
    data = json.loads(res.stdout)
    assert set(data) == {"z_current", "temp_ta", "temp_tb", "pump_relay", "pressure_switch"}
    assert data["z_current"]["quality"] == "good"
    assert data["z_current"]["unit"] == "A"
    assert data["z_current"]["value"] == pytest.approx((-5 + 39321 * 10 / 65535) * 100)
    assert data["temp_ta"]["value"] == pytest.approx(25.0, abs=0.01)
    assert data["temp_tb"]["quality"] == "open_circuit" and data["temp_tb"]["value"] is None
    assert data["pump_relay"] == {**data["pump_relay"], "value": False, "quality": "good"}
    assert data["pressure_switch"]["value"] is True


def test_io_read_table_and_strict_exit_code(cabinet, tmp_path):
    cfg = write_config(tmp_path, cabinet.port)
    res = run("io", "read", "--config", str(cfg))
    assert res.returncode == 0, res.stderr
    lines = res.stdout.splitlines()
    assert lines[0].split() == ["signal", "value", "unit", "quality", "detail"]
    row = next(line for line in lines if line.startswith("temp_tb"))
    assert "open_circuit" in row and "burn-out flag (coil 121 = 1)" in row
    strict = run("io", "read", "--config", str(cfg), "--strict")
    assert strict.returncode == 1  # temp_tb is not good


def test_io_read_with_nothing_listening_says_not_connected_and_exits_non_zero(tmp_path):
    cfg = write_config(tmp_path, free_port())
    res = run("io", "read", "--config", str(cfg), "--json")
    assert res.returncode == 1  # no signal good: a failed read, whatever --strict says
    assert {v["quality"] for v in json.loads(res.stdout).values()} == {"not_connected"}
    assert res.stderr.strip().splitlines()[-1] == (
        "guidelube: io read: no signal read good (5 signals: not_connected)")


def test_io_read_bad_config_is_one_line_naming_the_key(tmp_path):
    cfg = write_config(tmp_path, 502, '\n[io.signals.feed]\ndevice = "ai"\ngroup = "ai"\nchannel = 12\n')
    res = run("io", "read", "--config", str(cfg))
    assert res.returncode == 2
    assert res.stderr.strip().count("\n") == 0
    assert "box.toml [io]: signals.feed: channel = 12: adam-6017 group ai has channels 0..7" in res.stderr


def test_io_watch_refreshes_count_times(cabinet, tmp_path):
    cfg = write_config(tmp_path, cabinet.port)
    res = run("io", "watch", "--config", str(cfg), "--interval", "0.05", "--count", "3", "--json")
    assert res.returncode == 0, res.stderr
    reads = [json.loads(line) for line in res.stdout.splitlines()]
    assert [r["read"] for r in reads] == [1, 2, 3]
    assert all(r["signals"]["z_current"]["quality"] == "good" for r in reads)
    assert cabinet.devices[1].requests == 3  # really read each time


def test_pump_test_switches_on_then_off_with_read_back(cabinet, tmp_path):
    cfg = write_config(tmp_path, cabinet.port)
    relay = cabinet.devices[3]
    res = run("pump", "test", "--config", str(cfg), "--seconds", "0.5", "--yes", "--json")
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    assert out["on"]["quality"] == "good" and out["on"]["value"] is True
    assert out["off"]["quality"] == "good" and out["off"]["value"] is False
    assert out["pressure_closed_after_s"] >= 0
    assert relay.coils[16] is False  # the relay is OFF at the end


def test_pump_test_is_bounded_by_the_config_max(cabinet, tmp_path):
    cfg = write_config(tmp_path, cabinet.port)
    res = run("pump", "test", "--config", str(cfg), "--seconds", "61", "--yes")
    assert res.returncode == 2
    assert "--seconds 61: must be > 0 and <= [pump] max_on_s = 60 of box.toml" in res.stderr
    assert 16 not in cabinet.devices[3].coils  # never switched


def test_pump_test_without_yes_and_no_terminal_refuses(cabinet, tmp_path):
    cfg = write_config(tmp_path, cabinet.port)
    res = run("pump", "test", "--config", str(cfg), "--seconds", "1", stdin="y\n")
    assert res.returncode == 2
    assert "without confirmation: add --yes" in res.stderr
    assert 16 not in cabinet.devices[3].coils


def test_pump_test_interrupted_switches_the_relay_off(cabinet, tmp_path):
    cfg = write_config(tmp_path, cabinet.port)
    relay = cabinet.devices[3]
    proc = subprocess.Popen(
        [*GUIDELUBE, "pump", "test", "--config", str(cfg), "--seconds", "30", "--yes"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        # as a background job of a non-interactive shell starts it: SIGINT ignored. The
        # command must still stop on Ctrl-C with the relay OFF (it installs its handler).
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN),
    )
    try:
        assert proc.stdout is not None
        first = proc.stdout.readline()  # printed once the ON is read back
        assert "ON (read back)" in first
        assert relay.coils.get(16) is True
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, err
    assert "interrupted, pump_relay OFF (read back)" in out
    assert relay.coils[16] is False


def test_pump_test_sigterm_switches_the_relay_off(cabinet, tmp_path):
    cfg = write_config(tmp_path, cabinet.port)
    relay = cabinet.devices[3]
    proc = subprocess.Popen(
        [*GUIDELUBE, "pump", "test", "--config", str(cfg), "--seconds", "30", "--yes"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None
        assert "ON (read back)" in proc.stdout.readline()
        proc.terminate()
        proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130
    assert relay.coils[16] is False


def test_pump_test_sigterm_during_a_bus_transaction_lets_it_finish_then_switches_off(
    cabinet, tmp_path, monkeypatch, capsys
):
    # SIGTERM raised an exception wherever the command was, also inside a Modbus read or the
    # bus lock, which could leave the bus held and the OFF waiting forever with the relay ON
    # (a CI run timed out so). The signal now only asks to stop: a read it lands in finishes,
    # then the relay goes OFF and the command exits 130.
    import os

    from guidelube.cli import main
    from guidelube.io import adapter

    cfg = write_config(tmp_path, cabinet.port)
    real_read = adapter.ModbusIO.read
    finished: list[bool] = []

    def read(self, names, **kw):  # type: ignore[no-untyped-def]
        os.kill(os.getpid(), signal.SIGTERM)  # delivered while this transaction is going on
        out = real_read(self, names, **kw)
        finished.append(True)
        return out

    monkeypatch.setattr(adapter.ModbusIO, "read", read)
    before = signal.getsignal(signal.SIGTERM)
    rc = main(["pump", "test", "--config", str(cfg), "--seconds", "30", "--yes"])
    out = capsys.readouterr().out
    assert rc == 130 and finished == [True]
    assert "interrupted, pump_relay OFF (read back)" in out
    assert cabinet.devices[3].coils[16] is False
    assert signal.getsignal(signal.SIGTERM) is before  # the caller's handler is back


def _run_on_a_terminal(args: list[str], answer: bytes, timeout: float = 30) -> tuple[int, str]:
    """Run the CLI with a pseudo-terminal as stdin/stdout, answer its prompt."""
    import os
    import select

    master, slave = os.openpty()
    proc = subprocess.Popen([*GUIDELUBE, *args], stdin=slave, stdout=slave, stderr=slave)
    os.close(slave)
    out = b""
    answered = False
    try:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            ready, _, _ = select.select([master], [], [], 0.2)
            if ready:
                try:
                    chunk = os.read(master, 4096)
                except OSError:  # the child closed the terminal
                    break
                if not chunk:
                    break
                out += chunk
                if not answered and b"[y/N]" in out:
                    os.write(master, answer)
                    answered = True
            elif proc.poll() is not None:
                break
        rc = proc.wait(timeout=timeout)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        os.close(master)
    return rc, out.decode(errors="replace")


def test_pump_test_asks_and_does_nothing_when_not_confirmed(cabinet, tmp_path):
    cfg = write_config(tmp_path, cabinet.port)
    rc, out = _run_on_a_terminal(["pump", "test", "--config", str(cfg), "--seconds", "1"], b"n\n")
    assert "Switch pump_relay ON for 1 s? [y/N]" in out
    assert rc == 1 and "not started" in out
    assert 16 not in cabinet.devices[3].coils


def test_pump_test_runs_when_confirmed_on_the_terminal(cabinet, tmp_path):
    cfg = write_config(tmp_path, cabinet.port)
    rc, out = _run_on_a_terminal(["pump", "test", "--config", str(cfg), "--seconds", "0.3"], b"y\n")
    assert rc == 0, out
    assert "pump_relay ON (read back)" in out and "pump_relay OFF (read back)" in out
    assert cabinet.devices[3].coils[16] is False


def test_io_profiles_lists_every_packaged_profile():
    res = run("io", "profiles", "--json")
    assert res.returncode == 0, res.stderr
    ids = {p["id"] for p in json.loads(res.stdout)}
    assert {"adam-6017", "adam-6018", "adam-6060", "moxa-e1240", "moxa-e1214", "wago-750-352-lube"} <= ids
    text = run("io", "profiles")
    assert "wago-750-352-lube: WAGO" in text.stdout and "watchdog: Modbus" in text.stdout


def test_io_profiles_with_a_config_lists_its_site_profiles_and_marks_them(tmp_path):
    site = tmp_path / "profiles"
    site.mkdir()
    data = json.loads((profile_dir() / "adam-6060.json").read_text())
    data.update(id="acme-relay", vendor="Acme", source="Acme relay manual, section 3")
    (site / "acme-relay.json").write_text(json.dumps(data))
    cfg = tmp_path / "box.toml"
    cfg.write_text('[io]\nprofile_dir = "profiles"\n')
    res = run("io", "profiles", "--config", str(cfg), "--json")
    assert res.returncode == 0, res.stderr
    by_id = {p["id"]: p for p in json.loads(res.stdout)}
    assert by_id["acme-relay"]["site"] is True and by_id["adam-6060"]["site"] is False
    text = run("io", "profiles", "--config", str(cfg)).stdout
    assert f"acme-relay: Acme ADAM-6060 (site profile, {site.resolve()})" in text


def test_config_check_says_what_to_set_on_a_module_whose_watchdog_only_its_vendor_tool_sets(
    tmp_path: Path,
) -> None:
    import tomllib

    from controller_support import toml_dumps

    data = tomllib.loads(
        (Path(__file__).parent.parent / "deploy" / "examples" / "sim.toml").read_text())
    devices, signals = data["io"]["devices"], data["io"]["signals"]
    devices["relays"] = {"bus": "sim", "device_id": 5, "profile": "adam-6060",
                         "watchdog_timeout_s": 5}
    devices["moxa"] = {"bus": "sim", "device_id": 6, "profile": "moxa-e1214"}
    signals["pump_relay"] = {"device": "relays", "group": "relay", "channel": 0}
    signals["alarm_output"] = {"device": "moxa", "group": "relay", "channel": 1}
    cfg = tmp_path / "box.toml"
    cfg.write_text(toml_dumps(data))
    res = run("config", "check", str(cfg))
    assert res.returncode == 0, res.stderr
    lines = res.stdout.splitlines()
    assert lines[0] == f"{cfg}: ok"
    (adam,) = [n for n in lines if n.startswith("note: [io.devices.relays]")]
    assert "(adam-6060) drives pump_relay" in adam
    assert "in ADAM.NET: enable the host idle (communication WDT) timeout" in adam
    assert "fail-safe value to OFF" in adam and "watchdog_timeout_s = 5" in adam
    assert "no other Modbus master may poll this module" in adam
    (moxa,) = [n for n in lines if n.startswith("note: [io.devices.moxa]")]
    assert "drives alarm_output:" in moxa and "host connection watchdog" in moxa
    assert "safe mode to OFF" in moxa
