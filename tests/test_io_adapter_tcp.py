"""ModbusIO over real Modbus TCP on loopback, against pymodbus's own server (io_support).

Time for backoff and staleness is a SimulatedClock; the wire is real, with short timeouts.
"""

from __future__ import annotations

import pytest
from guidelube.clock import SimulatedClock
from guidelube.config import parse_config
from guidelube.errors import InputError
from guidelube.io.adapter import ModbusIO
from guidelube.io.codec import encode, register_count
from guidelube.io.quality import Quality
from io_support import ModbusTestServer, ServedDevice, free_port

ORDERS = ("ABCD", "CDAB", "BADC", "DCBA")
VALUES = {
    "int16": -1234,
    "uint16": 60000,
    "int32": -70000,
    "uint32": 4_000_000_000,
    "float32": 12.5,
    "float64": -0.1,
}


def make_io(port: int, devices: dict, signals: dict, **bus) -> tuple[ModbusIO, SimulatedClock]:
    cfg = parse_config(
        {
            "io": {
                "buses": {"b": {"type": "tcp", "host": "127.0.0.1", "port": port, **bus}},
                "devices": {
                    name: {"bus": "b", "timeout_s": 0.2, "retries": 0, **d}
                    for name, d in devices.items()
                },
                "signals": signals,
            }
        },
        "test.toml",
    )
    clock = SimulatedClock()
    return ModbusIO(cfg.io, clock, wire_clock=clock), clock


@pytest.fixture
def served():
    servers: list[ModbusTestServer] = []
    ios: list[ModbusIO] = []

    def start(devices: dict[int, ServedDevice], port: int | None = None) -> ModbusTestServer:
        srv = ModbusTestServer(devices, port=port).start()
        servers.append(srv)
        return srv

    start.ios = ios  # type: ignore[attr-defined]
    yield start
    for io in ios:
        io.close()
    for srv in servers:
        srv.stop()


def test_every_data_type_in_every_word_order_reads_back_the_served_value(served):
    dev = ServedDevice()
    signals = {}
    addr = 0
    for fn, table in (("holding_register", dev.holding), ("input_register", dev.input)):
        for dt, value in VALUES.items():
            for order in ORDERS:
                for i, w in enumerate(encode(value, dt, order)):
                    table[addr + i] = w
                signals[f"{fn}_{dt}_{order}"] = {
                    "device": "d",
                    "function": fn,
                    "address": addr,
                    "data_type": dt,
                    "word_order": order,
                }
                addr += register_count(dt) + 1
    srv = served({1: dev})
    io, _ = make_io(srv.port, {"d": {"device_id": 1}}, signals)
    served.ios.append(io)
    readings = io.read_all()
    assert len(readings) == 2 * 6 * 4
    for name, r in readings.items():
        dt = name.split("_")[-2]
        assert r.quality is Quality.good, (name, r)
        assert r.value == pytest.approx(VALUES[dt], rel=1e-6), name


def test_wrong_word_order_in_config_reads_a_different_value(served):
    dev = ServedDevice(holding=dict(enumerate(encode(230.5, "float32", "CDAB"))))
    srv = served({1: dev})
    io, _ = make_io(
        srv.port,
        {"d": {"device_id": 1}},
        {"v": {"device": "d", "function": "holding_register", "address": 0, "data_type": "float32"}},
    )
    served.ios.append(io)
    assert io.read_all()["v"].value != pytest.approx(230.5)


def test_scaling_raw_and_profile_channel_to_engineering_units(served):
    # ADAM-6017 +-5V range: raw 0..65535 over -5..+5 V; clamp 0.01 V/A -> x100 A
    raw = 39321  # 1.0 V
    dev = ServedDevice(holding={0: raw, 10: 1234})
    srv = served({1: dev})
    io, _ = make_io(
        srv.port,
        {"ai": {"device_id": 1, "profile": "adam-6017"}, "plc": {"device_id": 1}},
        {
            "z_current": {"device": "ai", "group": "ai", "channel": 0, "input_range": "+-5V", "scale": 100.0, "unit": "A"},
            "spindle_speed": {"device": "plc", "function": "holding_register", "address": 10, "scale": 0.5, "offset": 3.0, "unit": "rpm"},
        },
    )
    served.ios.append(io)
    r = io.read_all()
    assert r["z_current"].value == pytest.approx((-5 + raw * 10 / 65535) * 100)
    assert r["z_current"].unit == "A"
    assert r["spindle_speed"].value == pytest.approx(1234 * 0.5 + 3.0)


