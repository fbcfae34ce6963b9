"""The [io] signal map and the device profiles: bad files give one line naming the key."""

from __future__ import annotations

import copy
import json
import re
from pathlib import Path

import pytest
from guidelube.config import load_config, parse_config
from guidelube.errors import ConfigError
from guidelube.io.profiles import (
    ProfileError,
    available_profiles,
    load_profile,
    parse_profile,
    profile_dir,
)

GOOD = {
    "io": {
        "buses": {
            "cabinet": {"type": "tcp", "host": "127.0.0.1", "port": 502},
            "rs485": {"type": "rtu", "port": "/dev/ttyUSB0", "baudrate": 9600, "parity": "E"},
        },
        "devices": {
            "ai": {"bus": "cabinet", "device_id": 1, "profile": "adam-6017"},
            "plc": {"bus": "rs485", "device_id": 3},
        },
        "signals": {
            "z_current": {
                "device": "ai",
                "group": "ai",
                "channel": 0,
                "input_range": "+-5V",
                "scale": 100.0,
                "unit": "A",
            },
            "spindle_speed": {
                "device": "plc",
                "function": "holding_register",
                "address": 100,
                "data_type": "float32",
                "word_order": "CDAB",
                "unit": "rpm",
            },
        },
    }
}


def with_change(path: str, value: object) -> dict:
    data = copy.deepcopy(GOOD)
    node = data
    keys = path.split(".")
    for k in keys[:-1]:
        node = node[k]
    if value is None:
        del node[keys[-1]]
    else:
        node[keys[-1]] = value
    return data


def test_good_signal_map_parses_with_defaults():
    cfg = parse_config(GOOD, "t.toml")
    assert cfg.io.signals["spindle_speed"].poll_period_s == 1.0
    assert cfg.io.devices["ai"].timeout_s == 1.0
    # 9600 baud 8E1 = 11 bits per character: 3.5 characters = 4.01 ms
    assert cfg.io.buses["rs485"].pacing_s == pytest.approx(3.5 * 11 / 9600)


@pytest.mark.parametrize(
    "path,value,message",
    [
        ("io.buses.cabinet.port", 0, r"t\.toml \[io\] buses\.cabinet\.tcp\.port = 0: must be >= 1"),
        ("io.devices.ai.timeout_s", 0, r"devices\.ai\.timeout_s = 0: must be > 0"),
        ("io.devices.ai.colour", "red", r"devices\.ai\.colour: unknown key"),
        ("io.signals.spindle_speed.word_order", "XYZW", r"spindle_speed\.word_order = \"XYZW\""),
        ("io.signals.spindle_speed.data_type", "float16", r"spindle_speed\.data_type = \"float16\""),
        ("io.signals.spindle_speed.device", "plc2", r"signals\.spindle_speed\.device = \"plc2\": no such device \(have: ai, plc\)"),
        ("io.devices.ai.bus", "nowhere", r"devices\.ai\.bus = \"nowhere\": no such bus"),
        ("io.devices.ai.profile", "adam-9999", r"devices\.ai\.profile = \"adam-9999\": no profile"),
        ("io.devices.plc.device_id", 250, r"devices\.plc\.device_id = 250: must be 1\.\.247 on an RTU bus"),
        ("io.signals.z_current.channel", 8, r"signals\.z_current: channel = 8: adam-6017 group ai has channels 0\.\.7"),
        ("io.signals.z_current.input_range", "+-2V", r"input_range = \"\+-2V\": adam-6017 group ai has ranges"),
        ("io.signals.z_current.group", None, r"profile adam-6017 has groups ai, do: say group"),
        ("io.signals.spindle_speed.address", None, r"raw signal needs address"),
        ("io.signals.spindle_speed.scale", 0, r"spindle_speed\.scale = 0: must not be 0"),
        ("io.signals.spindle_speed.valid_min", 10.0, None),
    ],
)
def test_bad_signal_map_gives_one_line_naming_the_key(path, value, message):
    data = with_change(path, value)
    if message is None:  # a valid change: must parse
        parse_config(data, "t.toml")
        return
    with pytest.raises(ConfigError, match=message) as info:
        parse_config(data, "t.toml")
    assert "\n" not in str(info.value)


def test_valid_range_must_be_ordered():
    data = with_change("io.signals.spindle_speed.valid_min", 10.0)
    data["io"]["signals"]["spindle_speed"]["valid_max"] = 5.0
    with pytest.raises(ConfigError, match=r"valid_min = 10\.0 must be < valid_max = 5\.0"):
        parse_config(data, "t.toml")


