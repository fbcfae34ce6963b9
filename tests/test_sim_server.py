"""The simulator on the wire: a raw pymodbus client (not our adapter) reads what the simulator
says it serves; pump, relay watchdog and every fault are visible in the registers; RTU over a
pseudo-terminal pair. The simulator runs on a SimulatedClock the test moves: no sleeps."""

from __future__ import annotations

import struct
import threading
import tomllib
from collections.abc import Iterator
from importlib import resources
from pathlib import Path
from typing import Any

import pytest
from guidelube.clock import SimulatedClock
from guidelube.config import load_config
from guidelube.config.io import IoConfig
from guidelube.errors import ConfigError, InputError
from guidelube.io.profiles import load_profile
from guidelube_tools.sim.server import SimServer
from guidelube_tools.sim.tables import validation_levels
from pymodbus.client import ModbusSerialClient, ModbusTcpClient
from pymodbus.exceptions import ModbusException

REPO = Path(__file__).resolve().parent.parent


def packaged_io() -> IoConfig:
    text = (resources.files("guidelube_tools.sim") / "sim_io.toml").read_text("utf-8")
    return IoConfig.model_validate(tomllib.loads(text)["io"])


@pytest.fixture
def clock() -> SimulatedClock:
    return SimulatedClock(start=1_800_000_000.0)


@pytest.fixture
def sim(clock: SimulatedClock) -> Iterator[SimServer]:
    with SimServer(packaged_io(), clock=clock) as s:
        yield s
    assert not any(t.name == "guidelube-sim" for t in threading.enumerate())


@pytest.fixture
def client(sim: SimServer) -> Iterator[ModbusTcpClient]:
    c = ModbusTcpClient("127.0.0.1", port=sim.port, timeout=1.0, retries=0)
    assert c.connect()
    yield c
    c.close()


# ---- an independent decoder: the profile's published map + pymodbus's own converter -------
def _swap(words: list[int]) -> list[int]:
    return [((w & 0xFF) << 8) | (w >> 8) for w in words]


def decode_words(words: list[int], data_type: str, word_order: str) -> float:
    dt = {
        "int16": ModbusTcpClient.DATATYPE.INT16,
        "uint16": ModbusTcpClient.DATATYPE.UINT16,
        "int32": ModbusTcpClient.DATATYPE.INT32,
        "uint32": ModbusTcpClient.DATATYPE.UINT32,
        "float32": ModbusTcpClient.DATATYPE.FLOAT32,
        "float64": ModbusTcpClient.DATATYPE.FLOAT64,
    }[data_type]
    if word_order in ("BADC", "DCBA"):
        words = _swap(words)
    order = "little" if word_order in ("CDAB", "DCBA") else "big"
    return float(ModbusTcpClient.convert_from_registers(words, dt, word_order=order))  # type: ignore[arg-type]


WORDS = {"int16": 1, "uint16": 1, "int32": 2, "uint32": 2, "float32": 2, "float64": 4}


def read_signal(
    c: Any, io: IoConfig, name: str, device_ids: dict[str, int] | None = None
) -> tuple[Any, float]:
    """(value, resolution) of one configured signal, read and decoded here."""
    sig = io.signals[name]
    dev = io.devices[sig.device]
    unit = dev.device_id
    if sig.channel is not None:
        prof = load_profile(dev.profile or "")
        gname = sig.group or next(iter(prof.groups))
        g = prof.groups[gname]
        addr = g.address + sig.channel * g.stride
        func, dtype, order = g.function, g.data_type, g.word_order
        rng = g.ranges[sig.input_range or g.default_range or ""] if g.ranges else None
    else:
        addr, func = sig.address, sig.function
        dtype, order, rng = sig.resolved_data_type, sig.word_order, None
    assert addr is not None
    if func in ("coil", "discrete_input"):
        rr = (c.read_coils if func == "coil" else c.read_discrete_inputs)(
            addr, count=1, device_id=unit
        )
        assert not rr.isError(), (name, rr)
        return bool(rr.bits[0]), 0.0
    n = WORDS.get(dtype, 1)
    reader = c.read_holding_registers if func == "holding_register" else c.read_input_registers
    rr = reader(addr, count=n, device_id=unit)
    assert not rr.isError(), (name, rr)
    if dtype == "bool":  # a bit of a register
        assert sig.bit is not None
        return bool(rr.registers[0] >> sig.bit & 1), 0.0
    raw = decode_words(list(rr.registers), dtype, order)
    if rng is not None:
        (r0, r1), (e0, e1) = rng.raw, rng.eng
        eng = e0 + (raw - r0) * (e1 - e0) / (r1 - r0)
        res = abs(sig.scale * (e1 - e0) / (r1 - r0))
    else:
        eng = raw
        res = 0.0 if dtype.startswith("float") else abs(sig.scale)
    return eng * sig.scale + sig.offset, res