def test_neighbouring_registers_are_read_in_one_request_and_far_ones_apart(served):
    dev = ServedDevice(holding={a: a for a in range(300)}, coils={16: True, 18: True})
    srv = served({1: dev})
    near = {f"h{a}": {"device": "d", "function": "holding_register", "address": a} for a in (0, 1, 2, 5, 9)}
    far = {"h200": {"device": "d", "function": "holding_register", "address": 200}}
    coils = {f"c{a}": {"device": "d", "function": "coil", "address": a} for a in (16, 17, 18)}
    io, _ = make_io(srv.port, {"d": {"device_id": 1, "max_gap_registers": 4}}, {**near, **far, **coils})
    served.ios.append(io)
    r = io.read_all()
    assert {n: r[n].value for n in near} == {f"h{a}": a for a in (0, 1, 2, 5, 9)}
    assert r["h200"].value == 200
    assert [r[f"c{a}"].value for a in (16, 17, 18)] == [True, False, True]
    # one block 0..9 (gaps of 2 and 3 <= 4), one for 200, one for the three coils
    assert dev.requests == 3
    assert io.requests_sent["d"] == 3


def test_block_size_limit_splits_a_long_run(served):
    dev = ServedDevice(holding={a: a for a in range(20)})
    srv = served({1: dev})
    sigs = {f"h{a}": {"device": "d", "function": "holding_register", "address": a} for a in range(20)}
    io, _ = make_io(srv.port, {"d": {"device_id": 1, "max_block_registers": 8}}, sigs)
    served.ios.append(io)
    assert all(r.ok for r in io.read_all().values())
    assert dev.requests == 3  # 8 + 8 + 4


def test_a_merged_read_refused_over_a_gap_falls_back_to_single_reads(served):
    dev = ServedDevice(holding={0: 7, 4: 9}, invalid={("h", 2)})
    srv = served({1: dev})
    sigs = {
        "a": {"device": "d", "function": "holding_register", "address": 0},
        "b": {"device": "d", "function": "holding_register", "address": 4},
    }
    io, clock = make_io(srv.port, {"d": {"device_id": 1}}, sigs)
    served.ios.append(io)
    r = io.read_all()
    assert (r["a"].value, r["b"].value) == (7, 9)
    assert dev.requests == 3  # the refused block, then each alone
    clock.advance(1.0)
    io.read_all()
    assert dev.requests == 5  # learned: no more gap-spanning reads on this device


def test_never_read_signal_is_unknown_not_a_cached_value(served):
    srv = served({1: ServedDevice(holding={0: 5})})
    io, _ = make_io(srv.port, {"d": {"device_id": 1}}, {"a": {"device": "d", "function": "holding_register", "address": 0}})
    served.ios.append(io)
    r = io.last()["a"]
    assert r.quality is Quality.unknown and r.value is None


def test_exception_response_gives_exception_quality_with_the_code(served):
    srv = served({1: ServedDevice(holding={0: 5}, exception_code=4)})
    io, _ = make_io(srv.port, {"d": {"device_id": 1}}, {"a": {"device": "d", "function": "holding_register", "address": 0}})
    served.ios.append(io)
    r = io.read_all()["a"]
    assert r.quality is Quality.exception and r.value is None
    assert "exception 4 (device failure)" in r.detail


def test_reply_with_fewer_registers_than_asked_is_short_reply(served):
    srv = served({1: ServedDevice(holding={0: 1, 1: 2}, short_reply=True)})
    io, _ = make_io(srv.port, {"d": {"device_id": 1}}, {"a": {"device": "d", "function": "holding_register", "address": 0, "data_type": "uint32"}})
    served.ios.append(io)
    r = io.read_all()["a"]
    assert r.quality is Quality.short_reply and r.value is None
    assert "1 of 2 registers" in r.detail