def test_coil_with_a_numeric_type_is_refused():
    data = with_change("io.signals.spindle_speed.function", "coil")
    with pytest.raises(ConfigError, match="a coil is a bit: data_type must be bool"):
        parse_config(data, "t.toml")


def test_channel_and_raw_address_together_are_refused():
    data = with_change("io.signals.z_current.address", 3)
    with pytest.raises(ConfigError, match="either channel .profile. or function \\+ address, not both"):
        parse_config(data, "t.toml")


def test_toml_file_error_names_the_file(tmp_path):
    p = tmp_path / "box.toml"
    p.write_text('[io.buses.a]\ntype = "tcp"\nhost = "h"\nport = 70000\n')
    with pytest.raises(ConfigError, match=r"box\.toml \[io\] buses\.a\.tcp\.port = 70000: must be <= 65535"):
        load_config(p)


def test_every_shipped_profile_loads_and_cites_its_manual():
    ids = available_profiles()
    assert {"adam-6017", "adam-6018", "adam-6060", "moxa-e1240", "moxa-e1214", "wago-750-352-lube"} <= set(ids)
    vendors = {load_profile(i).vendor for i in ids}
    assert {"Advantech", "Moxa", "WAGO"} <= vendors
    for i in ids:
        prof = load_profile(i)
        assert "manual" in prof.source.lower(), i
        assert prof.watchdog is not None, f"{i}: say what its watchdog is, even if manual"


def test_thermocouple_profiles_say_how_a_broken_wire_shows():
    # ADAM-6000 manual, ADAM-6018 mapping: a burn-out flag per channel, coils 00121-00128
    tc = load_profile("adam-6018").groups["tc"]
    assert tc.open_circuit_raw == [] and tc.status is not None
    assert (tc.status.function, tc.status.address) == ("coil", 120)
    assert tc.status.codes["1"].quality == "open_circuit"
    assert load_profile("adam-6018").resolve("tc", 7, None).status.address == 127
    assert load_profile("wago-750-352-lube").groups["tc"].open_circuit_raw == [32767]


def test_profile_channel_resolves_to_register_and_conversion():
    ch = load_profile("adam-6018").resolve("tc", 3, None)
    assert (ch.function, ch.address) == ("holding_register", 3)
    assert ch.raw_range is not None
    assert ch.raw_range.to_engineering(65535) == pytest.approx(1370.0)
    relay = load_profile("wago-750-352-lube").resolve("relay", 1, None)
    assert (relay.address, relay.readback_address, relay.writable) == (1, 513, True)


def test_malformed_profile_is_refused_with_where(tmp_path):
    good = json.loads((profile_dir() / "adam-6017.json").read_text())
    bad = copy.deepcopy(good)
    bad["groups"]["ai"]["default_range"] = "+-3V"
    with pytest.raises(ProfileError, match=r"x\.json: groups\.ai.*default_range '\+-3V' is not one of ranges"):
        parse_profile(bad, "x.json")
    bad = copy.deepcopy(good)
    bad["format"] = "something-else"
    with pytest.raises(ProfileError, match="format must be 'guidelube.device-profile'"):
        parse_profile(bad, "x.json")
    bad = copy.deepcopy(good)
    bad["version"] = 99
    with pytest.raises(ProfileError, match="version 99 is not supported"):
        parse_profile(bad, "x.json")


def test_a_pump_module_watchdog_longer_than_max_on_s_is_refused_naming_both_keys():
    import tomllib

    from guidelube.errors import ConfigError

    data = tomllib.loads(
        (Path(__file__).parent.parent / "tools/guidelube_tools/sim/sim_io.toml").read_text())
    data["io"]["devices"]["pump"]["watchdog_timeout_s"] = 61.0
    data["pump"] = {"max_on_s": 60.0}
    with pytest.raises(ConfigError, match=re.escape(
            "box.toml: [io.devices.pump] watchdog_timeout_s = 61: must be <= [pump] max_on_s "
            "(60 s)")):
        parse_config(data, source="box.toml")
    data["io"]["devices"]["pump"]["watchdog_timeout_s"] = 60.0
    assert parse_config(data, source="box.toml").io.devices["pump"].watchdog_timeout_s == 60.0
    # a module that does not carry the pump relay is not bound by it
    data["io"]["devices"]["ai"]["watchdog_timeout_s"] = 300.0
    parse_config(data, source="box.toml")
