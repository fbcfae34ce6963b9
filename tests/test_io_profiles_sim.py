"""The corrected device profiles against the simulator's modules, which behave as the manuals
say (issue 14): the adapter on one side, the simulator on the other, one SimulatedClock.

- WAGO 750-352 (the simulator emulates its watchdog from the manual's table, sim/wago.py):
  armed time, mask, then a new trigger value, it reads running and drops the outputs when
  the box is silent, even while another master polls the coupler; the old sequences never
  start it and the arming says so; after a time-out the coupler answers exception 4 and the
  next poll or ON write restarts it; a module restart is armed again by the next poll.
- 4-20 mA loops (NAMUR NE 43): an open loop on a WAGO 750-455 (0x0003) is a loop_fault, not
  4.0 mA; below 3.6 mA or above 21 mA on any 4-20 mA input is a loop_fault; the thresholds
  are per signal.
- ioLogik E1240: the scaled float is read; its AI status says burn-out; a full-scale 10 V is
  a value, not an over-range code.
- ADAM-6018: the burn-out flag of the channel makes the reading open_circuit.
- A site profile shadows a packaged one: a wrong one (the old WAGO sequence) fails at the
  watchdog block.
"""

from __future__ import annotations

import copy
import json
import logging
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from guidelube.clock import SimulatedClock
from guidelube.config import load_config
from guidelube.config.io import IoConfig
from guidelube.errors import ConfigError
from guidelube.inputs import ConditionedIO, open_inputs
from guidelube.io.profiles import profile_dir
from guidelube.io.quality import Quality
from guidelube_tools.sim.server import SimServer


def io_dict(port: int = 5020, **extra_signals: dict[str, Any]) -> dict[str, Any]:
    """A WAGO node (pump unit, 4-20 mA currents), an ADAM-6017, an E1240, an ADAM-6018."""
    signals: dict[str, Any] = {
        # 4-20 mA transmitter over 0..15 A on the 750-455: A = (mA - 4) * 15 / 16
        "z_current": {"device": "node", "group": "ai", "channel": 0, "scale": 15 / 16,
                      "offset": -3.75, "unit": "A"},
        "pump_relay": {"device": "node", "group": "relay", "channel": 0},
        "alarm_output": {"device": "node", "group": "relay", "channel": 1},
        "ambient_temp": {"device": "node", "group": "tc", "channel": 0},
        # a 4-20 mA transmitter on the ADAM-6017's 0-20 mA range, NE 43 asked for
        "x_current": {"device": "adam", "group": "ai", "channel": 0, "input_range": "0-20mA",
                      "ne43": True, "scale": 15 / 16, "offset": -3.75, "unit": "A"},
        "spindle_current": {"device": "moxa", "group": "ai", "channel": 0,
                            "input_range": "4-20mA", "scale": 10 / 16, "offset": -2.5,
                            "unit": "A"},
        "feed_volts": {"device": "moxa", "group": "ai", "channel": 1, "input_range": "0-10V"},
        "moxa_loop": {"device": "moxa", "group": "ai", "channel": 2, "input_range": "0-20mA",
                      "ne43": True, "unit": "mA"},
        "temp_ta": {"device": "tc", "group": "tc", "channel": 0, "input_range": "K"},
        "temp_tb": {"device": "tc", "group": "tc", "channel": 1, "input_range": "K"},
    }
    signals.update(extra_signals)
    return {
        "buses": {"sim": {"type": "tcp", "host": "127.0.0.1", "port": port}},
        "devices": {
            "node": {"bus": "sim", "device_id": 3, "profile": "wago-750-352-lube",
                     "watchdog_timeout_s": 5.0},
            "adam": {"bus": "sim", "device_id": 1, "profile": "adam-6017"},
            "moxa": {"bus": "sim", "device_id": 4, "profile": "moxa-e1240"},
            "tc": {"bus": "sim", "device_id": 2, "profile": "adam-6018"},
        },
        "signals": signals,
    }


@pytest.fixture
def clock() -> SimulatedClock:
    return SimulatedClock(start=1_800_000_000.0)


@pytest.fixture
def sim(clock: SimulatedClock) -> Iterator[SimServer]:
    with SimServer(IoConfig.model_validate(io_dict()), clock=clock) as s:
        yield s