def test_value_outside_valid_range_and_nan_are_out_of_range(served):
    dev = ServedDevice(holding={0: 900, 2: 0x7FC0, 3: 0})
    srv = served({1: dev})
    io, _ = make_io(
        srv.port,
        {"d": {"device_id": 1}},
        {
            "speed": {"device": "d", "function": "holding_register", "address": 0, "valid_max": 500.0},
            "nan": {"device": "d", "function": "holding_register", "address": 2, "data_type": "float32"},
        },
    )
    served.ios.append(io)
    r = io.read_all()
    assert r["speed"].quality is Quality.out_of_range
    assert r["speed"].value == 900  # shown for commissioning, never good
    assert "above valid_max 500" in r["speed"].detail
    assert r["nan"].quality is Quality.out_of_range and r["nan"].value is None


def test_thermocouple_burn_out_flag_is_open_circuit(served):
    # ADAM-6018 type K: 0..65535 over 0..1370 C; coils 120-127 flag a burn-out per channel
    dev = ServedDevice(holding={0: 1196, 1: 65535}, coils={121: True})  # 1196 counts = 25.0 C
    srv = served({1: dev})
    io, _ = make_io(
        srv.port,
        {"tc": {"device_id": 1, "profile": "adam-6018"}},
        {
            "temp_ta": {"device": "tc", "group": "tc", "channel": 0},
            "temp_tb": {"device": "tc", "group": "tc", "channel": 1},
        },
    )
    served.ios.append(io)
    r = io.read_all()
    assert r["temp_ta"].quality is Quality.good
    assert r["temp_ta"].value == pytest.approx(1196 * 1370 / 65535)
    assert r["temp_ta"].unit == "C"
    assert r["temp_tb"].quality is Quality.open_circuit and r["temp_tb"].value is None
    assert r["temp_tb"].detail == "burn-out flag (coil 121 = 1)"
    # the value and its flag come in the same poll: one request per table
    assert dev.requests == 2


def test_a_thermocouple_whose_burn_out_flag_cannot_be_read_is_not_good(served):
    dev = ServedDevice(holding={0: 1196}, invalid={("c", 120)})
    srv = served({1: dev})
    io, _ = make_io(
        srv.port,
        {"tc": {"device_id": 1, "profile": "adam-6018"}},
        {"temp_ta": {"device": "tc", "group": "tc", "channel": 0}},
    )
    served.ios.append(io)
    r = io.read_all()["temp_ta"]
    assert r.quality is Quality.exception and r.value is None
    assert r.detail.startswith("status coil 120 unreadable: exception 2 (illegal data address)")


def test_nothing_listening_is_not_connected():
    io, _ = make_io(free_port(), {"d": {"device_id": 1}}, {"a": {"device": "d", "function": "coil", "address": 0}}, connect_timeout_s=0.2)
    try:
        r = io.read_all()["a"]
    finally:
        io.close()
        io.close()  # idempotent
    assert r.quality is Quality.not_connected and r.value is None


def test_good_value_not_refreshed_for_three_poll_periods_is_stale(served):
    srv = served({1: ServedDevice(holding={0: 42})})
    io, clock = make_io(
        srv.port, {"d": {"device_id": 1}}, {"a": {"device": "d", "function": "holding_register", "address": 0, "poll_period_s": 1.0}}
    )
    served.ios.append(io)
    first = io.read_all()["a"]
    assert first.ok
    clock.advance(2.5)
    assert io.last()["a"].quality is Quality.good
    clock.advance(1.0)
    stale = io.last()["a"]
    assert stale.quality is Quality.stale
    assert stale.value == 42 and stale.timestamp == first.timestamp  # old value, old time


