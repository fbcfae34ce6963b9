"""The pump relay guard, the shutdown path and the sd_notify heartbeat."""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
from typing import Any

import pytest
from guidelube.clock import SimulatedClock
from guidelube.controller.relay import RelayGuard, RelayReadOther
from guidelube.controller.sdnotify import SdNotifier
from guidelube.controller.shutdown import Shutdown


class Coil:
    """A stand-in relay output that records writes (the adapter is tested against Modbus
    elsewhere; here only the guard's logic is under test)."""

    def __init__(self) -> None:
        self.on = True  # a relay left ON by a crash before this process started
        self.writes: list[bool] = []
        self.fail = False

    def write(self, on: bool) -> bool:
        if self.fail:
            raise OSError("no route to module")
        self.writes.append(on)
        self.on = on
        return True


def test_start_switches_relay_off_before_anything_else():
    coil, clock = Coil(), SimulatedClock()
    guard = RelayGuard(coil.write, clock, max_on_s=60, min_off_s=0)
    assert guard.start()
    try:
        assert coil.writes[0] is False and not coil.on
    finally:
        guard.close()


def test_on_refused_until_min_off_has_passed():
    coil, clock = Coil(), SimulatedClock()
    guard = RelayGuard(coil.write, clock, max_on_s=60, min_off_s=10)
    guard.start()
    try:
        assert not guard.request(True) and not coil.on
        clock.advance(10)
        assert guard.request(True) and coil.on
        guard.request(False)
        clock.advance(5)
        assert not guard.request(True) and not coil.on
    finally:
        guard.close()


def test_max_on_is_enforced_by_the_watchdog_thread_while_the_loop_is_stalled():
    coil, clock = Coil(), SimulatedClock()
    guard = RelayGuard(coil.write, clock, max_on_s=30, min_off_s=0, watchdog_period_s=0.01)
    guard.start()
    try:
        assert guard.request(True)
        # the loop is "stalled": nobody calls the guard; only simulated time moves on
        clock.advance(29)
        time.sleep(0.1)
        assert coil.on
        clock.advance(2)
        deadline = time.monotonic() + 5
        while coil.on and time.monotonic() < deadline:
            time.sleep(0.01)
        assert not coil.on and guard.status.tripped and guard.trips == 1
        # the loop asking again does not restart the pump past its limit
        assert not guard.request(True) and not coil.on
        guard.request(False)
        assert guard.request(True)
    finally:
        guard.close()
    assert not coil.on


def test_failed_write_is_assumed_on_and_retried_off():
    coil, clock = Coil(), SimulatedClock()
    guard = RelayGuard(coil.write, clock, max_on_s=30, min_off_s=0, watchdog_period_s=0.01)
    coil.fail = True
    assert not guard.start()
    try:
        assert guard.status.on and not guard.status.confirmed
        coil.fail = False
        deadline = time.monotonic() + 5
        while guard.status.on and time.monotonic() < deadline:
            time.sleep(0.01)
        assert not coil.on and guard.status.confirmed
    finally:
        guard.close()


def test_shutdown_runs_outputs_first_every_handler_once_even_if_one_raises():
    calls: list[str] = []
    sd = Shutdown()
    sd.add("state", lambda: calls.append("state"))

    def broken() -> None:
        calls.append("mqtt")
        raise RuntimeError("broker gone")

    sd.add("mqtt", broken)
    sd.add("relay", lambda: calls.append("relay"), output=True)
    errors = sd.run("test")
    assert calls == ["relay", "mqtt", "state"]
    assert errors == ["mqtt: RuntimeError: broker gone"]
    assert sd.run("again") == [] and calls == ["relay", "mqtt", "state"]


def test_sd_notify_sends_ready_then_heartbeats_from_its_own_timer(tmp_path):
    path = str(tmp_path / "notify.sock")
    server = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    server.bind(path)
    server.settimeout(5)
    try:
        n = SdNotifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "200000"})
        n.ready("running")
        assert server.recv(100) == b"READY=1\nSTATUS=running"
        # nobody calls heartbeat(): the timer thread feeds the watchdog
        assert [server.recv(100) for _ in range(3)] == [b"WATCHDOG=1"] * 3
        n.close()
        assert not any(t.name == "guidelube-sd-watchdog" for t in threading.enumerate())
    finally:
        server.close()
        os.unlink(path)


