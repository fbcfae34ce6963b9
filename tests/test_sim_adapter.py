"""The I/O part's adapter (guidelube.io.adapter.ModbusIO) against the simulator in process,
both on one SimulatedClock: the set-up the controller's tests use to run a shift in seconds.
Every signal good and equal to what the simulator serves; the WAGO watchdog armed by the
adapter drops the relay when the master falls silent; a waveform block read in one request
gives the simulated peak-to-peak."""

from __future__ import annotations

import tomllib
from collections.abc import Iterator
from importlib import resources
from typing import Any

import pytest
from guidelube.clock import SimulatedClock
from guidelube.config.io import IoConfig
from guidelube.inputs import ConditionedIO, open_inputs
from guidelube_tools.sim.server import SimServer
from pymodbus.client import ModbusTcpClient


def wiring() -> dict[str, Any]:
    text = (resources.files("guidelube_tools.sim") / "sim_io.toml").read_text("utf-8")
    return tomllib.loads(text)["io"]


def at_port(io: dict[str, Any], port: int) -> IoConfig:
    for bus in io["buses"].values():
        bus["port"] = port
    return IoConfig.model_validate(io)


@pytest.fixture
def clock() -> SimulatedClock:
    return SimulatedClock(start=1_800_000_000.0)


@pytest.fixture
def sim(clock: SimulatedClock) -> Iterator[SimServer]:
    with SimServer(IoConfig.model_validate(wiring()), clock=clock) as s:
        yield s


@pytest.fixture
def adapter(sim: SimServer, clock: SimulatedClock) -> Iterator[ConditionedIO]:
    assert sim.port is not None
    io = open_inputs(at_port(wiring(), sim.port), clock)
    io.open()
    yield io
    io.close()


def test_adapter_reads_every_signal_good_and_equal_to_what_the_sim_serves(
    sim: SimServer, adapter: ConditionedIO, clock: SimulatedClock
) -> None:
    for step in (2.0, 11.0, 47.0, 300.0):
        clock.advance(step)
        readings = adapter.read_all(force=True)
        served = sim.state()["served"]
        for name, r in readings.items():
            assert r.quality == "good", (name, r)
            if isinstance(served[name], bool):
                assert r.value is served[name], name
            else:
                assert r.value == pytest.approx(served[name], abs=1e-6), name


def test_adapter_arms_the_wago_watchdog_and_the_relay_drops_when_the_master_is_silent(
    sim: SimServer, adapter: ConditionedIO, clock: SimulatedClock
) -> None:
    reports = {r.device: r for r in adapter.arm_watchdog()}
    assert reports["pump"].status == "armed", reports["pump"]
    assert adapter.write_coil("pump_relay", True).value is True
    for _ in range(5):  # polled every second: the relay stays on
        clock.advance(1.0)
        adapter.read_all(force=True)
    assert sim.state()["values"]["pump_relay"] is True
    clock.advance(30.0)  # the controller stalls: no request for longer than 10 s
    st = sim.state()
    assert st["values"]["pump_relay"] is False and st["watchdog_trips"] == 1
    assert st["pump_on_time_s"] == pytest.approx(5.0 + 10.0)
    # the run-out coupler answers exception 4; that poll's check restarts its watchdog
    after = adapter.read_all(force=True)["pump_relay"]
    assert after.value is None and "exception 4" in after.detail
    assert adapter.watchdog_status()["pump"].armed
    assert adapter.read_all(force=True)["pump_relay"].value is False


def test_a_waveform_block_gives_the_simulated_peak_to_peak(clock: SimulatedClock) -> None:
    io = wiring()
    # the Z current as a 1 kHz sample buffer (a DAQ that buffers), amps in millis
    io["devices"]["daq"] = {"bus": "sim", "device_id": 20}
    io["signals"]["z_current"] = {
        "device": "daq",
        "function": "input_register",
        "address": 0,
        "data_type": "int16",
        "scale": 0.001,
        "unit": "A",
        "waveform": {"samples": 120, "sample_rate_hz": 1000.0, "window_s": 0.05},
    }
    with SimServer(IoConfig.model_validate(io), clock=clock) as sim:
        assert sim.port is not None
        raw = ModbusTcpClient("127.0.0.1", port=sim.port, timeout=1.0, retries=0)
        adapter = open_inputs(at_port(io, sim.port), clock)
        try:
            assert raw.connect()
            adapter.open()
            for _ in range(200):  # into a cutting zone
                clock.advance(1.0)
                if sim.state()["values"]["cutting"]:
                    break
            p2p = sim.state()["values"]["z_current"]
            assert p2p > 1.0
            regs = raw.read_input_registers(0, count=120, device_id=20).registers
            samples = [(r - 65536 if r > 32767 else r) * 0.001 for r in regs]
            assert max(samples) - min(samples) == pytest.approx(p2p, rel=0.02)
            assert min(samples) < 0 < max(samples)  # an AC phase current, not a DC level
            reading = adapter.read(["z_current"], force=True)["z_current"]
            assert reading.quality == "good"
            assert reading.value == pytest.approx(p2p, rel=0.03)
        finally:
            adapter.close()
            raw.close()


def test_a_normally_closed_contact_is_served_inverted(clock: SimulatedClock) -> None:
    io = wiring()
    io["signals"]["low_level_switch"]["invert"] = True
    with SimServer(IoConfig.model_validate(io), clock=clock) as sim:
        assert sim.port is not None
        raw = ModbusTcpClient("127.0.0.1", port=sim.port, timeout=1.0, retries=0)
        adapter = open_inputs(at_port(io, sim.port), clock)
        try:
            assert raw.connect()
            assert raw.read_discrete_inputs(1, count=1, device_id=3).bits[0] is True  # closed: ok
            assert adapter.read(["low_level_switch"], force=True)["low_level_switch"].value is False
            sim.inject("low-level")
            assert raw.read_discrete_inputs(1, count=1, device_id=3).bits[0] is False
            assert adapter.read(["low_level_switch"], force=True)["low_level_switch"].value is True
        finally:
            adapter.close()
            raw.close()