def test_poll_period_is_honoured_and_force_reads_now(served):
    dev = ServedDevice(holding={0: 1})
    srv = served({1: dev})
    io, clock = make_io(srv.port, {"d": {"device_id": 1}}, {"a": {"device": "d", "function": "holding_register", "address": 0, "poll_period_s": 5.0}})
    served.ios.append(io)
    io.read_all()
    dev.holding[0] = 2
    clock.advance(1.0)
    r = io.read_all()["a"]
    assert r.value == 1 and dev.requests == 1  # not due: the last reading, its own timestamp
    assert io.read_all(force=True)["a"].value == 2


def test_reconnects_after_the_server_restarts(served):
    dev = ServedDevice(holding={0: 11})
    srv = served({1: dev})
    io, clock = make_io(srv.port, {"d": {"device_id": 1}}, {"a": {"device": "d", "function": "holding_register", "address": 0}}, backoff_initial_s=0.5)
    served.ios.append(io)
    assert io.read_all()["a"].value == 11
    srv.stop()
    clock.advance(1.0)
    down = io.read_all()["a"]
    assert down.quality in (Quality.not_connected, Quality.timeout) and down.value is None
    dev.holding[0] = 12
    served({1: dev}, port=srv.port)
    clock.advance(0.1)
    # still inside the backoff: not asked, says so, shows no old value
    assert io.read_all()["a"].value is None
    clock.advance(60.0)
    back = io.read_all()["a"]
    assert back.quality is Quality.good and back.value == 12


def test_silent_device_on_a_shared_bus_does_not_stall_the_others(served):
    good, dead = ServedDevice(holding={0: 5}), ServedDevice(silent=True)
    srv = served({1: good, 9: dead})
    io, clock = make_io(
        srv.port,
        {"ok": {"device_id": 1}, "dead": {"device_id": 9}},
        {
            "z_current": {"device": "ok", "function": "holding_register", "address": 0, "poll_period_s": 0.5},
            "temp_ta": {"device": "dead", "function": "holding_register", "address": 0, "poll_period_s": 0.5},
        },
        backoff_initial_s=2.0,
        backoff_max_s=8.0,
    )
    served.ios.append(io)
    r = io.read_all()
    assert r["z_current"].ok and r["temp_ta"].quality is Quality.timeout
    assert dead.requests == 1
    # backing off (2 s +-25 %): the dead device is not asked, the good one every poll
    for _ in range(2):
        clock.advance(0.5)
        r = io.read_all()
        assert r["z_current"].ok
        assert r["temp_ta"].quality is Quality.timeout and r["temp_ta"].value is None
    assert dead.requests == 1
    assert good.requests == 3
    clock.advance(2.0)  # past the backoff: asked once more, then a longer backoff
    io.read_all()
    assert dead.requests == 2
    clock.advance(2.6)  # second backoff is 4 s +-25 %: not asked yet
    io.read_all()
    assert dead.requests == 2
    dead.silent = False
    dead.holding[0] = 3
    clock.advance(3.0)
    r = io.read_all()
    assert r["temp_ta"].ok and r["temp_ta"].value == 3


def test_retries_repeat_a_timed_out_request(served):
    dead = ServedDevice(silent=True)
    srv = served({1: dead})
    io, _ = make_io(srv.port, {"d": {"device_id": 1, "retries": 2, "timeout_s": 0.1}}, {"a": {"device": "d", "function": "coil", "address": 0}})
    served.ios.append(io)
    r = io.read_all()["a"]
    assert r.quality is Quality.timeout and "3 attempts" in r.detail
    assert dead.requests == 3


def test_write_coil_is_read_back(served):
    dev = ServedDevice()
    srv = served({1: dev})
    io, _ = make_io(srv.port, {"relay": {"device_id": 1, "profile": "adam-6060"}}, {"pump_relay": {"device": "relay", "group": "relay", "channel": 0}})
    served.ios.append(io)
    on = io.write_coil("pump_relay", True)
    assert on.ok and on.value is True and dev.coils[16] is True
    off = io.write_coil("pump_relay", False)
    assert off.ok and off.value is False and dev.coils[16] is False