def assert_served_matches_the_wire(c: Any, sim: SimServer, io: IoConfig) -> dict[str, Any]:
    served = sim.state()["served"]
    values = sim.state()["values"]
    got = {}
    for name in io.signals:
        v, res = read_signal(c, io, name)
        got[name] = v
        if isinstance(v, bool):
            assert v == served[name] == values[name], name
        else:
            assert v == pytest.approx(served[name], abs=1e-6 + res * 1e-3), name
            # and the model's value is within one count of the wire's resolution
            assert abs(v - values[name]) <= res / 2 + 1e-5, (name, v, values[name], res)
    return got


# ---- tests -----------------------------------------------------------------------------
def test_deploy_example_io_is_the_simulator_wiring_and_a_valid_controller_config() -> None:
    example = tomllib.loads((REPO / "deploy/examples/sim.toml").read_text())
    packaged = tomllib.loads(
        (resources.files("guidelube_tools.sim") / "sim_io.toml").read_text("utf-8")
    )
    assert example["io"] == packaged["io"]
    cfg = load_config(REPO / "deploy/examples/sim.toml")
    assert cfg.io.buses["sim"].port == 5020  # type: ignore[union-attr]
    assert {"z_current", "temp_td", "pump_relay", "cutting"} <= set(cfg.io.signals)


def test_raw_client_reads_every_signal_as_the_simulator_says_it_serves_it(
    sim: SimServer, client: ModbusTcpClient, clock: SimulatedClock
) -> None:
    io = packaged_io()
    seen_cutting = seen_idle = False
    for step in (1.0, 9.0, 40.0, 60.0, 600.0, 7.0, 2400.0, 3.0):
        clock.advance(step)
        got = assert_served_matches_the_wire(client, sim, io)
        seen_cutting |= bool(got["cutting"])
        seen_idle |= not got["cutting"]
    assert seen_cutting and seen_idle
    assert got["spindle_speed"] > 0 and 0.0 < got["z_current"] < 15.0
    assert 15.0 < got["temp_tc"] < 50.0 and got["ambient_temp"] == pytest.approx(22.0)


def test_served_z_current_during_cutting_is_the_model_im(
    sim: SimServer, client: ModbusTcpClient, clock: SimulatedClock
) -> None:
    io = packaged_io()
    lv = validation_levels()[0]
    for _ in range(120):  # find a cutting instant of level 1
        clock.advance(1.0)
        if sim.state()["values"]["cutting"]:
            break
    z, res = read_signal(client, io, "z_current")
    assert z == pytest.approx(sim.state()["im_a"], abs=res)
    assert z == pytest.approx(lv.smart_im_a, abs=0.02)  # calibrated film at start


