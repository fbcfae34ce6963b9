"""One Modbus bus: a pymodbus client, its lock, its reconnect backoff and its RTU pacing.

What Home Assistant's `ModbusHub` is: a client and a lock, no knowledge of what a register
means. Every request of the adapter goes through `ModbusBus.request`, which paces an RTU
line, applies the device's timeout and retries, counts the request, and turns every way a
request can fail into a typed `BusFailure` (timeout, exception response, short reply, lost
connection), never None. Decoding and scaling live above it (`io.decoding`), the meaning of
watchdog registers in `io.watchdog`.

Threading: each transaction holds the bus's `BusLock`. Writes go first: a write waiting for
the bus is let in before any waiting read and between two requests of a read in progress.
"""

from __future__ import annotations

import logging
import math
import random
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

from guidelube.io.quality import Quality

if TYPE_CHECKING:  # the adapter passes the validated config sections in
    from guidelube.clock import Clock

log = logging.getLogger("guidelube.io")

BIT_FUNCTIONS = ("coil", "discrete_input")

EXCEPTION_NAMES = {
    1: "illegal function",
    2: "illegal data address",
    3: "illegal data value",
    4: "device failure",
    5: "acknowledge",
    6: "device busy",
    8: "memory parity error",
    10: "gateway path unavailable",
    11: "gateway target device failed to respond",
}
# Modbus exception 4 (slave device failure): a WAGO coupler answers every request with it
# once its watchdog has run out (750-341 manual, 6.5.1.1)
DEVICE_FAILURE = 4

ReadFunction = Literal["coil", "discrete_input", "input_register", "holding_register"]


class BusFailure(Exception):
    """A request that got no usable answer: the quality it gives a reading, and why."""

    def __init__(self, quality: Quality, detail: str, code: int | None = None) -> None:
        super().__init__(detail)
        self.quality = quality
        self.detail = detail
        self.code = code  # the Modbus exception code, for an exception response


class Backoff:
    """Exponential backoff with +-25 % jitter, so boxes on one gateway do not retry in step."""

    def __init__(self, initial_s: float, max_s: float, rng: random.Random) -> None:
        self.initial_s = initial_s
        self.max_s = max(max_s, initial_s)
        self.rng = rng
        self.delay_s = 0.0
        self.until = -math.inf

    def failed(self, now: float) -> float:
        self.delay_s = self.initial_s if self.delay_s == 0 else min(self.delay_s * 2, self.max_s)
        wait = self.delay_s * self.rng.uniform(0.75, 1.25)
        self.until = now + wait
        return wait

    def succeeded(self) -> None:
        self.delay_s = 0.0
        self.until = -math.inf

    def waiting(self, now: float) -> bool:
        return now < self.until


class OnceLog:
    """Moonraker style: a repeating error is logged when it starts or changes, not each poll."""

    def __init__(self) -> None:
        self._last: dict[str, str] = {}

    def report(self, key: str, message: str | None) -> None:
        previous = self._last.get(key)
        if message == previous:
            return
        if message is None:
            self._last.pop(key, None)
            log.info("%s: recovered", key)
        else:
            self._last[key] = message
            log.warning("%s: %s", key, message)


class BusLock:
    """One transaction on a bus at a time, writes before reads.

    `with lock:` is a reader's hold, `with lock.writing():` a writer's. A writer waiting
    keeps new readers out, and the holder of the bus calls `yield_to_writers()` between two
    requests so that a waiting writer goes next (a shared client and a half-duplex line
    carry one request at a time, so that is as early as a write can go)."""

    def __init__(self) -> None:
        self._cond = threading.Condition(threading.Lock())
        self._busy = False
        self._writers = 0

    def _acquire(self, write: bool) -> None:
        with self._cond:
            if write:
                self._writers += 1
            try:
                while self._busy or (not write and self._writers):
                    self._cond.wait()
            finally:
                if write:
                    self._writers -= 1
            self._busy = True

    def _release(self) -> None:
        with self._cond:
            self._busy = False
            self._cond.notify_all()

    def __enter__(self) -> BusLock:
        self._acquire(write=False)
        return self

    def __exit__(self, *exc: object) -> None:
        self._release()

    @contextmanager
    def writing(self) -> Iterator[None]:
        self._acquire(write=True)
        try:
            yield
        finally:
            self._release()

    def yield_to_writers(self) -> None:
        """Called by the holder between two requests: a waiting write goes first."""
        with self._cond:
            if not self._writers:
                return
            self._busy = False
            self._cond.notify_all()
            while self._busy or self._writers:
                self._cond.wait()
            self._busy = True