def test_sd_notify_without_socket_does_nothing():
    n = SdNotifier({})
    assert not n.enabled and not n.heartbeat()


def test_guard_close_is_idempotent_and_leaves_no_thread():
    coil = Coil()
    guard = RelayGuard(coil.write, SimulatedClock(), max_on_s=5, min_off_s=0)
    guard.start()
    guard.close()
    guard.close()
    assert not any(t.name == "relay-watchdog" for t in threading.enumerate())


@pytest.mark.parametrize("max_on_s", [0, -1])
def test_guard_refuses_a_non_positive_limit(max_on_s):
    with pytest.raises(ValueError, match="max_on_s"):
        RelayGuard(Coil().write, SimulatedClock(), max_on_s=max_on_s, min_off_s=0)


class UnconfirmedCoil(Coil):
    """A relay that switches but whose read-back fails (the simulator's
    `slow-replies:pump:1.5`: the write takes effect, the reply comes too late)."""

    def __init__(self) -> None:
        super().__init__()
        self.confirm_on = False
        self.confirm_off = True

    def write(self, on: bool) -> bool:
        super().write(on)
        return self.confirm_on if on else self.confirm_off


def test_unconfirmed_on_counts_from_the_first_request_and_is_cut_at_max_on():
    coil, clock = UnconfirmedCoil(), SimulatedClock()
    guard = RelayGuard(coil.write, clock, max_on_s=10, min_off_s=0, watchdog_period_s=60)
    guard.start()
    try:
        on_s = 0.0
        for _ in range(100):  # the loop asks ON every second, as for a 100 s phase
            guard.request(True)
            guard.check()
            clock.advance(1.0)
            on_s += 1.0 if coil.on else 0.0
        assert guard.trips == 1 and guard.status.tripped
        assert on_s <= 10.0 + 1.0
        assert not coil.on
    finally:
        guard.close()


def test_off_not_read_back_is_retried_reported_and_logged_once(caplog):
    coil, clock = UnconfirmedCoil(), SimulatedClock()
    coil.confirm_on = True
    guard = RelayGuard(coil.write, clock, max_on_s=30, min_off_s=0, watchdog_period_s=0.001)
    guard.start()
    try:
        assert guard.request(True)
        coil.confirm_off = False
        with caplog.at_level(logging.INFO, logger="guidelube.controller.relay"):
            assert guard.request(False)  # possibly still ON
            clock.advance(2.0)
            deadline = time.monotonic() + 10
            while guard.off_retries < 40 and time.monotonic() < deadline:
                time.sleep(0.005)
            st = guard.status
            assert guard.off_retries >= 40
            assert st.on and not st.confirmed and st.off_unconfirmed_s == 2.0
            assert "not read back" in st.problem
            # not switched ON again while the OFF has not been read back
            assert not guard.request(True)
            coil.confirm_off = True
            deadline = time.monotonic() + 10
            while guard.status.on and time.monotonic() < deadline:
                time.sleep(0.005)
            assert guard.status.off_unconfirmed_s is None and not guard.status.on
        errors = [r for r in caplog.records if r.levelno >= logging.ERROR]
        assert len(errors) == 1, [r.getMessage() for r in errors]
        assert "not confirmed" in errors[0].getMessage()
        assert any("read back after" in r.getMessage() for r in caplog.records)
    finally:
        guard.close()