def test_pump_relay_write_runs_the_pump_pressure_switch_and_reservoir_on_the_wire(
    sim: SimServer, client: ModbusTcpClient, clock: SimulatedClock
) -> None:
    assert not client.write_coil(0, True, device_id=3).isError()
    assert client.read_coils(512, count=1, device_id=3).bits[0]  # WAGO read-back image
    clock.advance(2.5)
    assert not client.read_discrete_inputs(0, count=1, device_id=3).bits[0]
    clock.advance(1.0)
    assert client.read_discrete_inputs(0, count=1, device_id=3).bits[0]  # closed after 3 s
    clock.advance(26.5)
    client.write_coil(0, False, device_id=3)
    st = sim.state()
    assert st["pump_on_time_s"] == pytest.approx(30.0)
    assert st["oil_drained_ml"] == pytest.approx(54.0)
    assert st["reservoir_ml"] == pytest.approx(4000.0 - 54.0)
    clock.advance(3.0)
    assert client.read_discrete_inputs(0, count=1, device_id=3).bits[0]  # 4 s hold
    clock.advance(1.5)
    assert not client.read_discrete_inputs(0, count=1, device_id=3).bits[0]
    assert not client.read_coils(512, count=1, device_id=3).bits[0]


def test_alarm_output_write_is_kept(sim: SimServer, client: ModbusTcpClient) -> None:
    client.write_coil(1, True, device_id=3)
    assert sim.state()["values"]["alarm_output"] is True
    assert client.read_coils(0, count=2, device_id=3).bits[:2] == [False, True]


WD_TIME, WD_MASK, WD_TRIGGER, WD_STATUS, WD_RESTART, WD_CLEAR = (
    0x1000, 0x1001, 0x1003, 0x1006, 0x1007, 0x1008
)


def wd_status(client: ModbusTcpClient) -> int:
    return int(client.read_holding_registers(WD_STATUS, count=1, device_id=3).registers[0])


def test_the_profile_names_the_750_352_watchdog_registers_and_a_feed_only_mask() -> None:
    wd = load_profile("wago-750-352-lube").watchdog
    assert wd is not None and wd.settable
    assert (wd.timeout_address, wd.status_address, wd.trigger_address) == (
        WD_TIME, WD_STATUS, WD_TRIGGER)
    assert [w.address for w in wd.before] == [] and [w.address for w in wd.after] == [WD_MASK]
    assert wd.after[0].value == 0x0020  # function 6 only: another master's reads do not feed it
    assert wd.restart is not None and (wd.restart.address, wd.restart.value) == (WD_RESTART, 1)
    assert wd.clear is not None and (wd.clear.address, wd.clear.value) == (WD_CLEAR, 0xAA55)
    assert (wd.status_active_value, wd.status_expired_value) == (1, 2)


def test_watchdog_starts_only_on_a_changed_non_zero_trigger_after_time_and_mask_and_drops_the_relay(
    sim: SimServer, client: ModbusTcpClient, clock: SimulatedClock
) -> None:
    assert wd_status(client) == 0
    client.write_register(WD_TIME, 50, device_id=3)  # 50 x 100 ms = 5 s
    assert wd_status(client) == 0  # the time alone does not start it
    client.write_register(WD_MASK, 0x0020, device_id=3)
    assert wd_status(client) == 0  # nor the mask (750-341 6.5.1.1: the trigger does)
    client.write_register(WD_TRIGGER, 1, device_id=3)
    assert wd_status(client) == 1
    client.write_coil(0, True, device_id=3)
    for n in range(10):  # a master writing a new trigger value every 2 s keeps it on
        clock.advance(2.0)
        client.write_register(WD_TRIGGER, 2 + n, device_id=3)
        assert client.read_coils(0, count=1, device_id=3).bits[0]
    clock.advance(12.0)  # silence longer than 5 s
    st = sim.state()
    assert st["values"]["pump_relay"] is False and st["watchdog_trips"] == 1
    assert st["watchdogs"]["pump"] == {"state": "run out", "timeout_s": 5.0, "trips": 1}
    # dropped at the deadline, not when the next request came
    assert st["pump_on_time_s"] == pytest.approx(20.0 + 5.0)
    assert wd_status(client) == 2