@dataclass(frozen=True)
class Target:
    """Who a request goes to on a bus: a device's id, timeout and retries, and its name for
    messages and request counts."""

    name: str
    device_id: int
    timeout_s: float
    retries: int


class ModbusBus:
    """One client and one lock per bus, its reconnect backoff and RTU pacing (see module).

    `cfg` is the bus's config section (a TCP or RTU bus); `wire` the clock of physical time
    on the wire (pacing and backoff are real seconds, whatever the controller's clock)."""

    def __init__(self, name: str, cfg: Any, wire: Clock, rng: random.Random,
                 log_once: OnceLog, requests_sent: dict[str, int]) -> None:
        self.name = name
        self.cfg = cfg
        self.is_rtu = not hasattr(cfg, "host")
        self.client: Any = make_client(cfg)
        self.lock = BusLock()
        self.backoff = Backoff(cfg.backoff_initial_s, cfg.backoff_max_s, rng)
        self._wire = wire
        self._log = log_once
        self._requests_sent = requests_sent
        self.last_frame_end = -math.inf  # wire monotonic time, RTU pacing

    # ---------------------------------------------------------------- connection
    def connect(self, force: bool = False) -> bool:
        """Connected, or try now (force) / when the backoff allows; the caller holds the lock."""
        if self.client.connected:
            return True
        now = self._wire.monotonic()
        if not force and self.backoff.waiting(now):
            return False
        if not self.is_rtu:
            self._set_timeout(self.cfg.connect_timeout_s)
        try:
            ok = bool(self.client.connect())
        except Exception as exc:  # pyserial raises termios/OS errors of its own
            ok = False
            log.debug("connect %s: %s", self.name, exc)
        if ok:
            self.backoff.succeeded()
            self._log.report(f"bus {self.name}", None)
            return True
        wait = self.backoff.failed(now)
        self._log.report(f"bus {self.name}", f"cannot connect to {where(self.cfg)}")
        log.debug("bus %s: next connect in %.2f s", self.name, wait)
        return False

    def lost(self, why: str) -> None:
        try:
            self.client.close()
        except Exception as exc:
            log.debug("closing %s: %s", self.name, exc)
        wait = self.backoff.failed(self._wire.monotonic())
        self._log.report(f"bus {self.name}", f"connection lost ({why})")
        log.debug("bus %s: reconnect in %.2f s", self.name, wait)

    def close(self) -> None:
        """Close the client; never raises (a shutdown path)."""
        try:
            self.client.close()
        except Exception as exc:
            log.debug("closing bus %s: %s", self.name, exc)

    def _set_timeout(self, timeout_s: float) -> None:
        # pymodbus keeps one timeout per client (CommParams.timeout_connect, a public field it
        # reads on every request); a device's own timeout is applied before its requests.
        self.client.comm_params.timeout_connect = timeout_s

    def _pace(self) -> None:
        if self.is_rtu:
            gap = self.cfg.pacing_s - (self._wire.monotonic() - self.last_frame_end)
            if gap > 0:
                self._wire.sleep(gap)

    # ---------------------------------------------------------------- requests
    def read(self, target: Target, function: str, start: int, count: int,
             *, yield_first: bool = True) -> list[int]:
        """`count` registers or bits from `start`: exactly that many, or a BusFailure."""
        client = self.client
        method = {
            "coil": client.read_coils,
            "discrete_input": client.read_discrete_inputs,
            "input_register": client.read_input_registers,
            "holding_register": client.read_holding_registers,
        }[function]
        what = f"{function} {start}+{count} of device {target.name}"
        attempts = 1 + target.retries
        for attempt in range(attempts):
            if yield_first:
                self.lock.yield_to_writers()
            try:
                rr = self._send(target, what, method, start, count=count)
            except _Retry:
                if attempt + 1 < attempts:
                    continue
                raise BusFailure(
                    Quality.timeout,
                    f"no reply to {what} within {target.timeout_s:g} s "
                    f"({attempts} attempt{'s' if attempts > 1 else ''})",
                ) from None
            if rr.isError():
                code = int(getattr(rr, "exception_code", 0))
                name = EXCEPTION_NAMES.get(code, "unknown exception")
                raise BusFailure(Quality.exception, f"exception {code} ({name}) reading {what}",
                                 code)
            if function in BIT_FUNCTIONS:
                bits = list(rr.bits)
                # Bits come padded to whole bytes: fewer bytes than asked is a short reply.
                if len(bits) < count:
                    raise BusFailure(Quality.short_reply,
                                     f"{len(bits)} of {count} bits in reply to {what}")
                return [int(b) for b in bits[:count]]
            regs = list(rr.registers)
            if len(regs) != count:
                raise BusFailure(Quality.short_reply,
                                 f"{len(regs)} of {count} registers in reply to {what}")
            return [int(r) for r in regs]
        raise AssertionError("unreachable")  # the loop returns or raises

    def write_coil(self, target: Target, address: int, on: bool) -> None:
        """One coil written (function 5); a BusFailure when it was not taken."""
        wanted = "ON" if on else "OFF"
        self._write(target, f"writing {wanted} to device {target.name}", f"writing {wanted}",
                    self.client.write_coil, address, on)

    def write_register(self, target: Target, address: int, value: int) -> None:
        """One holding register written (function 6); a BusFailure when it was not taken."""
        what = f"writing {value} to register {address} of device {target.name}"
        self._write(target, what, what, self.client.write_register, address, value)

    def _write(self, target: Target, what: str, tail: str, call: Any, *args: Any) -> None:
        """One write request; no reply is a timeout, an exception reply names its code."""
        try:
            rr = self._send(target, what, call, *args)
        except _Retry:
            raise BusFailure(Quality.timeout, f"no reply to {what}") from None
        if rr.isError():
            code = int(getattr(rr, "exception_code", 0))
            raise BusFailure(
                Quality.exception,
                f"exception {code} ({EXCEPTION_NAMES.get(code, 'unknown')}) {tail}",
                code,
            )

    def _send(self, target: Target, what: str, method: Any, *args: Any, **kwargs: Any) -> Any:
        from pymodbus.exceptions import ConnectionException, ModbusException, ModbusIOException

        self._pace()
        self._set_timeout(target.timeout_s)
        self._requests_sent[target.name] = self._requests_sent.get(target.name, 0) + 1
        try:
            return method(*args, device_id=target.device_id, **kwargs)
        except ConnectionException as exc:
            self.lost(str(exc))
            raise BusFailure(Quality.not_connected, f"bus {self.name} lost: {exc}") from None
        except ModbusIOException:
            raise _Retry from None
        except ModbusException as exc:
            raise BusFailure(Quality.exception, f"{what}: {exc}") from None
        finally:
            self.last_frame_end = self._wire.monotonic()