@pytest.fixture
def adapter(sim: SimServer, clock: SimulatedClock) -> Iterator[ConditionedIO]:
    assert sim.port is not None
    io = open_inputs(IoConfig.model_validate(io_dict(sim.port)), clock)
    io.open()
    yield io
    io.close()


# ---- WAGO 750-352 watchdog ------------------------------------------------------------------
def test_wago_watchdog_armed_time_mask_trigger_drops_the_relay_when_polling_stops(
    sim: SimServer, adapter: ConditionedIO, clock: SimulatedClock
) -> None:
    (report,) = [r for r in adapter.arm_watchdog() if r.device == "node"]
    assert report.status == "armed", report
    assert sim.state()["watchdogs"]["node"]["state"] == "running"
    assert adapter.watchdog_state("node") == "running"
    assert adapter.watchdog_status()["node"].armed
    assert adapter.write_coil("pump_relay", True).ok
    clock.advance(4.0)
    adapter.read_all(force=True)  # each poll writes a new trigger value: that feeds it
    clock.advance(4.0)
    assert sim.state()["values"]["pump_relay"] is True
    clock.advance(30.0)
    st = sim.state()
    assert st["values"]["pump_relay"] is False and st["watchdogs"]["node"]["state"] == "run out"
    assert st["pump_on_time_s"] == pytest.approx(4.0 + 5.0)  # 5 s after the last request
    assert adapter.watchdog_state("node") == "expired"


def test_arming_twice_keeps_the_running_watchdog_and_rearms_a_run_out_one(
    sim: SimServer, adapter: ConditionedIO, clock: SimulatedClock
) -> None:
    assert [r.status for r in adapter.arm_watchdog() if r.device == "node"] == ["armed"]
    (again,) = [r for r in adapter.arm_watchdog() if r.device == "node"]
    assert again.status == "armed" and "already running with timeout 5 s" in again.detail
    clock.advance(30.0)
    assert adapter.watchdog_state("node") == "expired"
    (rearmed,) = [r for r in adapter.arm_watchdog() if r.device == "node"]
    assert rearmed.status == "armed" and "set and read back" in rearmed.detail, rearmed
    assert adapter.watchdog_state("node") == "running"


def test_an_on_write_after_a_time_out_restarts_the_watchdog_and_switches_the_relay(
    sim: SimServer, adapter: ConditionedIO, clock: SimulatedClock, caplog: pytest.LogCaptureFixture
) -> None:
    adapter.arm_watchdog()
    clock.advance(30.0)  # the controller stalled: the coupler holds its outputs at 0
    with caplog.at_level(logging.WARNING, logger="guidelube.io"):
        on = adapter.write_coil("pump_relay", True)
    assert on.ok and on.value is True, on
    assert sim.state()["values"]["pump_relay"] is True
    assert adapter.watchdog_state("node") == "running"
    assert "its watchdog had run out; restarted it" in caplog.text


def wrong_wago_site_profile(tmp_path: Path) -> Path:
    """The profile as it was: mask written before the time, then 1 to WD_RESTART, and
    nothing written to the trigger register (the box of that round ignored it)."""
    data = json.loads((profile_dir() / "wago-750-352-lube.json").read_text())
    wd = data["watchdog"]
    wd["before"] = wd.pop("after")
    del wd["trigger_address"]
    wd["after"] = [{"function": "holding_register", "address": 4103, "value": 1,
                    "what": "WD_RESTART 0x1007: start", "verify": False}]
    del wd["clear"], wd["restart"]
    site = tmp_path / "profiles"
    site.mkdir()
    (site / "wago-750-352-lube.json").write_text(json.dumps(data))
    return site


def test_a_site_profile_with_the_old_sequence_fails_at_the_watchdog_and_never_arms_it(
    sim: SimServer, clock: SimulatedClock, tmp_path: Path
) -> None:
    assert sim.port is not None
    site = wrong_wago_site_profile(tmp_path)
    cfg = io_dict(sim.port)
    cfg["profile_dir"] = str(site)
    io = open_inputs(IoConfig.model_validate(cfg), clock)
    try:
        (report,) = [r for r in io.arm_watchdog() if r.device == "node"]
        assert report.status == "failed"
        assert report.detail == (
            "watchdog status register 4102 reads 0, expected 1 (running) after writing "
            "register 4097, then register 4096, then register 4103"
        )
        assert io.write_coil("pump_relay", True).ok
        clock.advance(60.0)  # silent: nothing drops the relay
        assert sim.state()["values"]["pump_relay"] is True
    finally:
        io.close()