class _WeldableIO:
    """A pump module whose OFF writes are acknowledged and not applied while `welded`
    (the read-back says ON), and which records what the box says of its watchdog."""

    def __init__(self, clock: Any) -> None:
        from guidelube.io.quality import Quality, Reading

        self._Reading, self._Quality, self.clock = Reading, Quality, clock
        self.coil = False
        self.welded = False
        self.held: list[bool] = []

    def write_coil(self, name: str, on: bool) -> Any:
        if on or not self.welded:
            self.coil = on
        return self._Reading(name, self.coil, "", self._Quality.good, self.clock.time())

    def read_all(self, *, force: bool = False) -> dict[str, Any]:
        return {}

    def close(self) -> None:
        pass

    def hold_watchdog_feed(self, signal: str, held: bool) -> None:
        if not self.held or self.held[-1] != held:
            self.held.append(held)


class _NoReadings:
    def reading(self, name: str) -> None:
        return None


class _Alarms:
    def __init__(self) -> None:
        self.active: set[str] = set()

    def raise_alarm(self, code: str, message: str, at: float, details: Any = None) -> bool:
        self.active.add(code)
        return True

    def clear_alarm(self, code: str, at: float) -> bool:
        self.active.discard(code)
        return True


def test_a_relay_whose_off_does_not_read_back_stops_the_feed_of_its_modules_watchdog():
    """The last line holds: a relay the box cannot switch OFF (welded, or a module that
    acknowledges OFF and does not apply it) is left to the module's watchdog, which runs
    out only when the box stops feeding it; fed again once the OFF reads back."""
    from guidelube.clock import SimulatedClock
    from guidelube.controller.outputs import PumpDriver

    clock = SimulatedClock(1_800_000_000.0)
    io = _WeldableIO(clock)
    alarms = _Alarms()
    pump = PumpDriver(io, "pump_relay", clock, max_on_s=60.0, min_off_s=0.0)
    pump.relay.force_off("start")
    on, _ = pump.request(True)
    pump.supervise(True, on, _NoReadings(), alarms, clock.time())  # type: ignore[arg-type]
    assert on and io.coil and io.held == [False]
    clock.sleep(10.0)
    io.welded = True
    on, _ = pump.request(False)
    pump.supervise(False, on, None, alarms, clock.time())  # type: ignore[arg-type]
    assert on and io.coil and io.held == [False, True]
    assert "relay_unconfirmed" in alarms.active
    clock.sleep(5.0)
    io.welded = False  # the module's watchdog ran out and dropped it, or the weld let go
    pump.relay.force_off("retry")
    on, _ = pump.request(False)
    pump.supervise(False, on, None, alarms, clock.time())  # type: ignore[arg-type]
    assert not on and not io.coil and io.held == [False, True, False]
    assert "relay_unconfirmed" not in alarms.active


def test_a_relay_read_on_again_while_its_off_does_not_read_back_counts_as_on():
    """A welded relay: its OFF does not read back and a poll could not read it once; the
    ledger closed the period at that poll and never opened it again (the confirmed-ON
    condition), so a phase that ran 153 s was recorded as 67 s."""
    clock = SimulatedClock(1_800_000_000.0)
    off_applies = [True]

    def write(on: bool) -> bool:
        return on or off_applies[0]

    g = RelayGuard(write, clock, max_on_s=600.0, min_off_s=0.0)
    g.force_off("start")
    t0 = clock.monotonic()
    assert g.request(True)
    clock.sleep(10.0)
    off_applies[0] = False  # welded from here
    assert g.request(False)  # possibly ON: the OFF did not read back
    clock.sleep(5.0)
    g.observed(True, clock.monotonic())  # t0 + 15: read ON
    clock.sleep(5.0)
    g.observed(None, clock.monotonic())  # t0 + 20: not readable: closed at t0 + 15
    clock.sleep(5.0)
    # t0 + 25: read ON again, no ON written since the read of ON at t0 + 15 (nothing but
    # the box switches the relay ON): ON throughout the poll that could not read it
    g.observed(True, clock.monotonic())
    clock.sleep(15.0)
    off_applies[0] = True
    assert g.force_off("retry")  # t0 + 40: the OFF reads back
    assert clock.monotonic() - t0 == pytest.approx(40.0)
    # the OFF was pending: the relay went OFF after its last read of ON (t0 + 25), not at
    # this read-back (less oil recorded, never more)
    assert g.delivered_s() == pytest.approx(25.0)