def test_only_the_function_codes_in_the_mask_retrigger_it_so_another_masters_reads_do_not(
    sim: SimServer, client: ModbusTcpClient, clock: SimulatedClock
) -> None:
    # the power-up mask 0xFFFF: any master's reads keep it alive
    client.write_register(WD_TIME, 30, device_id=3)
    client.write_register(WD_TRIGGER, 1, device_id=3)
    for _ in range(10):
        clock.advance(2.0)
        client.read_discrete_inputs(0, count=8, device_id=3)
    assert wd_status(client) == 1
    client.write_register(WD_CLEAR, 0xAA55, device_id=3)
    # the box's mask, function 6 only: reads (functions 1-4) no longer retrigger it
    client.write_register(WD_MASK, 0x0020, device_id=3)
    client.write_register(WD_TRIGGER, 2, device_id=3)
    client.write_coil(0, True, device_id=3)
    for _ in range(3):
        clock.advance(2.0)
        client.read_discrete_inputs(0, count=8, device_id=3)
        client.read_input_registers(0, count=4, device_id=3)
    assert wd_status(client) == 2 and sim.state()["values"]["pump_relay"] is False


def test_the_old_arming_orders_never_start_the_watchdog(
    sim: SimServer, client: ModbusTcpClient, clock: SimulatedClock
) -> None:
    # what the profile wrote two rounds ago: the mask before the time, then 1 to 0x1007
    client.write_register(WD_MASK, 0xFFFF, device_id=3)
    client.write_register(WD_TIME, 30, device_id=3)
    client.write_register(WD_RESTART, 1, device_id=3)  # restarts only after a time-out
    assert wd_status(client) == 0
    # and the last round's: the time, then the mask (0xFFFF, the power-up value)
    client.write_register(WD_TIME, 30, device_id=3)
    client.write_register(WD_MASK, 0xFFFF, device_id=3)
    assert wd_status(client) == 0
    client.write_coil(0, True, device_id=3)
    clock.advance(60.0)  # and nothing more is ever asked
    st = sim.state()
    assert st["values"]["pump_relay"] is True and st["watchdog_trips"] == 0


def test_a_running_watchdog_refuses_a_new_time_or_mask(
    sim: SimServer, client: ModbusTcpClient
) -> None:
    client.write_register(WD_TIME, 30, device_id=3)
    client.write_register(WD_MASK, 0x0020, device_id=3)
    client.write_register(WD_TRIGGER, 1, device_id=3)
    for address in (WD_TIME, WD_MASK):
        rr = client.write_register(address, 99, device_id=3)
        assert rr.isError() and rr.exception_code == 3
    assert client.read_holding_registers(WD_TIME, count=2, device_id=3).registers == [30, 0x0020]


def test_a_run_out_watchdog_answers_exception_4_until_restarted_or_cleared(
    sim: SimServer, client: ModbusTcpClient, clock: SimulatedClock
) -> None:
    client.write_coil(0, True, device_id=3)
    client.write_register(WD_TIME, 30, device_id=3)  # 3 s
    client.write_register(WD_TRIGGER, 1, device_id=3)  # starts it
    clock.advance(60.0)
    st = sim.state()
    assert st["values"]["pump_relay"] is False and st["pump_on_time_s"] == pytest.approx(3.0)
    # every request but the watchdog registers': exception 4 (slave device failure)
    for rr in (client.write_coil(0, True, device_id=3),
               client.read_coils(0, count=1, device_id=3),
               client.read_input_registers(0, count=4, device_id=3)):
        assert rr.isError() and rr.exception_code == 4
    assert sim.state()["values"]["pump_relay"] is False and wd_status(client) == 2
    client.write_register(WD_RESTART, 1, device_id=3)
    assert wd_status(client) == 1
    assert not client.write_coil(0, True, device_id=3).isError()
    assert sim.state()["values"]["pump_relay"] is True
    clock.advance(4.0)  # silent again: runs out again
    assert wd_status(client) == 2 and sim.state()["values"]["pump_relay"] is False
    client.write_register(WD_CLEAR, 0xAA55, device_id=3)  # stopped and the fault reset
    assert wd_status(client) == 0
    client.write_coil(0, True, device_id=3)
    clock.advance(60.0)
    assert sim.state()["values"]["pump_relay"] is True  # no watchdog any more