def test_another_master_polling_the_coupler_does_not_keep_its_watchdog_alive(
    sim: SimServer, adapter: ConditionedIO, clock: SimulatedClock
) -> None:
    from pymodbus.client import ModbusTcpClient

    adapter.arm_watchdog()
    assert adapter.write_coil("pump_relay", True).ok
    scada = ModbusTcpClient("127.0.0.1", port=sim.port)
    assert scada.connect()
    try:
        for _ in range(20):  # an HMI reading the coupler every second, the box silent
            clock.advance(1.0)
            assert not scada.read_coils(512, count=2, device_id=3).isError() or (
                sim.state()["watchdogs"]["node"]["state"] == "run out")
            scada.read_input_registers(0, count=8, device_id=3)
            scada.read_holding_registers(0x1006, count=1, device_id=3)
    finally:
        scada.close()
    st = sim.state()
    assert st["values"]["pump_relay"] is False and st["watchdogs"]["node"]["state"] == "run out"
    assert st["pump_on_time_s"] == pytest.approx(5.0)


def test_after_a_time_out_the_coupler_answers_exception_4_and_the_next_poll_restarts_it(
    sim: SimServer, adapter: ConditionedIO, clock: SimulatedClock
) -> None:
    adapter.arm_watchdog()
    clock.advance(30.0)  # the box stalled past the time-out
    first = adapter.read_all(force=True)
    assert first["ambient_temp"].quality is Quality.exception
    assert "exception 4" in first["ambient_temp"].detail
    # the same poll's check found it run out and restarted it
    assert adapter.watchdog_status()["node"].armed
    assert "restarted" in adapter.watchdog_status()["node"].detail
    clock.advance(1.0)
    assert adapter.read_all(force=True)["ambient_temp"].ok
    assert sim.state()["watchdogs"]["node"]["state"] == "running"


def test_a_module_restart_is_armed_again_by_the_next_poll(
    sim: SimServer, adapter: ConditionedIO, clock: SimulatedClock
) -> None:
    adapter.arm_watchdog()
    sim.inject("module-restart:node")
    assert sim.state()["watchdogs"]["node"]["state"] == "off"
    clock.advance(1.0)
    adapter.read_all(force=True)
    status = adapter.watchdog_status()["node"]
    assert status.armed and "armed again" in status.detail, status
    assert sim.state()["watchdogs"]["node"]["state"] == "running"


def test_a_watchdog_whose_arming_failed_is_reported_not_armed() -> None:
    # nothing answers on this port: arming fails, and the status says so, never armed
    io = open_inputs(IoConfig.model_validate(io_dict(1)), SimulatedClock())
    try:
        (report,) = [r for r in io.arm_watchdog() if r.device == "node"]
        assert report.status == "failed"
        status = io.watchdog_status()["node"]
        assert not status.armed and status.state == "not_armed"
    finally:
        io.close()


# ---- 4-20 mA loops, NE 43 ------------------------------------------------------------------
def test_an_open_loop_on_the_750_455_is_a_loop_fault_not_4_ma(
    sim: SimServer, adapter: ConditionedIO
) -> None:
    good = adapter.read(["z_current"], force=True)["z_current"]
    assert good.ok and good.value == pytest.approx(sim.state()["served"]["z_current"], abs=1e-6)
    sim.inject("loop-current:z_current")  # 0 mA: the module reads 0x0003
    r = adapter.read(["z_current"], force=True)["z_current"]
    assert r.quality is Quality.loop_fault and r.value is None
    assert r.detail == "under-range or wire-break flag (raw 0x0003, status bits 0x3)"
    sim.clear("loop-current:z_current")
    sim.inject("loop-current:z_current:22")
    r = adapter.read(["z_current"], force=True)["z_current"]
    assert r.quality is Quality.loop_fault and r.value is None
    assert r.detail == (
        "over-range code 32767 (above 20 mA: short circuit, failed transmitter or saturated)")


def test_the_750_455_status_bits_are_not_part_of_the_value(
    sim: SimServer, adapter: ConditionedIO
) -> None:
    sim.inject("loop-current:z_current:12")  # 12 mA: 0x3FF8 and B0..B2 clear
    r = adapter.read(["z_current"], force=True)["z_current"]
    assert r.ok and r.value == pytest.approx((12 - 4) * 15 / 16, abs=0.01)