@pytest.mark.parametrize("failure, possibly_on", [
    (OSError("timeout: no reply to writing OFF"), False),
    (RelayReadOther("exception: read-back shows ON after writing OFF"), True),
])
def test_an_off_unanswered_leaves_a_relay_read_back_off_off_but_one_read_on_is_possibly_on(
        failure, possibly_on):
    """A relay read back OFF and not commanded ON since is OFF when a later OFF write is not
    answered (the module gone at a stop: `run` exited 1 for it); a read-back that reads it
    ON is evidence of ON: possibly ON, retried, ON refused."""
    clock = SimulatedClock(1_800_000_000.0)
    fail = [False]

    def write(on: bool) -> bool:
        if fail[0]:
            raise failure
        return True

    g = RelayGuard(write, clock, max_on_s=60.0, min_off_s=0.0)
    assert g.force_off("start")
    assert g.request(True)
    assert not g.request(False)  # read back OFF
    fail[0] = True
    assert not g.force_off("shutdown")
    assert g.is_on is possibly_on
    assert (g.status.off_unconfirmed_s is not None) is possibly_on


@pytest.mark.parametrize("bound", [5.0, None])
def test_a_stall_after_the_last_read_of_on_counts_at_most_the_module_watchdog(bound):
    # the box stopped (SIGSTOP) 3 s into a phase and ran again 40 s later: the module's
    # watchdog, unfed, dropped the relay 5 s after the last poll; the OFF written after the
    # stall reads back. Recorded: up to the last read of ON plus the watchdog timeout, not
    # the 43 s the box was away (unbounded, the guard's figure is the stall's)
    coil, clock = Coil(), SimulatedClock()
    guard = RelayGuard(coil.write, clock, max_on_s=60, min_off_s=0, watchdog_period_s=60,
                       max_unseen_s=bound)
    guard.start()
    try:
        assert guard.request(True)
        t0 = clock.monotonic()
        clock.advance(3.0)
        guard.observed(True, clock.monotonic())  # the last poll before the stall
        clock.advance(40.0)
        assert guard.delivered_s() <= (3.0 + bound if bound else 43.0) + 1e-9
        assert not guard.request(False)  # the OFF read back
        got = guard.delivered_s()
        if bound is None:
            assert got >= 43.0 - 1e-9 and clock.monotonic() - t0 >= 43.0
        else:
            assert 3.0 <= got <= 3.0 + bound + 1e-9
        # an ordinary phase, read at every poll, is counted to its OFF in full
        clock.advance(10.0)
        before = guard.delivered_s()
        assert guard.request(True)
        for _ in range(4):
            clock.advance(2.5)
            guard.observed(True, clock.monotonic())
        clock.advance(2.5)
        assert not guard.request(False)  # the OFF read back
        assert abs(guard.delivered_s() - before - 12.5) < 1e-6
    finally:
        guard.close()


def test_a_relay_found_on_at_start_counts_from_its_first_read_of_on():
    # a box started on a relay a killed run left welded ON: the start's OFF reads it back
    # ON (RelayReadOther) with no period open. What it reads from then on is oil, until the
    # OFF reads back (ended at the last read of ON): 0 s were counted before
    class Welded(Coil):
        def write(self, on: bool) -> bool:
            self.writes.append(on)
            if not on and self.welded:
                raise RelayReadOther("OFF read back ON")
            self.on = on
            return True

    coil, clock = Welded(), SimulatedClock()
    coil.welded = True
    guard = RelayGuard(coil.write, clock, max_on_s=60, min_off_s=0, watchdog_period_s=60)
    assert not guard.start()  # the OFF read back ON
    try:
        for _ in range(5):
            clock.advance(2.0)
            guard.force_off("retry")  # each retry reads it ON again
        coil.welded = False
        clock.advance(2.0)
        assert guard.force_off("retry")  # the weld let go: OFF read back
        assert abs(guard.delivered_s() - 10.0) < 1e-6  # first to last read of ON
    finally:
        guard.close()
