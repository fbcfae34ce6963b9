"""`guidelube sim --profiles`: a wiring made for a chosen set of module profiles, served by
the simulator and read by the I/O part's adapter with every signal good; `--write-config`
writes the [io] that `guidelube io read` then reads with good quality."""

from __future__ import annotations

import json
import re
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest
from guidelube.clock import SimulatedClock
from guidelube.config import load_config
from guidelube.config.io import KNOWN_SIGNALS, IoConfig
from guidelube.errors import ConfigError, GuidelubeError
from guidelube.inputs import open_inputs
from guidelube_tools.sim.register_map import build_register_map
from guidelube_tools.sim.server import SimServer
from guidelube_tools.sim.wiring import io_to_toml, wiring_for_profiles
from test_sim_cli import GUIDELUBE, SimProcess  # tests/ is on sys.path (rootdir import)

SETS = [
    ["adam-6017", "adam-6018", "adam-6060"],
    ["moxa-e1240", "adam-6018", "moxa-e1214"],
    ["wago-750-352-lube"],
]
# every signal the controller looks for, but the ambient thermocouple (not on every set of
# modules) and the pump's current (no clamp wired)
CONTROLLER_SIGNALS = set(KNOWN_SIGNALS) - {"ambient_temp", "pump_current"}


@pytest.fixture
def clock() -> SimulatedClock:
    return SimulatedClock(start=1_800_000_000.0)


@pytest.mark.parametrize("profiles", SETS, ids=["+".join(s) for s in SETS])
def test_every_controller_signal_is_placed_and_reads_good_through_the_adapter(
    profiles: list[str], clock: SimulatedClock
) -> None:
    io_dict = wiring_for_profiles(profiles)
    io = IoConfig.model_validate(io_dict)
    assert CONTROLLER_SIGNALS <= set(io.signals)
    assert [io.devices[p].device_id for p in profiles] == list(range(1, len(profiles) + 1))
    # the current resolves finer than the calibration's 0.01 A
    z = next(p for dm in build_register_map(io) for p in dm.points if p.signal == "z_current")
    assert 0 <= z.resolution < 0.001  # 0: a float (the E1240 scaled value) has no counts
    with SimServer(io, clock=clock) as sim:
        assert sim.port is not None
        io_dict["buses"]["sim"]["port"] = sim.port
        adapter = open_inputs(IoConfig.model_validate(io_dict), clock)
        try:
            adapter.open()
            for step in (3.0, 30.0, 400.0):
                clock.advance(step)
                readings = adapter.read_all(force=True)
                served = sim.state()["served"]
                for name, r in readings.items():
                    assert r.quality == "good", (profiles, name, r)
                    assert r.value == pytest.approx(served[name], abs=1e-6), name
            assert adapter.write_coil("pump_relay", True).value is True
            assert sim.state()["values"]["pump_relay"] is True
        finally:
            adapter.close()


def test_written_wiring_round_trips_through_toml() -> None:
    import tomllib

    io_dict = wiring_for_profiles(SETS[1])
    again = tomllib.loads(io_to_toml(io_dict, "# header"))["io"]
    assert again == io_dict


@pytest.mark.parametrize(
    ("profiles", "error", "message"),
    [
        (
            ["adam-6018"],
            ConfigError,
            r"--profiles adam-6018: no module has an analog input for z_current",
        ),
        (["adam-6017", "adam-6018"], None, None),  # the 6017's digital outputs drive the pump
        (["adam-6017", "nosuch"], GuidelubeError, r"no profile 'nosuch' \(have: adam-6017"),
        ([], ConfigError, r"--profiles: give at least one profile"),
    ],
)
def test_profile_sets_that_cannot_carry_the_signals_are_refused(
    profiles: list[str], error: type[Exception] | None, message: str | None
) -> None:
    if error is None:
        io = IoConfig.model_validate(wiring_for_profiles(profiles))
        assert io.signals["pump_relay"].group == "do"
        return
    with pytest.raises(error, match=message):
        wiring_for_profiles(profiles)


@pytest.fixture
def profile_sim(tmp_path: Path) -> Iterator[tuple[SimProcess, Path]]:
    out = tmp_path / "wiring.toml"
    p = SimProcess(
        "--port", "0", "--profiles", "moxa-e1240,adam-6018,moxa-e1214", "--write-config", str(out)
    )
    try:
        assert re.fullmatch(r"serving Modbus TCP on 127\.0\.0\.1:\d+", p.line())
        assert p.line() == "devices (name=id): moxa-e1240=1, adam-6018=2, moxa-e1214=3, plc=10"
        yield p, out
    finally:
        assert p.stop() == 0


def test_write_config_gives_a_wiring_io_read_reads_good(
    profile_sim: tuple[SimProcess, Path],
) -> None:
    _, out = profile_sim
    assert load_config(out).io.devices["moxa-e1240"].profile == "moxa-e1240"
    r = subprocess.run(
        [str(GUIDELUBE), "io", "read", "--config", str(out), "--json"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 0, r.stderr
    readings = json.loads(r.stdout)
    assert CONTROLLER_SIGNALS <= set(readings)
    assert {v["quality"] for v in readings.values()} == {"good"}


def test_config_and_profiles_together_are_refused(tmp_path: Path) -> None:
    r = subprocess.run(
        [
            str(GUIDELUBE),
            "sim",
            "--port",
            "0",
            "--profiles",
            "adam-6017",
            "--config",
            str(tmp_path / "x.toml"),
        ],
        capture_output=True,
        text=True,
        timeout=60,
        stdin=subprocess.DEVNULL,
    )
    assert r.returncode == 2
    assert r.stderr == "guidelube: give --config or --profiles, not both\n"