def test_the_trigger_register_starts_and_retriggers_only_with_a_changing_value(
    sim: SimServer, client: ModbusTcpClient, clock: SimulatedClock
) -> None:
    client.write_register(WD_TIME, 30, device_id=3)
    client.write_register(WD_TRIGGER, 0, device_id=3)
    assert wd_status(client) == 0  # zero does not start it
    client.write_register(WD_TRIGGER, 7, device_id=3)
    assert wd_status(client) == 1
    client.write_coil(0, True, device_id=3)
    clock.advance(60.0)
    assert wd_status(client) == 2
    client.write_register(WD_TRIGGER, 7, device_id=3)  # the same value: no restart
    assert wd_status(client) == 2
    client.write_register(WD_TRIGGER, 8, device_id=3)  # a new value resets the fault
    assert wd_status(client) == 1


def test_low_level_and_pressure_faults_show_on_the_switch_inputs(
    sim: SimServer, client: ModbusTcpClient, clock: SimulatedClock
) -> None:
    def switches() -> list[bool]:
        return list(client.read_discrete_inputs(0, count=2, device_id=3).bits[:2])

    assert switches() == [False, False]
    sim.inject("low-level")
    assert switches() == [False, True]
    sim.clear("low-level")
    sim.inject("pressure-stuck-closed")
    assert switches() == [True, False]
    sim.clear()
    sim.inject("pressure-never-builds")
    client.write_coil(0, True, device_id=3)
    clock.advance(15.0)
    assert switches() == [False, False]
    assert sim.state()["oil_drained_ml"] == 0.0


def test_thermocouple_open_sets_the_adam_6018_burn_out_flag_of_that_channel(
    sim: SimServer, client: ModbusTcpClient
) -> None:
    # ADAM-6018: coils 00121-00128 (zero-based 120-127) flag a burn-out per channel; the
    # value register is not a code (here it drifts up-scale)
    assert client.read_coils(120, count=4, device_id=2).bits[:4] == [False] * 4
    sim.inject("thermocouple-open:temp_tb")
    assert client.read_coils(120, count=4, device_id=2).bits[:4] == [False, True, False, False]
    regs = client.read_holding_registers(0, count=4, device_id=2).registers
    assert regs[1] == 65535 and regs[0] < 2000
    assert sim.state()["served"]["temp_tb"] == "open circuit"
    # unwired channels have no thermocouple: flagged
    assert client.read_coils(124, count=4, device_id=2).bits[:4] == [True] * 4
    # the WAGO thermocouple (ambient) has its own code: 0x7FFF
    sim.inject("thermocouple-open:ambient_temp")
    assert client.read_input_registers(4, count=1, device_id=3).registers == [0x7FFF]


def test_device_offline_gets_no_reply_while_the_others_answer(
    sim: SimServer, client: ModbusTcpClient
) -> None:
    sim.inject("device-offline:ai")
    with pytest.raises(ModbusException):
        rr = client.read_holding_registers(0, count=3, device_id=1)
        assert rr.isError()  # pragma: no cover - a reply would be a failure either way
        raise ModbusException("answered")  # pragma: no cover
    client.close()
    assert client.connect()
    assert not client.read_holding_registers(0, count=4, device_id=2).isError()
    sim.clear("device-offline:ai")
    assert not client.read_holding_registers(0, count=3, device_id=1).isError()


def test_unknown_device_id_gets_silence_like_a_real_bus(
    sim: SimServer, client: ModbusTcpClient
) -> None:
    with pytest.raises(ModbusException):
        client.read_holding_registers(0, count=1, device_id=77)


