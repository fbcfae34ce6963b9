"""Attacks on the last line (issue 22) with faults the issue did not name, against the
simulator's WAGO 750-352 emulation (sim/wago.py, from the manual's table) over loopback
Modbus: another master writing the trigger register, a time-out that rounds above the one
configured."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from guidelube.clock import SimulatedClock
from guidelube.config.io import IoConfig
from guidelube.inputs import ConditionedIO, open_inputs

pytest.importorskip("guidelube_tools.sim.server")
from guidelube_tools.sim.server import SimServer  # noqa: E402
from guidelube_tools.sim.wago import WD_TRIGGER  # noqa: E402 - the manual's 0x1003
from pymodbus.client import ModbusTcpClient  # noqa: E402

NODE_ID = 3


def _io(port: int, timeout_s: float) -> dict:
    return {
        "buses": {"sim": {"type": "tcp", "host": "127.0.0.1", "port": port}},
        "devices": {"node": {"bus": "sim", "device_id": NODE_ID,
                             "profile": "wago-750-352-lube", "watchdog_timeout_s": timeout_s}},
        "signals": {"pump_relay": {"device": "node", "group": "relay", "channel": 0},
                    "alarm_output": {"device": "node", "group": "relay", "channel": 1}},
    }


@pytest.fixture
def clock() -> SimulatedClock:
    return SimulatedClock(start=1_800_000_000.0)


def _open(clock: SimulatedClock, timeout_s: float) -> Iterator[tuple[SimServer, ConditionedIO]]:
    with SimServer(IoConfig.model_validate(_io(5020, timeout_s)), clock=clock) as sim:
        assert sim.port is not None
        io = open_inputs(IoConfig.model_validate(_io(sim.port, timeout_s)), clock)
        io.open()
        try:
            yield sim, io
        finally:
            io.close()


@pytest.fixture
def node(clock: SimulatedClock) -> Iterator[tuple[SimServer, ConditionedIO]]:
    yield from _open(clock, 5.0)


def test_another_master_writing_the_trigger_register_is_seen_and_the_watchdog_not_called_armed(
    node: tuple[SimServer, ConditionedIO], clock: SimulatedClock
) -> None:
    # an HMI or a second box feeding 0x1003 keeps the coupler's watchdog alive after the box
    # dies: the box cannot stop it, but it can see it (the register holds a value it did not
    # write) and must not report the last line as holding
    sim, io = node
    (report,) = io.arm_watchdog()
    assert report.status == "armed", report
    io.read_all(force=True)
    assert io.watchdog_status()["node"].armed
    other = ModbusTcpClient("127.0.0.1", port=sim.port)
    assert other.connect()
    try:
        assert not other.write_register(WD_TRIGGER, 0x7A7A, device_id=NODE_ID).isError()
    finally:
        other.close()
    clock.advance(1.0)
    io.read_all(force=True)
    status = io.watchdog_status()["node"]
    assert not status.armed, status
    assert "another Modbus master" in status.detail and str(WD_TRIGGER) in status.detail


def test_the_box_own_feeds_never_read_as_another_master(
    node: tuple[SimServer, ConditionedIO], clock: SimulatedClock
) -> None:
    _sim, io = node
    io.arm_watchdog()
    for _ in range(12):
        clock.advance(1.0)
        io.read_all(force=True)
        assert io.watchdog_status()["node"].armed, io.watchdog_status()["node"]


@pytest.mark.parametrize("timeout_s", [5.05, 2.99, 0.35])
def test_the_coupler_time_never_exceeds_the_configured_watchdog_timeout(
    clock: SimulatedClock, timeout_s: float
) -> None:
    # WD_TIME counts 100 ms: a time between two digits must round down, or a box that dies
    # with the pump ON leaves it ON past watchdog_timeout_s (and so past max_on_s when the
    # two are equal, which config check allows)
    for sim, io in _open(clock, timeout_s):
        (report,) = io.arm_watchdog(test_timeout_s=timeout_s)
        assert report.status == "armed", report
        set_s = sim.state()["watchdogs"]["node"]["timeout_s"]
        assert set_s <= timeout_s + 1e-9, (set_s, timeout_s)
        assert set_s > timeout_s - 0.1 - 1e-9, (set_s, timeout_s)


def test_two_boxes_on_one_coupler_each_see_the_other_feeding_its_watchdog(
    node: tuple[SimServer, ConditionedIO], clock: SimulatedClock
) -> None:
    # a second `guidelube run` with another state dir (the single-instance lock is per state
    # dir) against the same coupler: each one's trigger writes feed the watchdog for the other
    sim, first = node
    second = open_inputs(IoConfig.model_validate(_io(sim.port, 5.0)), clock)
    second.open()
    try:
        first.arm_watchdog()
        second.arm_watchdog()
        for _ in range(3):
            clock.advance(1.0)
            first.read_all(force=True)
            clock.advance(1.0)
            second.read_all(force=True)
        assert not first.watchdog_status()["node"].armed, first.watchdog_status()["node"]
        assert not second.watchdog_status()["node"].armed, second.watchdog_status()["node"]
        assert "another Modbus master" in first.watchdog_status()["node"].detail
    finally:
        second.close()


def test_a_coupler_that_keeps_the_socket_but_stops_answering_is_not_called_armed(
    clock: SimulatedClock,
) -> None:
    # half-open: the connection stays, replies stop coming (slower than the bus time-out):
    # the box cannot see the watchdog, and must not report the last line as holding
    with SimServer(IoConfig.model_validate(_io(5020, 5.0)), clock=clock) as sim:
        assert sim.port is not None
        cfg = _io(sim.port, 5.0)
        cfg["devices"]["node"].update(timeout_s=0.3, retries=0)
        io = open_inputs(IoConfig.model_validate(cfg), clock)
        io.open()
        try:
            io.arm_watchdog()
            assert io.write_coil("pump_relay", True).ok
            io.read_all(force=True)
            assert io.watchdog_status()["node"].armed
            sim.inject("slow-replies:node:3.0")
            clock.advance(1.0)
            io.read_all(force=True)
            status = io.watchdog_status()["node"]
            assert not status.armed, status
            assert status.state == "unknown" and "register" in status.detail, status
        finally:
            io.close()
