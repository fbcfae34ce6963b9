"""The simulator's Modbus side: a pymodbus 3.16 server (TCP, and RTU over a pseudo-terminal
pair) whose registers are the simulated machine seen through the controller's own wiring.

Each configured device is a pymodbus `SimDevice` with an `action` hook: on every request the
machine is advanced to `clock.time()`, the requested block is rewritten from the model, a
write to an output (pump relay, alarm output) is applied to the model, the relay module's
watchdog is retriggered, and the faults of that device are applied (no reply, a slow reply,
garbage words). Requests for a device id nobody has get no reply, as on a real RS-485 line.

In process:

    with SimServer(load_sim_io(), clock=SimulatedClock()) as sim:
        sim.port; sim.inject("low-level"); sim.state()

The server runs its own asyncio loop in one thread, started by `start()` (or `with`) and
joined by `stop()`; nothing is left running.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import logging
import math
import os
import random
import threading
import tty
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from guidelube.clock import Clock, RealClock
from guidelube.config.io import IoConfig
from guidelube.errors import GuidelubeError, InputError
from guidelube.io.codec import decode
from pymodbus.constants import ExcCodes
from pymodbus.exceptions import NoSuchIdException
from pymodbus.framer import FramerType
from pymodbus.server import ModbusSerialServer, ModbusTcpServer
from pymodbus.simulator import DataType, SimData, SimDevice

from guidelube_tools.sim.faults import Fault, FaultSet, parse_fault
from guidelube_tools.sim.lathe import LatheParams
from guidelube_tools.sim.machine import Machine
from guidelube_tools.sim.manuals import (
    ADAM_6017,
    ADAM_6018,
    ADAM_RANGE_CODES,
    MOXA_E1240,
    MOXA_E1240_AI_MODES,
    WAGO_750_352,
    manual_for,
    pdu_address,
)
from guidelube_tools.sim.pump import PumpParams
from guidelube_tools.sim.register_map import (
    TABLE_OF_CODE,
    DeviceMap,
    Point,
    build_register_map,
)
from guidelube_tools.sim.schedule import Schedule
from guidelube_tools.sim.wago import REGISTERS as WAGO_REGISTERS
from guidelube_tools.sim.wago import WagoWatchdog
from guidelube_tools.sim.words import WAVEFORM_HZ as WAVEFORM_HZ
from guidelube_tools.sim.words import refresh_words
from guidelube_tools.sim.words import waveform_samples as waveform_samples

log = logging.getLogger("guidelube.sim")

OUTPUT_SIGNALS = ("pump_relay", "alarm_output")
_GAP_FILL = 8  # small holes between used registers exist (as in a PLC's memory)
_BIT_PLACEHOLDER = 65520  # pymodbus needs every table non-empty


class SimError(GuidelubeError):
    """The simulator cannot start as asked (port taken, bad wiring, bad fault)."""


def _range_codes(io: IoConfig, dm: DeviceMap) -> dict[int, int]:
    """The range codes a module shows for its wired channels (ADAM type codes at 40201.., the
    E1240's AI mode at 40025..), numbers from the module's manual (sim/manuals.py) for the
    range each signal says its channel is set to: what the site set on the module."""
    if dm.profile is None:
        return {}
    manual = manual_for(dm.profile.vendor, dm.profile.model)
    if manual in (ADAM_6017, ADAM_6018):
        row, table = manual.rows["AI type code"], ADAM_RANGE_CODES
    elif manual is MOXA_E1240:
        # the simulated E1240 reports burn-out (its AI status): 4-20 mA is mode 4
        row = manual.rows["AI mode"]
        table = {**MOXA_E1240_AI_MODES, "4-20mA": MOXA_E1240_AI_MODES["4-20mA burn-out"]}
    else:
        return {}
    base = pdu_address(row.reference)[1]
    codes: dict[int, int] = {}
    for sig in io.signals.values():
        if sig.device != dm.name or sig.channel is None or not 0 <= sig.channel < row.channels:
            continue
        group = dm.profile.groups.get(sig.group or next(iter(dm.profile.groups)))
        name = sig.input_range or (group.default_range if group is not None else None)
        if group is None or group.kind not in ("analog_input", "thermocouple_input"):
            continue
        if name in table:
            codes[base + sig.channel] = table[name]
    for address in range(base, base + row.channels):
        dm.add_address("h", address)
    return codes


def _watchdog_of(dm: DeviceMap) -> WagoWatchdog | None:
    """The module's watchdog emulation, chosen by the module its profile names (vendor and
    model) and built from that module's manual (sim/manuals.py, sim/wago.py), not from the
    profile's registers: a profile that arms it another way fails here as on the module."""
    if dm.profile is None:
        return None
    manual = manual_for(dm.profile.vendor, dm.profile.model)
    if manual is WAGO_750_352:
        for address in WAGO_REGISTERS:
            dm.add_address("h", address)
        return WagoWatchdog()
    return None


