"""Adapter behaviour around failures: errors logged once per change, RTU pacing asked for,
backoff growth and jitter bounds."""

from __future__ import annotations

import logging
import random

import pytest
from guidelube.clock import RealClock, SimulatedClock
from guidelube.config import parse_config
from guidelube.io.adapter import ModbusIO
from guidelube.io.bus import Backoff as _Backoff
from guidelube.io.quality import Quality
from io_support import ModbusTestServer, PtyBridge, ServedDevice


def tcp_io(port: int, **device) -> tuple[ModbusIO, SimulatedClock]:
    cfg = parse_config(
        {
            "io": {
                "buses": {"b": {"type": "tcp", "host": "127.0.0.1", "port": port, "backoff_initial_s": 1.0, "backoff_max_s": 4.0}},
                "devices": {"d": {"bus": "b", "device_id": 1, "timeout_s": 0.1, "retries": 0, **device}},
                "signals": {"a": {"device": "d", "function": "holding_register", "address": 0, "poll_period_s": 1.0}},
            }
        }
    )
    clock = SimulatedClock()
    return ModbusIO(cfg.io, clock, rng=random.Random(1), wire_clock=clock), clock


def test_a_repeating_timeout_is_logged_once_and_its_recovery_once(caplog):
    dev = ServedDevice(silent=True, holding={0: 4})
    with ModbusTestServer({1: dev}) as srv:
        io, clock = tcp_io(srv.port)
        try:
            with caplog.at_level(logging.INFO, logger="guidelube.io"):
                for _ in range(4):
                    assert io.read_all()["a"].quality is Quality.timeout
                    clock.advance(10.0)  # past any backoff: asked every time
                dev.silent = False
                for _ in range(3):
                    assert io.read_all()["a"].ok
                    clock.advance(10.0)
        finally:
            io.close()
    assert dev.requests == 7
    messages = [r.getMessage() for r in caplog.records if r.name == "guidelube.io"]
    assert len([m for m in messages if m.startswith("device d: no reply")]) == 1
    assert messages.count("device d: recovered") == 1


def test_backoff_runs_on_the_simulated_clock_the_adapter_is_given():
    """Finding 12 of issue 9: given only a SimulatedClock (as the controller's sim tests
    do), the silent device's backoff is counted on that clock, not in real seconds: every
    read 10 simulated seconds apart (past any backoff) asks the device, and its recovery is
    seen on the first read after it answers again."""
    dev = ServedDevice(silent=True, holding={0: 4})
    with ModbusTestServer({1: dev}) as srv:
        io, clock = tcp_io(srv.port)
        io = ModbusIO(io.config, clock, rng=random.Random(1))  # no wire_clock
        try:
            for _ in range(3):
                assert io.read_all()["a"].quality is Quality.timeout
                clock.advance(10.0)
            dev.silent = False
            assert io.read_all()["a"].ok
        finally:
            io.close()
    assert dev.requests == 4


class RecordingClock(RealClock):
    def __init__(self) -> None:
        self.sleeps: list[float] = []

    def sleep(self, seconds: float) -> None:
        self.sleeps.append(seconds)
        super().sleep(seconds)


def test_rtu_frames_are_separated_by_the_inter_frame_silence():
    bridge = PtyBridge()
    srv = ModbusTestServer({1: ServedDevice(holding={0: 1, 50: 2})}, serial_port=bridge.server_path, baudrate=9600).start()
    wire = RecordingClock()
    cfg = parse_config(
        {
            "io": {
                "buses": {"line": {"type": "rtu", "port": bridge.client_path, "baudrate": 9600, "inter_frame_s": 0.05}},
                "devices": {"d": {"bus": "line", "device_id": 1, "timeout_s": 0.5, "max_gap_registers": 0}},
                "signals": {
                    "a": {"device": "d", "function": "holding_register", "address": 0},
                    "b": {"device": "d", "function": "holding_register", "address": 50},
                },
            }
        }
    )
    io = ModbusIO(cfg.io, SimulatedClock(), wire_clock=wire)
    try:
        r = io.read_all()
    finally:
        io.close()
        srv.stop()
        bridge.close()
    assert r["a"].value == 1 and r["b"].value == 2
    # two requests back to back: the second waited for the rest of the 50 ms silence
    assert wire.sleeps and all(0 < s <= 0.05 for s in wire.sleeps)


def test_backoff_doubles_to_its_cap_with_bounded_jitter():
    b = _Backoff(0.5, 4.0, random.Random(7))
    waits = [b.failed(0.0) for _ in range(6)]
    nominal = [0.5, 1.0, 2.0, 4.0, 4.0, 4.0]
    for w, n in zip(waits, nominal, strict=True):
        assert 0.75 * n <= w <= 1.25 * n
    assert len({round(w / n, 6) for w, n in zip(waits, nominal, strict=True)}) > 1  # jittered
    b.succeeded()
    assert not b.waiting(0.0)
    assert 0.375 <= b.failed(0.0) <= 0.625


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_two_boxes_do_not_retry_in_step(seed):
    a = _Backoff(1.0, 30.0, random.Random(seed))
    b = _Backoff(1.0, 30.0, random.Random(seed + 100))
    assert [a.failed(0) for _ in range(5)] != [b.failed(0) for _ in range(5)]


def test_a_repeating_exception_reply_is_logged_once_per_change(caplog):
    dev = ServedDevice(holding={0: 4}, exception_code=2)
    with ModbusTestServer({1: dev}) as srv:
        io, clock = tcp_io(srv.port)
        try:
            with caplog.at_level(logging.INFO, logger="guidelube.io"):
                for code in (2, 2, 2, 4, 4):
                    dev.exception_code = code
                    assert io.read_all()["a"].quality is Quality.exception
                    clock.advance(1.0)
                dev.exception_code = None
                assert io.read_all()["a"].ok
        finally:
            io.close()
    messages = [r.getMessage() for r in caplog.records if r.name == "guidelube.io"]
    assert [m for m in messages if m.startswith("signal a")] == [
        "signal a: exception 2 (illegal data address) reading holding_register 0+1 of device d",
        "signal a: exception 4 (device failure) reading holding_register 0+1 of device d",
        "signal a: recovered",
    ]