def test_write_coil_whose_read_back_differs_is_not_good(served):
    dev = ServedDevice(read_only={("c", 16)})
    srv = served({1: dev})
    io, _ = make_io(srv.port, {"relay": {"device_id": 1, "profile": "adam-6060"}}, {"pump_relay": {"device": "relay", "group": "relay", "channel": 0}})
    served.ios.append(io)
    r = io.write_coil("pump_relay", True)
    assert r.quality is not Quality.good and r.value is None
    assert "read-back shows OFF after writing ON" in r.detail


def test_wago_relay_is_read_back_from_the_output_image_at_0x200(served):
    dev = ServedDevice()
    srv = served({1: dev})
    io, _ = make_io(srv.port, {"node": {"device_id": 1, "profile": "wago-750-352-lube"}}, {"pump_relay": {"device": "node", "group": "relay", "channel": 1}})
    served.ios.append(io)
    assert not io.write_coil("pump_relay", True).ok  # 513 not mirrored: read-back says OFF
    assert dev.coils[1] is True
    dev.coils[513] = True  # what the coupler's output image shows
    assert io.write_coil("pump_relay", True).ok


def test_write_to_an_input_and_unknown_names_are_refused(served):
    srv = served({1: ServedDevice()})
    io, _ = make_io(srv.port, {"d": {"device_id": 1}}, {"a": {"device": "d", "function": "discrete_input", "address": 0}})
    served.ios.append(io)
    with pytest.raises(InputError, match="signal a is not a coil output"):
        io.write_coil("a", True)
    with pytest.raises(InputError, match="no signal 'nope'"):
        io.read(["nope"])


def test_arm_watchdog_writes_time_mask_then_a_new_trigger_and_fails_unless_the_status_shows_running(served):
    # pymodbus's plain server keeps WD_RUNNING at 0: the coupler's behaviour is the
    # simulator's (test_io_profiles_sim); here, what is written and what is checked
    dev = ServedDevice()
    srv = served({1: dev, 2: ServedDevice()})
    io, _ = make_io(
        srv.port,
        {"node": {"device_id": 1, "profile": "wago-750-352-lube", "watchdog_timeout_s": 5.0}, "adam": {"device_id": 2, "profile": "adam-6060"}},
        {
            "pump_relay": {"device": "node", "group": "relay", "channel": 0},
            "alarm_output": {"device": "adam", "group": "relay", "channel": 0},
        },
    )
    served.ios.append(io)
    reports = {r.device: r for r in io.arm_watchdog()}
    assert reports["node"].status == "failed", reports["node"]
    assert (dev.holding[4096], dev.holding[4097]) == (50, 0x0020)
    assert dev.holding[4099] not in (0, None)  # the trigger is what starts it
    assert 4103 not in dev.holding  # WD_RESTART is no way to start it
    assert reports["node"].detail == (
        "watchdog status register 4102 reads 0, expected 1 (running) after writing "
        "register 4096, then register 4097, then the trigger register 4099"
    )
    assert reports["adam"].status == "manual" and "ADAM.NET" in reports["adam"].detail


def test_arm_watchdog_reports_a_register_that_does_not_take_the_value(served):
    dev = ServedDevice(read_only={("h", 4096)})
    srv = served({1: dev})
    io, _ = make_io(srv.port, {"node": {"device_id": 1, "profile": "wago-750-352-lube"}}, {"pump_relay": {"device": "node", "group": "relay", "channel": 0}})
    served.ios.append(io)
    (report,) = io.arm_watchdog()
    assert report.status == "failed"
    assert report.detail == "watchdog time: register 4096 reads 0 after writing 100"


def test_arm_watchdog_refuses_a_timeout_shorter_than_three_polls(served):
    srv = served({1: ServedDevice(holding={4102: 1})})
    io, _ = make_io(
        srv.port,
        {"node": {"device_id": 1, "profile": "wago-750-352-lube", "watchdog_timeout_s": 2.0}},
        {"pump_relay": {"device": "node", "group": "relay", "channel": 0, "poll_period_s": 1.0}},
    )
    served.ios.append(io)
    (report,) = io.arm_watchdog()
    assert report.status == "failed" and "shorter than 3 poll periods" in report.detail