class SimServer:
    """The simulated machine serving Modbus. See the module docstring."""

    def __init__(
        self,
        io: IoConfig,
        clock: Clock | None = None,
        schedule: Schedule | None = None,
        faults: Iterable[str | Fault] = (),
        host: str = "127.0.0.1",
        port: int = 0,
        rtu: str | Path | None = None,
        rtu_baudrate: int = 19_200,
        bus: str | None = None,
        tcp: bool = True,
        initial_film: float | None = None,
        lathe_params: LatheParams | None = None,
        pump_params: PumpParams | None = None,
        tick_s: float = 0.2,
        seed: int = 1,
    ) -> None:
        self.clock: Clock = clock or RealClock()
        self.maps = build_register_map(io, bus)
        self.by_name = {dm.name: dm for dm in self.maps}
        self.faults = FaultSet()
        self.machine = Machine(
            start_time=self.clock.time(),
            schedule=schedule,
            faults=self.faults,
            lathe_params=lathe_params,
            pump_params=pump_params,
            initial_film=initial_film,
        )
        for f in faults:
            self.inject(f)
        self.host, self._req_port, self.tcp = host, port, tcp
        self.rtu_link = Path(rtu) if rtu is not None else None
        self.rtu_baudrate = rtu_baudrate
        self.tick_s = tick_s
        self._rng = random.Random(seed)
        self._coils: dict[str, dict[int, bool]] = {dm.name: {} for dm in self.maps}
        self._watchdogs = {dm.name: _watchdog_of(dm) for dm in self.maps}
        self._range_codes = {dm.name: _range_codes(io, dm) for dm in self.maps}
        self._relay_device = next((dm.name for dm in self.maps if dm.points_of("pump_relay")), None)
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self.port: int | None = None
        self.requests = 0
        self.module_restarts: dict[str, int] = {}  # device -> restarts (module-restart)
        self._pty_fds: list[int] = []

    # ---- Python API ---------------------------------------------------------------
    def inject(self, fault: str | Fault) -> Fault:
        f = parse_fault(fault) if isinstance(fault, str) else fault
        if f.name in ("device-offline", "slow-replies", "garbage-values", "module-restart"):
            if f.target not in self.by_name:
                raise InputError(
                    f"fault {f.spec!r}: no device {f.target!r} "
                    f"(have: {', '.join(sorted(self.by_name))})"
                )
        if f.name == "thermocouple-open":
            pts = [p for dm in self.maps for p in dm.points_of(f.target or "")]
            if not pts:
                raise InputError(f"fault {f.spec!r}: no signal {f.target!r} is served")
            flagged = any(
                sp.signal == f.target and sp.kind == "flag"
                for dm in self.maps
                for sp in dm.statuses.values()
            )
            if not any(p.open_circuit_raw for p in pts) and not flagged:
                raise InputError(
                    f"fault {f.spec!r}: the channel of {f.target} has no open-circuit code "
                    "or burn-out flag"
                )
        if f.name == "loop-current":
            pts = [p for dm in self.maps for p in dm.points_of(f.target or "")]
            if not pts:
                raise InputError(f"fault {f.spec!r}: no signal {f.target!r} is served")
            if not any(p.current_loop for p in pts):
                raise InputError(
                    f"fault {f.spec!r}: {f.target} is not on a current (mA) input range"
                )
        if f.name == "signal-value":
            if not any(dm.points_of(f.target or "") for dm in self.maps):
                raise InputError(f"fault {f.spec!r}: no signal {f.target!r} is served")
        with self.machine.lock:
            self.machine.advance_to(self.clock.time())
            if f.name == "module-restart":
                self._restart_module(self.by_name[f.target or ""])
            else:
                self.faults.add(f)
        return f

    def _restart_module(self, dm: DeviceMap) -> None:
        """The module restarts (an event): outputs to 0, watchdog stopped and cleared."""
        self._watchdogs[dm.name] = _watchdog_of(dm)
        self._coils[dm.name].clear()
        for p in dm.points:
            if p.signal == "pump_relay":
                self.machine.relay_off()
            elif p.signal == "alarm_output":
                self.machine.set_alarm_output(False)
        if dm.name == self._relay_device:
            self.machine.relay_deadline = None
        self.module_restarts[dm.name] = self.module_restarts.get(dm.name, 0) + 1
        log.info("module %s restarted: outputs off, watchdog stopped", dm.name)

    def clear(self, fault: str | Fault | None = None) -> bool:
        with self.machine.lock:
            self.machine.advance_to(self.clock.time())
            if fault is None:
                self.faults.clear()
                return True
            return self.faults.remove(fault)

    def advance(self) -> None:
        self.machine.advance_to(self.clock.time())

    def state(self) -> dict[str, Any]:
        with self.machine.lock:
            self.machine.advance_to(self.clock.time())
            st = self.machine.state()
            now = self.clock.time()
            for dm in self.maps:
                self._watchdog_trip(dm, now)
            st["served"] = self.served()
            st["watchdogs"] = {
                name: {
                    "state": ("off", "running", "run out")[wd.state],
                    "timeout_s": wd.timeout_s,
                    "trips": wd.trips,
                }
                for name, wd in self._watchdogs.items()
                if wd is not None
            }
            st["requests"] = self.requests
            st["port"] = self.port
            st["rtu"] = str(self.rtu_link) if self.rtu_link else None
            return st

    def served(self) -> dict[str, float | bool | str]:
        """What a faithful decoder of each signal's first point reads now: the engineering
        value after the wire's quantisation, or the fault that replaces it."""
        values = self.machine.values()
        out: dict[str, float | bool | str] = {}
        for dm in self.maps:
            for p in dm.points:
                if p.signal in out:
                    continue
                if self.faults.has("device-offline", dm.name):
                    out[p.signal] = "no reply"
                    continue
                if self.faults.has("garbage-values", dm.name):
                    out[p.signal] = "garbage"
                    continue
                if self.faults.has("thermocouple-open", p.signal):
                    out[p.signal] = "open circuit"
                    continue
                loop = self.faults.get("loop-current", p.signal)
                if loop is not None:
                    out[p.signal] = f"loop current {loop.seconds or 0.0:g} mA"
                    continue
                v = values.get(p.signal)
                if v is None:
                    out[p.signal] = "not simulated"
                    continue
                out[p.signal] = _quantised(p, v)
        return out

    # ---- lifecycle ----------------------------------------------------------------
    def __enter__(self) -> SimServer:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def start(self, timeout_s: float = 10.0) -> None:
        if self._thread is not None:
            raise SimError("simulator already started")
        self._thread = threading.Thread(target=self._run, name="guidelube-sim", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout_s):
            self.stop()
            raise SimError("simulator did not start in time")
        if self._error is not None:
            err = self._error
            self.stop()
            if isinstance(err, GuidelubeError):
                raise err
            raise SimError(f"simulator failed to start: {err}")

    def stop(self) -> None:
        """Stop serving, close every socket and pty, join the thread (safe to call twice)."""
        loop, stop = self._loop, self._stop
        if loop is not None and stop is not None and not loop.is_closed():
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(stop.set)
        if self._thread is not None:
            self._thread.join(10.0)
            self._thread = None
        for fd in self._pty_fds:
            with contextlib.suppress(OSError):
                os.close(fd)
        self._pty_fds = []
        if self.rtu_link is not None and self.rtu_link.is_symlink():
            with contextlib.suppress(OSError):
                self.rtu_link.unlink()

    def wait(self) -> None:
        """Block until stopped (by stop() from another thread)."""
        if self._thread is not None:
            self._thread.join()

    # ---- the server thread -------------------------------------------------------
    def _run(self) -> None:
        try:
            asyncio.run(self._main())
        except BaseException as exc:  # reported to start(); the thread must not die silently
            self._error = exc
            self._ready.set()

    def _devices(self) -> list[SimDevice]:
        devices = []
        for dm in self.maps:
            tables: list[list[SimData]] = []
            for table in ("c", "d", "h", "i"):
                tables.append(_simdata(dm, table))
            devices.append(
                SimDevice(
                    id=dm.device_id,
                    simdata=(tables[0], tables[1], tables[2], tables[3]),
                    action=functools.partial(self._action, dm),
                )
            )
        if not any(dm.device_id == 0 for dm in self.maps):
            # id 0 is pymodbus's catch-all: an unknown id gets silence, like a real bus
            devices.append(
                SimDevice(
                    id=0,
                    # every address exists, so the action (silence) runs for any request
                    simdata=(
                        [SimData(0, values=[False] * 65536, datatype=DataType.BITS)],
                        [SimData(0, values=[False] * 65536, datatype=DataType.BITS)],
                        [SimData(0, count=65536, datatype=DataType.REGISTERS)],
                        [SimData(0, count=65536, datatype=DataType.REGISTERS)],
                    ),
                    action=self._absent,
                )
            )
        return devices

    async def _main(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        servers: list[Any] = []
        tick: asyncio.Task[None] | None = None
        try:
            if self.tcp:
                tcp = ModbusTcpServer(
                    self._devices(),
                    address=(self.host, self._req_port),
                    ignore_missing_devices=True,
                )
                try:
                    await tcp.serve_forever(background=True)
                except RuntimeError:
                    raise SimError(
                        f"cannot serve Modbus TCP on {self.host}:{self._req_port}: "
                        "address in use or not available"
                    ) from None
                servers.append(tcp)
                sockets = getattr(tcp.transport, "sockets", None) or []
                self.port = sockets[0].getsockname()[1] if sockets else self._req_port
            if self.rtu_link is not None:
                server_end = self._open_pty_pair(self.rtu_link)
                rtu = ModbusSerialServer(
                    self._devices(),
                    framer=FramerType.RTU,
                    port=server_end,
                    baudrate=self.rtu_baudrate,
                    ignore_missing_devices=True,
                )
                try:
                    await rtu.serve_forever(background=True)
                except RuntimeError:
                    raise SimError(f"cannot serve Modbus RTU on {server_end}") from None
                servers.append(rtu)
            if not math.isinf(getattr(self.clock, "speed", 1.0)):
                tick = asyncio.create_task(self._tick())
            self._ready.set()
            await self._stop.wait()
        finally:
            if tick is not None:
                tick.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await tick
            for s in servers:
                with contextlib.suppress(Exception):
                    await s.shutdown()
            loop = asyncio.get_running_loop()
            for fd in self._pty_fds[:2]:
                with contextlib.suppress(Exception):
                    loop.remove_reader(fd)
            # let the transports finish closing before the loop goes
            await asyncio.sleep(0.05)

    async def _tick(self) -> None:
        while True:
            await asyncio.sleep(self.tick_s)
            self.machine.advance_to(self.clock.time())

    def _open_pty_pair(self, link: Path) -> str:
        """Two pseudo-terminals joined back to back (what `socat pty pty` does): the server
        opens one, `link` points at the other for the client. Returns the server's end."""
        loop = asyncio.get_running_loop()
        ma, sa = os.openpty()
        mb, sb = os.openpty()
        self._pty_fds = [ma, mb, sa, sb]
        for fd in (sa, sb):
            tty.setraw(fd)
        client_name, server_name = os.ttyname(sa), os.ttyname(sb)

        def pump(src: int, dst: int) -> None:
            try:
                data = os.read(src, 4096)
            except OSError:
                return
            if data:
                with contextlib.suppress(OSError):
                    os.write(dst, data)

        loop.add_reader(ma, pump, ma, mb)
        loop.add_reader(mb, pump, mb, ma)
        if link.is_symlink() or link.exists():
            if not link.is_symlink():
                raise SimError(f"--rtu {link}: exists and is not a link the simulator made")
            link.unlink()
        link.symlink_to(client_name)
        return server_name

    # ---- request handling ----------------------------------------------------------
    async def _absent(self, *_args: Any) -> ExcCodes | None:
        raise NoSuchIdException("no such device on the simulated bus")

    async def _action(
        self,
        dm: DeviceMap,
        func_code: int,
        start_address: int,
        address: int,
        count: int,
        registers: list[int],
        values: list[int] | list[bool] | None,
    ) -> ExcCodes | None:
        if self.faults.has("device-offline", dm.name):
            raise NoSuchIdException(f"{dm.name} is offline (simulated fault)")
        slow = self.faults.get("slow-replies", dm.name)
        if slow is not None and slow.seconds:
            # wall seconds: a slow module is slow in real time, whatever the clock's speed
            await asyncio.sleep(slow.seconds)
        table = TABLE_OF_CODE.get(func_code)
        if table is None:
            return ExcCodes.ILLEGAL_FUNCTION
        now = self.clock.time()
        m = self.machine
        with m.lock:
            self.requests += 1
            m.advance_to(now)
            # a time-out clears the outputs before this request, whose write then meets a
            # run-out watchdog
            self._watchdog_trip(dm, now)
            wd = self._watchdogs[dm.name]
            if wd is not None and wd.refuses(table, address, count):
                # a run-out coupler answers every request but those to its watchdog
                # registers with exception 4 (750-341 manual 6.5.1.1)
                return ExcCodes.DEVICE_FAILURE
            refused = False
            if values is not None:
                refused = not self._apply_write(dm, table, address, values, now)
            self._watchdog_retrigger(dm, now, func_code)
            self._refresh(dm, table, start_address, registers)
            if self.faults.has("garbage-values", dm.name):
                self._garbage(table, start_address, address, count, registers)
        if refused:
            return ExcCodes.ILLEGAL_VALUE
        return None

    def _watchdog_trip(self, dm: DeviceMap, now: float) -> None:
        wd = self._watchdogs[dm.name]
        if wd is not None and wd.tick(now):
            # every output of the module goes to 0 (the pump relay itself was dropped by the
            # machine at the deadline)
            self._coils[dm.name].clear()
            for p in dm.points:
                if p.signal == "alarm_output":
                    self.machine.set_alarm_output(False)
            log.info("watchdog of %s ran out: outputs off", dm.name)

    def _watchdog_retrigger(self, dm: DeviceMap, now: float, func_code: int) -> None:
        wd = self._watchdogs[dm.name]
        if wd is not None:
            wd.on_request(func_code, now)
        if dm.name == self._relay_device:
            self.machine.relay_deadline = (
                wd.deadline if wd is not None and wd.armed else None)

    def _apply_write(
        self, dm: DeviceMap, table: str, address: int, values: list[int] | list[bool], now: float
    ) -> bool:
        """Apply a write to the model; False when the module refuses it (a watchdog
        register written while running)."""
        wd = self._watchdogs[dm.name]
        for i, v in enumerate(values):
            addr = address + i
            if table == "h" and wd is not None and wd.is_watchdog_register(addr):
                if not wd.on_write(addr, int(v), now):
                    return False
                continue
            if table == "c":
                self._coils[dm.name][addr] = bool(v)
            for p in dm.points:
                if p.table != table or p.address != addr or p.signal not in OUTPUT_SIGNALS:
                    continue
                on = bool(int(v) & (1 << p.bit)) if p.bit is not None else bool(v)
                on = on != p.invert
                if p.signal == "pump_relay":
                    if on:
                        self.machine.contact_welded = False
                        self.machine.pump.set_relay(True)
                    elif not self._welded():  # a welded relay stays ON
                        self.machine.relay_off()
                else:
                    self.machine.set_alarm_output(on)
        return True

    def _welded(self) -> bool:
        """The relay-welded fault holds the pump relay ON now (an OFF is acknowledged and
        not applied): SECONDS into its ON period or later."""
        f = self.faults.get("relay-welded")
        pump = self.machine.pump
        return f is not None and pump.relay_on and pump.run_s >= (f.seconds or 0.0) - 1e-9

    def _refresh(self, dm: DeviceMap, table: str, start: int, registers: list[int]) -> None:
        extra: dict[int, int] = {}
        if table == "h":
            wd = self._watchdogs[dm.name]
            extra = {**(wd.registers() if wd is not None else {}), **self._range_codes[dm.name]}
        refresh_words(dm, table, start, registers, self.machine.values(), self.faults,
                      self._coils[dm.name], extra, self.machine.t)

    def _garbage(
        self, table: str, start: int, address: int, count: int, registers: list[int]
    ) -> None:
        first = (address // 16 - start) if table in ("c", "d") else address - start
        for i in range(first, min(first + count, len(registers))):
            registers[i] = self._rng.randrange(0, 0x10000)


def _quantised(p: Point, v: float | bool) -> float | bool:
    if isinstance(v, bool) or p.is_bit or p.bit is not None:
        return bool(v)
    if p.samples > 1:  # a waveform: its value is the peak-to-peak, not one sample
        return float(v)
    if p.range_raw is not None and p.range_eng is not None:
        if p.data_type.startswith("float"):
            return float(v)
        # what the module's words decode to, its value mask applied
        raw = decode(p.module_words(p.module_value(float(v))), p.data_type, p.word_order)  # type: ignore[arg-type]
        if p.value_mask is not None:
            raw = float(int(raw) & p.value_mask)
        (r0, r1), (e0, e1) = p.range_raw, p.range_eng
        eng = e0 + (raw - r0) * (e1 - e0) / (r1 - r0)
        return eng * p.scale + p.offset
    raw = p.to_raw(float(v))
    slope = p.to_raw(float(v) + 1.0) - raw
    if p.data_type.startswith("float") or slope == 0:
        return float(v)
    lo_hi = {"int16": (-32768, 32767), "uint16": (0, 65535)}.get(p.data_type)
    r = float(round(raw))
    if lo_hi:
        r = min(max(r, lo_hi[0]), lo_hi[1])
    return float(v) + (r - raw) / slope


def _simdata(dm: DeviceMap, table: str) -> list[SimData]:
    spans = dm.spans(table)
    if table in ("c", "d"):
        if not spans:
            return [SimData(_BIT_PLACEHOLDER, values=[False] * 16, datatype=DataType.BITS)]
        lo = spans[0][0]
        hi = spans[-1][0] + spans[-1][1]
        return [SimData(lo, values=[False] * (hi - lo), datatype=DataType.BITS)]
    if not spans:
        return [SimData(0, datatype=DataType.INVALID)]
    merged: list[tuple[int, int]] = []
    for start, n in spans:
        if merged and start - (merged[-1][0] + merged[-1][1]) <= _GAP_FILL:
            merged[-1] = (merged[-1][0], start + n - merged[-1][0])
        else:
            merged.append((start, n))
    return [SimData(start, count=n, values=0, datatype=DataType.REGISTERS) for start, n in merged]