@pytest.mark.parametrize(
    ("ma", "quality", "detail"),
    [
        (0.0, Quality.loop_fault, "0.00 mA below 3.6 mA (NE 43): broken loop or failed transmitter"),
        (3.0, Quality.loop_fault, "3.00 mA below 3.6 mA (NE 43): broken loop or failed transmitter"),
        (3.8, Quality.good, ""),
        (20.0, Quality.good, ""),
    ],
)
def test_ne43_levels_on_a_4_20_transmitter_read_through_a_0_20_range(
    sim: SimServer, adapter: ConditionedIO, ma: float, quality: Quality, detail: str
) -> None:
    sim.inject(f"loop-current:x_current:{ma}")
    r = adapter.read(["x_current"], force=True)["x_current"]
    assert (r.quality, r.detail) == (quality, detail)
    if quality is Quality.good:
        assert r.value == pytest.approx((ma - 4) * 15 / 16, abs=0.01)


@pytest.mark.parametrize(
    ("ma", "quality", "detail"),
    [
        (20.5, Quality.good, ""),
        (21.5, Quality.loop_fault, "21.50 mA above 21 mA (NE 43): short circuit or failed transmitter"),
    ],
)
def test_ne43_high_level_on_a_module_that_shows_above_20_ma(
    sim: SimServer, adapter: ConditionedIO, ma: float, quality: Quality, detail: str
) -> None:
    # the E1240's float goes above 20 mA (the ADAM-6017's 0-20 mA range ends at 20 mA)
    sim.inject(f"loop-current:moxa_loop:{ma}")
    r = adapter.read(["moxa_loop"], force=True)["moxa_loop"]
    assert (r.quality, r.detail) == (quality, detail)


def test_ne43_thresholds_are_per_signal(sim: SimServer, clock: SimulatedClock) -> None:
    assert sim.port is not None
    cfg = io_dict(sim.port)
    cfg["signals"]["x_current"]["ne43_low_ma"] = 3.0
    io = open_inputs(IoConfig.model_validate(cfg), clock)
    try:
        sim.inject("loop-current:x_current:3.2")
        assert io.read(["x_current"], force=True)["x_current"].ok
        sim.inject("loop-current:x_current:2.9")
        assert io.read(["x_current"], force=True)["x_current"].quality is Quality.loop_fault
    finally:
        io.close()


def test_ne43_off_on_a_0_20_range_unless_asked(sim: SimServer, clock: SimulatedClock) -> None:
    assert sim.port is not None
    cfg = io_dict(sim.port)
    del cfg["signals"]["x_current"]["ne43"]
    io = open_inputs(IoConfig.model_validate(cfg), clock)
    try:
        sim.inject("loop-current:x_current:2")
        r = io.read(["x_current"], force=True)["x_current"]
        assert r.ok and r.value == pytest.approx((2 - 4) * 15 / 16, abs=0.01)
    finally:
        io.close()


# ---- ioLogik E1240 --------------------------------------------------------------------------
def test_e1240_reads_its_scaled_float_and_its_burn_out_status(
    sim: SimServer, adapter: ConditionedIO
) -> None:
    sim.inject("loop-current:spindle_current:12")
    r = adapter.read(["spindle_current"], force=True)["spindle_current"]
    assert r.ok and r.value == pytest.approx((12 - 4) * 10 / 16, abs=1e-5)
    sim.inject("loop-current:spindle_current:1")  # below the burn-out value: AI status 1
    r = adapter.read(["spindle_current"], force=True)["spindle_current"]
    assert r.quality is Quality.loop_fault
    assert r.detail == "burn-out (below the burn-out value, default 2 mA) (input_register 60 = 1)"
    sim.inject("loop-current:spindle_current:3")  # status 3 (under range): NE 43 decides
    r = adapter.read(["spindle_current"], force=True)["spindle_current"]
    assert r.quality is Quality.loop_fault and "below 3.6 mA (NE 43)" in r.detail