def test_waveform_block_is_read_in_one_request_as_samples_and_conditioned_above_io_to_p2p(served):
    import math

    # 100 samples of a 50 Hz phase current, 2.45 A peak-to-peak, in mA counts, with 400 Hz noise
    counts = [
        round(1225 * math.sin(2 * math.pi * 50 * i / 1000 + 0.7) + 150 * math.sin(2 * math.pi * 400 * i / 1000))
        for i in range(100)
    ]
    dev = ServedDevice(input={i: c & 0xFFFF for i, c in enumerate(counts)})
    srv = served({1: dev})
    io, _ = make_io(
        srv.port,
        {"daq": {"device_id": 1}},
        {
            "z_current": {
                "device": "daq",
                "function": "input_register",
                "address": 0,
                "data_type": "int16",
                "scale": 0.001,
                "unit": "A",
                "waveform": {"samples": 100, "sample_rate_hz": 1000, "lowpass_hz": 150, "window_s": 0.05},
            }
        },
    )
    served.ios.append(io)
    r = io.read_all()["z_current"]
    # io decodes and scales the block; it does not condition it
    assert r.ok and r.value is None and r.samples is not None and len(r.samples) == 100
    assert dev.requests == 1  # the whole buffer in one request
    from guidelube.inputs import ConditionedIO

    p2p = ConditionedIO(io).last()["z_current"]
    assert p2p.ok and p2p.samples is None and p2p.value == pytest.approx(2.45, rel=0.03)


def test_waveform_that_does_not_fit_one_request_is_refused():
    from guidelube.errors import ConfigError

    with pytest.raises(ConfigError, match="100 samples of float32 are 200 registers: one request reads at most 125"):
        parse_config(
            {
                "io": {
                    "buses": {"b": {"type": "tcp", "host": "h"}},
                    "devices": {"d": {"bus": "b"}},
                    "signals": {
                        "z": {"device": "d", "function": "input_register", "address": 0, "data_type": "float32", "waveform": {"samples": 100}}
                    },
                }
            }
        )


def test_arm_watchdog_after_a_restart_accepts_one_already_running_with_our_time(served):
    # a running WAGO watchdog refuses changes to its mask: writes would fail
    dev = ServedDevice(holding={4102: 1, 4096: 100, 4097: 0x0020, 4099: 7},
                       read_only={("h", 4097), ("h", 4096)})
    srv = served({1: dev})
    io, _ = make_io(srv.port, {"node": {"device_id": 1, "profile": "wago-750-352-lube"}}, {"pump_relay": {"device": "node", "group": "relay", "channel": 0}})
    served.ios.append(io)
    (report,) = io.arm_watchdog()
    assert report.status == "armed" and "already running with timeout 10 s" in report.detail
    assert dev.holding[4099] not in (0, 7)  # kept alive by a new trigger value, not the old


def test_an_off_write_goes_between_a_silent_devices_retries_not_after_them(served):
    """Finding 3 of issue 9: the bus lock was held across all retries of a silent device,
    so switching the pump OFF waited for the whole poll. The write now goes in between two
    requests of the read: it is done while the read still has retries to go."""
    import threading

    relay, dead = ServedDevice(coils={16: True}), ServedDevice(silent=True)
    srv = served({1: relay, 9: dead})
    io, _ = make_io(
        srv.port,
        {"relay": {"device_id": 1, "profile": "adam-6060"},
         "dead": {"device_id": 9, "retries": 5, "timeout_s": 0.3}},
        {"pump_relay": {"device": "relay", "group": "relay", "channel": 0},
         "temp_ta": {"device": "dead", "function": "holding_register", "address": 0}},
    )
    served.ios.append(io)
    io.open()
    result: dict[str, object] = {}
    reader = threading.Thread(target=lambda: result.update(io.read(["temp_ta"])))
    reader.start()
    try:
        while dead.requests < 1:  # the read is on the wire, holding the bus
            threading.Event().wait(0.005)
        off = io.write_coil("pump_relay", False)
        retries_left = reader.is_alive()
        dead_requests_at_write = dead.requests
    finally:
        reader.join(timeout=10)
    assert off.ok and relay.coils[16] is False
    assert retries_left and dead_requests_at_write < 6
    assert result["temp_ta"].quality is Quality.timeout and dead.requests == 6


