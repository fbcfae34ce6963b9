"""`guidelube io read --config deploy/examples/sim.toml` (the I/O part's adapter) against a
running `guidelube sim`: every signal good, and with a fault injected at run time the
affected signals show that fault's quality while the others stay good."""

from __future__ import annotations

import json
import re
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest
from guidelube.config.io import KNOWN_SIGNALS
from test_sim_cli import GUIDELUBE, SimProcess  # tests/ is on sys.path (rootdir import)

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def module_sim(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[SimProcess, Path]]:
    """One simulator process for the module (starting one costs seconds); each test leaves
    it without faults."""
    p = SimProcess("--port", "0")
    try:
        m = re.fullmatch(r"serving Modbus TCP on 127\.0\.0\.1:(\d+)", p.line())
        assert m
        p.line()  # devices
        text = (REPO / "deploy/examples/sim.toml").read_text()
        assert "port = 5020" in text
        cfg = tmp_path_factory.mktemp("io_read") / "sim.toml"
        cfg.write_text(text.replace("port = 5020", f"port = {m.group(1)}"))
        yield p, cfg
    finally:
        assert p.stop() == 0


@pytest.fixture
def running_sim(module_sim: tuple[SimProcess, Path]) -> Iterator[tuple[SimProcess, Path]]:
    yield module_sim
    assert module_sim[0].send("clear all") == "ok: cleared all faults"


def io_read(cfg: Path) -> dict[str, dict[str, object]]:
    r = subprocess.run(
        [str(GUIDELUBE), "io", "read", "--config", str(cfg), "--json"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def qualities(readings: dict[str, dict[str, object]]) -> dict[str, object]:
    return {name: r["quality"] for name, r in readings.items()}


def test_io_read_prints_every_signal_with_good_quality(
    running_sim: tuple[SimProcess, Path],
) -> None:
    sim, cfg = running_sim
    readings = io_read(cfg)
    # every signal the controller looks for but the pump's current (no clamp wired)
    assert set(readings) == set(KNOWN_SIGNALS) - {"pump_current"}
    assert set(qualities(readings).values()) == {"good"}, qualities(readings)
    state = json.loads(sim.send("state"))
    assert readings["spindle_speed"]["value"] == pytest.approx(state["values"]["spindle_speed"])
    assert readings["temp_tc"]["value"] == pytest.approx(state["values"]["temp_tc"], abs=0.05)


@pytest.mark.parametrize(
    ("fault", "affected", "quality"),
    [
        ("thermocouple-open:temp_tc", {"temp_tc"}, "open_circuit"),
        ("thermocouple-open:ambient_temp", {"ambient_temp"}, "open_circuit"),
        ("device-offline:ai", {"z_current", "x_current", "spindle_current"}, "timeout"),
        ("slow-replies:plc:3", {"spindle_speed", "feed", "depth_of_cut", "cutting"}, "timeout"),
    ],
)
def test_io_read_shows_the_quality_of_an_injected_fault(
    running_sim: tuple[SimProcess, Path], fault: str, affected: set[str], quality: str
) -> None:
    sim, cfg = running_sim
    assert sim.send(f"fault {fault}") == f"ok: fault {fault}"
    q = qualities(io_read(cfg))
    assert {n for n, v in q.items() if v == quality} == affected, q
    assert all(v == "good" for n, v in q.items() if n not in affected), q
    assert sim.send("clear all") == "ok: cleared all faults"
    assert set(qualities(io_read(cfg)).values()) == {"good"}


def test_io_read_shows_low_level_and_stuck_pressure_as_good_readings_of_the_switches(
    running_sim: tuple[SimProcess, Path],
) -> None:
    sim, cfg = running_sim
    sim.send("fault low-level")
    sim.send("fault pressure-stuck-closed")
    r = io_read(cfg)
    assert r["low_level_switch"]["value"] is True and r["low_level_switch"]["quality"] == "good"
    assert r["pressure_switch"]["value"] is True and r["pump_relay"]["value"] is False