def test_e1240_full_scale_10_v_is_a_value_not_an_over_range_code() -> None:
    # the module's float 10.0 on channel 1 (its raw word would be FFFFh): pymodbus's server
    import struct

    from io_support import ModbusTestServer, ServedDevice

    hi, lo = struct.unpack(">HH", struct.pack(">f", 10.0))
    srv = ModbusTestServer({4: ServedDevice(input={1: 0xFFFF, 10: hi, 11: lo})}).start()
    cfg = io_dict(srv.port)
    cfg["devices"] = {"moxa": cfg["devices"]["moxa"]}
    cfg["signals"] = {"feed_volts": cfg["signals"]["feed_volts"]}
    io = open_inputs(IoConfig.model_validate(cfg), SimulatedClock())
    try:
        r = io.read(["feed_volts"], force=True)["feed_volts"]
        assert r.ok and r.value == 10.0 and r.unit == "V", r
    finally:
        io.close()
        srv.stop()


# ---- ADAM-6018 ------------------------------------------------------------------------------
def test_adam_6018_burn_out_flag_makes_that_channel_open_circuit(
    sim: SimServer, adapter: ConditionedIO
) -> None:
    before = adapter.read(["temp_ta", "temp_tb"], force=True)
    assert before["temp_ta"].ok and before["temp_tb"].ok
    sim.inject("thermocouple-open:temp_tb")
    after = adapter.read(["temp_ta", "temp_tb"], force=True)
    assert after["temp_ta"].ok
    assert after["temp_tb"].quality is Quality.open_circuit
    assert after["temp_tb"].detail == "burn-out flag (coil 121 = 1)"


# ---- site profiles --------------------------------------------------------------------------
def write_box(tmp_path: Path, io_extra: str = "") -> Path:
    cfg = tmp_path / "box.toml"
    cfg.write_text(
        '[io]\nprofile_dir = "profiles"\n' + io_extra + '\n'
        '[io.buses.b]\ntype = "tcp"\nhost = "127.0.0.1"\n'
        '[io.devices.node]\nbus = "b"\nprofile = "wago-750-352-lube"\n'
        '[io.devices.mine]\nbus = "b"\ndevice_id = 7\nprofile = "acme-8ai"\n'
        '[io.signals.pump_relay]\ndevice = "node"\ngroup = "relay"\nchannel = 0\n'
        '[io.signals.z_current]\ndevice = "mine"\nchannel = 5\ninput_range = "0-20mA"\n'
    )
    return cfg


def acme_profile() -> dict[str, Any]:
    data = copy.deepcopy(json.loads((profile_dir() / "adam-6017.json").read_text()))
    data.update(id="acme-8ai", vendor="Acme", model="8AI", title="Acme 8 AI",
                source="Acme 8AI manual, section 4 'Register map'")
    data["groups"] = {"ai": data["groups"]["ai"]}
    data["groups"]["ai"]["address"] = 100
    return data


def test_site_profiles_load_from_the_config_dir_and_shadow_packaged_ones_with_a_warning(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    site = wrong_wago_site_profile(tmp_path)
    (site / "acme-8ai.json").write_text(json.dumps(acme_profile()))
    with caplog.at_level(logging.WARNING, logger="guidelube.io"):
        cfg = load_config(write_box(tmp_path))
    assert cfg.io.site_profile_dir == site.resolve()
    assert cfg.io.profile("acme-8ai").vendor == "Acme"
    assert "site profile" in caplog.text and "shadows the packaged one" in caplog.text
    # the shadowing one is used, not the packaged one
    assert [w.address for w in cfg.io.profile("wago-750-352-lube").watchdog.before] == [4097]
    io = open_inputs(cfg.io, SimulatedClock())
    assert io.signal_spec("z_current").address == 105  # resolved through the site profile


def test_a_bad_site_profile_stops_the_config_with_its_file_and_key(tmp_path: Path) -> None:
    site = tmp_path / "profiles"
    site.mkdir()
    bad = acme_profile()
    bad["groups"]["ai"]["count"] = 0
    (site / "acme-8ai.json").write_text(json.dumps(bad))
    with pytest.raises(
        ConfigError,
        match=r"box\.toml \[io\]: profile_dir = \"profiles\": .*profiles/acme-8ai\.json: "
        r"groups\.ai\.count: Input should be greater than or equal to 1",
    ):
        load_config(write_box(tmp_path))


def test_a_missing_site_dir_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"profile_dir = \"profiles\": profile_dir .*: not a directory"):
        load_config(write_box(tmp_path))


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('{"id": "acme-8ai", "id": "other"}', r"acme-8ai\.json: duplicate key 'id'"),
        ("{" + " " * (300 * 1024) + "}", r"acme-8ai\.json: \d+ bytes is larger than the limit of 262144 bytes"),
        ('{"format": "guidelube.device-profile", "version": NaN}', r"acme-8ai\.json: .*NaN"),
    ],
)
def test_a_site_profile_is_read_as_strictly_as_a_model_file(
    tmp_path: Path, text: str, message: str
) -> None:
    site = tmp_path / "profiles"
    site.mkdir()
    (site / "acme-8ai.json").write_text(text)
    with pytest.raises(ConfigError, match=message):
        load_config(write_box(tmp_path))