class _Retry(Exception):
    """No reply within the timeout (pymodbus's ModbusIOException): retried by the caller."""


def quiet_pymodbus() -> None:
    """pymodbus logs every failed request; the adapter logs each problem once instead."""
    pm = logging.getLogger("pymodbus")
    if pm.level == logging.NOTSET:
        pm.setLevel(logging.CRITICAL)


def where(cfg: Any) -> str:
    if hasattr(cfg, "host"):
        return f"{cfg.host}:{cfg.port}"
    return f"{cfg.port} {cfg.baudrate} {cfg.bytesize}{cfg.parity}{cfg.stopbits}"


def make_client(cfg: Any) -> Any:
    from pymodbus.client import ModbusSerialClient, ModbusTcpClient

    # retries=0: the adapter retries per device (each device has its own count and timeout).
    if hasattr(cfg, "host"):
        client: Any = ModbusTcpClient(
            cfg.host, port=cfg.port, timeout=cfg.connect_timeout_s, retries=0
        )
    else:
        client = ModbusSerialClient(
            cfg.port,
            baudrate=cfg.baudrate,
            bytesize=cfg.bytesize,
            parity=cfg.parity,
            stopbits=cfg.stopbits,
            timeout=1.0,
            retries=0,
        )
    # pymodbus drops a TCP connection after a few unanswered requests; on a gateway that
    # would cut off every healthy device because one is silent. The adapter decides instead.
    client.set_max_no_responses(1_000_000)
    return client