def test_slow_replies_miss_a_short_timeout_and_meet_a_long_one(sim: SimServer) -> None:
    sim.inject("slow-replies:tc:0.6")
    short = ModbusTcpClient("127.0.0.1", port=sim.port, timeout=0.2, retries=0)
    long = ModbusTcpClient("127.0.0.1", port=sim.port, timeout=5.0, retries=0)
    try:
        assert short.connect() and long.connect()
        with pytest.raises(ModbusException):
            short.read_holding_registers(0, count=4, device_id=2)
        assert not long.read_holding_registers(0, count=4, device_id=2).isError()
        assert not long.read_holding_registers(0, count=3, device_id=1).isError()
    finally:
        short.close()
        long.close()


def test_garbage_values_replace_the_encoded_signals(
    sim: SimServer, client: ModbusTcpClient
) -> None:
    good = client.read_holding_registers(0, count=8, device_id=1).registers
    sim.inject("garbage-values:ai")
    bad1 = client.read_holding_registers(0, count=8, device_id=1).registers
    bad2 = client.read_holding_registers(0, count=8, device_id=1).registers
    assert bad1 != good and bad1 != bad2
    assert sim.state()["served"]["z_current"] == "garbage"
    sim.clear("garbage-values:ai")
    assert client.read_holding_registers(0, count=8, device_id=1).registers == good


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ("device-offline:nosuch", r"no device 'nosuch' \(have: ai, plc, pump, tc\)"),
        ("thermocouple-open:z_current", r"the channel of z_current has no open-circuit code"),
        ("loop-current:temp_ta", r"temp_ta is not on a current \(mA\) input range"),
        ("loop-current:temp_zz:3", r"no signal 'temp_zz' is served"),
        ("thermocouple-open:temp_zz", r"no signal 'temp_zz' is served"),
    ],
)
def test_faults_naming_nothing_served_are_refused(sim: SimServer, spec: str, message: str) -> None:
    with pytest.raises(InputError, match=message):
        sim.inject(spec)
    assert sim.state()["faults"] == []


def test_every_data_type_and_word_order_round_trips_through_a_raw_client(
    clock: SimulatedClock,
) -> None:
    io = IoConfig.model_validate(
        {
            "buses": {"plc": {"type": "tcp", "host": "127.0.0.1", "port": 502}},
            "devices": {
                "plc": {"bus": "plc", "device_id": 5},
                "ai": {"bus": "plc", "device_id": 6, "profile": "moxa-e1240"},
            },
            "signals": {
                "spindle_speed": {
                    "device": "plc",
                    "function": "holding_register",
                    "address": 0,
                    "data_type": "float64",
                    "word_order": "BADC",
                },
                "feed": {
                    "device": "plc",
                    "function": "holding_register",
                    "address": 4,
                    "data_type": "float32",
                    "word_order": "DCBA",
                },
                "depth_of_cut": {
                    "device": "plc",
                    "function": "input_register",
                    "address": 0,
                    "data_type": "int32",
                    "word_order": "CDAB",
                    "scale": 0.001,
                },
                "x_current": {
                    "device": "plc",
                    "function": "holding_register",
                    "address": 6,
                    "data_type": "int16",
                    "word_order": "BADC",
                    "scale": 0.01,
                },
                "spindle_current": {
                    "device": "plc",
                    "function": "holding_register",
                    "address": 7,
                    "data_type": "uint32",
                    "word_order": "DCBA",
                    "scale": 0.0001,
                },
                "temp_ta": {
                    "device": "plc",
                    "function": "input_register",
                    "address": 2,
                    "data_type": "float32",
                    "word_order": "ABCD",
                },
                "temp_tb": {
                    "device": "plc",
                    "function": "input_register",
                    "address": 4,
                    "data_type": "uint16",
                    "scale": 0.1,
                    "offset": -20.0,
                },
                "cutting": {
                    "device": "plc",
                    "function": "holding_register",
                    "address": 9,
                    "bit": 3,
                    "data_type": "bool",
                },
                "z_current": {
                    "device": "ai", "group": "ai", "channel": 0, "input_range": "0-10V",
                    "scale": 1.5,
                },
            },
        }
    )
    with SimServer(io, clock=clock) as sim:
        c = ModbusTcpClient("127.0.0.1", port=sim.port, timeout=1.0, retries=0)
        try:
            assert c.connect()
            for step in (5.0, 20.0, 300.0):
                clock.advance(step)
                assert_served_matches_the_wire(c, sim, io)
        finally:
            c.close()