@pytest.mark.parametrize("step_s", [-3600.0, 3600.0])
def test_staleness_is_measured_on_the_monotonic_clock_not_the_wall(served, step_s):
    """Issue 9, finding 2: after a step back of the wall clock an old good value must not
    look fresh for an hour; after a step forward a fresh one must not look stale."""
    dev = ServedDevice(holding={0: 7})
    srv = served({1: dev})
    io, clock = make_io(srv.port, {"d": {"device_id": 1}}, {
        "a": {"device": "d", "function": "holding_register", "address": 0,
              "poll_period_s": 1.0}})
    served.ios.append(io)
    assert io.read_all()["a"].ok
    clock.step_wall(step_s)
    assert io.last(["a"])["a"].ok  # just read: fresh whatever the wall clock did
    clock.advance(3.5)  # more than 3 poll periods without a read
    assert io.last(["a"])["a"].quality is Quality.stale


def test_a_value_read_in_this_poll_is_not_stale_however_long_the_other_devices_took(served):
    """A reading refreshed by this read() is fresh, even when the poll of the devices after
    it took more than three poll periods (a device timing out, a loaded box on the demo's
    x100 clock): it was marked stale, 'not refreshed since', and the controller fell back
    to ordinary mode for a value just read."""
    srv = served({1: ServedDevice(holding={0: 42}), 2: ServedDevice(holding={0: 7})})
    io, clock = make_io(
        srv.port, {"d1": {"device_id": 1}, "d2": {"device_id": 2}},
        {"a": {"device": "d1", "function": "holding_register", "address": 0, "poll_period_s": 1.0},
         "b": {"device": "d2", "function": "holding_register", "address": 0, "poll_period_s": 1.0}},
    )
    served.ios.append(io)
    poll = io._poll_device

    def slow_poll(dev, sigs):  # each device's poll takes 3.5 poll periods of the clock
        poll(dev, sigs)
        clock.advance(3.5)

    io._poll_device = slow_poll
    got = io.read_all()
    assert got["a"].quality is Quality.good and got["a"].value == 42
    assert got["b"].quality is Quality.good and got["b"].value == 7
    # not refreshed since: stale as before
    io._poll_device = poll
    assert io.last()["a"].quality is Quality.stale


def test_an_e1240_channel_in_ai_mode_1_has_no_burn_out_status_and_fails_the_range_check(served):
    # mode 1 is 4-20 mA without burn-out detection: its AI status never says burn-out, so
    # the profile's 4-20mA range (read with that status) wants mode 4
    dev = ServedDevice(holding={24: 1, 25: 4})
    srv = served({1: dev})
    io, _ = make_io(
        srv.port, {"moxa": {"device_id": 1, "profile": "moxa-e1240"}},
        {"a": {"device": "moxa", "group": "ai", "channel": 0, "input_range": "4-20mA"},
         "b": {"device": "moxa", "group": "ai", "channel": 1, "input_range": "4-20mA"}},
    )
    served.ios.append(io)
    reports = {r.signal: r for r in io.check_ranges()}
    assert reports["a"].status == "wrong"
    assert reports["a"].detail == (
        "the module's channel is set to 0x01 (a range this profile has no name for), the "
        "config reads it as 4-20mA (code 0x04) (holding_register 24 = 0x01)")
    assert reports["b"].status == "ok"


def test_a_module_that_refuses_the_range_register_is_unreadable_and_its_values_stand(served):
    # the 40201 type-code row is the ADAM-4000 family's: an ADAM-6017 may refuse it
    srv = served({1: ServedDevice(invalid={("h", 200)}, holding={0: 40000})})
    io, _ = make_io(srv.port, {"adam": {"device_id": 1, "profile": "adam-6017"}},
                    {"a": {"device": "adam", "group": "ai", "channel": 0}})
    served.ios.append(io)
    (report,) = io.check_ranges()
    assert report.status == "unreadable" and "exception 2" in report.detail, report
    assert io.read_all(force=True)["a"].ok  # not confirmed is not a fault of the value