# ---- module ranges, under/over-range codes ----------------------------------------------------
def test_the_modules_range_codes_match_the_config_at_start(adapter: ConditionedIO) -> None:
    reports = {r.signal: r for r in adapter.check_ranges()}
    # ADAM type codes (40201..) and the E1240's AI mode (40025..), served from the manuals
    assert reports["x_current"].status == "ok" and "0x0D" in reports["x_current"].detail
    assert reports["temp_ta"].status == "ok" and "0x0F" in reports["temp_ta"].detail
    assert reports["spindle_current"].status == "ok" and "holding_register 24 = 0x04" in (
        reports["spindle_current"].detail)


def test_a_channel_the_module_has_on_another_range_reads_out_of_range_not_a_value(
    sim: SimServer, clock: SimulatedClock, tmp_path: Path
) -> None:
    # a site profile that says type K is code 0x0E (the manual's J): the module's 0x0F
    # (K, as it is set) now disagrees with what the config reads it as
    data = json.loads((profile_dir() / "adam-6018.json").read_text())
    data["groups"]["tc"]["range_register"]["codes"].update(K=[14], J=[15])
    site = tmp_path / "profiles"
    site.mkdir()
    (site / "adam-6018.json").write_text(json.dumps(data))
    cfg = io_dict(sim.port)
    cfg["profile_dir"] = str(site)
    io = open_inputs(IoConfig.model_validate(cfg), clock)
    try:
        reports = {r.signal: r for r in io.check_ranges()}
        assert reports["temp_ta"].status == "wrong"
        assert "the module's channel is set to 0x0F (J), the config reads it as K" in (
            reports["temp_ta"].detail)
        r = io.read_all(force=True)["temp_ta"]
        assert r.quality is Quality.out_of_range and r.value is None
        assert "config reads it as K" in r.detail
    finally:
        io.close()


def test_adam_6018_raw_0_and_ffff_are_under_and_over_range_not_0_c() -> None:
    from guidelube.io.decoding import decode_reading
    from guidelube.io.signals import resolve_signals

    specs = resolve_signals(IoConfig.model_validate(io_dict()))
    under = decode_reading(specs["temp_ta"], [0x0000], 0.0)
    over = decode_reading(specs["temp_ta"], [0xFFFF], 0.0)
    good = decode_reading(specs["temp_ta"], [1053], 0.0)
    assert under.quality is Quality.out_of_range and under.value is None
    assert under.detail == "under-range code 0"
    assert over.quality is Quality.out_of_range and over.detail == "over-range code 65535"
    assert good.ok and good.value == pytest.approx(1053 * 1370 / 65535)


def test_a_4_20_ma_range_that_cannot_show_a_broken_loop_is_refused_unless_ne43_false() -> None:
    cfg = io_dict()
    cfg["signals"]["x_current"] = {"device": "adam", "group": "ai", "channel": 0,
                                   "input_range": "4-20mA"}
    with pytest.raises(ConfigError, match=(
            r'signals.x_current.input_range = "4-20mA": on adam-6017 a broken 4-20 mA loop '
            r"reads 4.0 mA .* or say ne43 = false to accept it")):
        from guidelube.config import parse_config

        parse_config({"io": cfg})
    cfg["signals"]["x_current"]["ne43"] = False  # the user accepts it, knowingly
    IoConfig.model_validate(cfg)
    # the E1240's 4-20 mA has its burn-out status; the 750-455 its status bits: accepted
    ok = io_dict()
    assert IoConfig.model_validate(ok).signals["spindle_current"].input_range == "4-20mA"