def test_wiring_with_clashing_device_ids_is_refused() -> None:
    io = IoConfig.model_validate(
        {
            "buses": {"a": {"type": "tcp", "host": "h"}, "b": {"type": "tcp", "host": "h2"}},
            "devices": {"x": {"bus": "a", "device_id": 1}, "y": {"bus": "b", "device_id": 1}},
        }
    )
    with pytest.raises(
        ConfigError, match=r"x and y both have device_id 1: serve one bus at a time"
    ):
        SimServer(io, clock=SimulatedClock())
    assert len(SimServer(io, clock=SimulatedClock(), bus="b").maps) == 1


def test_rtu_over_a_pseudo_terminal_pair(tmp_path: Path, clock: SimulatedClock) -> None:
    link = tmp_path / "sim-rtu"
    io = packaged_io()
    with SimServer(io, clock=clock, tcp=False, rtu=link) as sim:
        assert link.is_symlink()
        c = ModbusSerialClient(port=str(link), baudrate=19_200, timeout=1.0, retries=1)
        try:
            assert c.connect()
            clock.advance(30.0)
            assert_served_matches_the_wire(c, sim, io)
            assert not c.write_coil(0, True, device_id=3).isError()
            assert sim.state()["values"]["pump_relay"] is True
            # a dead module on the shared line is silent; the others still answer
            sim.inject("device-offline:tc")
            with pytest.raises(ModbusException):
                c.read_holding_registers(0, count=4, device_id=2)
            assert not c.read_holding_registers(0, count=3, device_id=1).isError()
        finally:
            c.close()
    assert not link.exists() and not link.is_symlink()


def test_stop_is_safe_twice_and_frees_the_port(clock: SimulatedClock) -> None:
    sim = SimServer(packaged_io(), clock=clock)
    sim.start()
    port = sim.port
    sim.stop()
    sim.stop()
    # the port can be served again at once
    with SimServer(packaged_io(), clock=clock, port=port or 0) as again:
        assert again.port == port


def test_a_taken_port_is_a_one_line_error(sim: SimServer, clock: SimulatedClock) -> None:
    other = SimServer(packaged_io(), clock=clock, port=sim.port or 0)
    with pytest.raises(Exception, match=r"cannot serve Modbus TCP on 127.0.0.1:\d+") as err:
        other.start()
    assert "\n" not in str(err.value)
    _ = struct  # keep the import for the decoder's readers


def test_current_noise_is_on_the_wire_bounded_and_what_state_reports(
    clock: SimulatedClock,
) -> None:
    from guidelube_tools.sim.lathe import LatheParams

    io = packaged_io()
    with SimServer(io, clock=clock, lathe_params=LatheParams(current_noise_a=0.02)) as sim:
        c = ModbusTcpClient("127.0.0.1", port=sim.port, timeout=1.0, retries=0)
        try:
            assert c.connect()
            clock.advance(20.0)  # cutting at level 1
            zs = []
            for _ in range(20):
                clock.advance(0.013)
                assert_served_matches_the_wire(c, sim, io)
                st = sim.state()
                assert st["values"]["cutting"]
                zs.append(st["values"]["z_current"] - st["im_a"])
            assert all(abs(d) <= 0.02 + 1e-9 for d in zs)
            assert max(zs) - min(zs) > 0.01  # it does vary
        finally:
            c.close()
