"""The words a simulated module puts on the wire for one request: signal values through
their points (guidelube_tools.sim.register_map), unwired channels' fill, per-channel status
(ADAM-6018 burn-out flags, ioLogik E1240 AI status), the faults that replace values, and the
registers of the module emulation (watchdog, range codes). Pure functions of the machine's
values at the moment of the request; the server (server.py) calls them.
"""

from __future__ import annotations

import math
from typing import Any

from guidelube_tools.sim.faults import FaultSet
from guidelube_tools.sim.register_map import DeviceMap, Point, StatusPoint

WAVEFORM_HZ = 40.0
# ioLogik E1240: below the burn-out value (web console, default 2 mA) a current input is
# burnt out (its AI status reads 1)
E1240_BURN_OUT_MA = 2.0


def refresh_words(dm: DeviceMap, table: str, start: int, registers: list[int],
                  values: dict[str, Any], faults: FaultSet, coils: dict[int, bool],
                  extra: dict[int, int], t: float) -> None:
    """Rewrite the requested block (`registers`, from `start`) of one table of a device from
    the machine's `values`: signal points, unwired fill, channel statuses, the faults that
    replace values, the coils written, and `extra` holding registers (the watchdog's, the
    range codes) as the module emulation shows them."""
    if table in ("c", "d"):
        bits: dict[int, bool] = {}
        if table == "c":
            bits.update(coils)
        for p in dm.points:
            if p.table == table:
                bits[p.address] = bool(values.get(p.signal, False)) != p.invert
        for (st_table, addr), sp in dm.statuses.items():
            if st_table == table:
                bits[addr] = bool(status_code(dm, sp, values, faults))
        for addr, on in bits.items():
            w, b = addr // 16 - start, addr % 16
            if 0 <= w < len(registers):
                registers[w] = (registers[w] | (1 << b)) if on else (registers[w] & ~(1 << b))
        return
    for addr, word in dm.fill.get(table, {}).items():
        _put(registers, addr - start, word)
    for p in dm.points:
        if p.table != table:
            continue
        v = values.get(p.signal)
        loop = faults.get("loop-current", p.signal)
        if v is None and loop is None:
            continue
        if faults.has("thermocouple-open", p.signal) and p.open_circuit_raw:
            words = p.code_words(p.open_circuit_raw[0]) * p.samples
        elif faults.has("thermocouple-open", p.signal) and p.range_eng is not None:
            # no burn-out code: the value drifts up-scale, the module's flag says why
            words = p.module_words(max(p.range_eng))
        elif loop is not None and p.range_raw is not None:
            words = p.module_words(loop.seconds or 0.0)
        elif p.bit is not None:
            i = p.address - start
            if 0 <= i < len(registers):
                mask = 1 << p.bit
                on = bool(v) != p.invert
                registers[i] = (registers[i] | mask) if on else (registers[i] & ~mask)
            continue
        elif p.samples > 1:
            words = [
                w for x in waveform_samples(p, float(v), t) for w in p.raw_words(x)
            ]
        else:
            words = p.raw_words(v)
        for i, word in enumerate(words):
            _put(registers, p.address - start + i, word)
    for (st_table, addr), sp in dm.statuses.items():
        if st_table == table:
            _put(registers, addr - start, status_code(dm, sp, values, faults))
    for addr, word in extra.items():
        _put(registers, addr - start, word)


def status_code(dm: DeviceMap, sp: StatusPoint, values: dict[str, Any],
                faults: FaultSet) -> int:
    """A channel's status as the module reports it: a burn-out flag (1: no thermocouple
    signal), or an ioLogik E1240 AI status (0 normal, 2 over range above 20 mA; on the
    4-20 mA range in burn-out mode: 1 burn-out below 2 mA, 3 under range below 4 mA)."""
    if sp.signal is None:
        return 1 if sp.kind == "flag" else 0  # unwired: no thermocouple / no range
    if sp.kind == "flag":
        return 1 if faults.has("thermocouple-open", sp.signal) else 0
    point = next((p for p in dm.points_of(sp.signal) if p.range_raw is not None), None)
    if point is None or not point.current_loop:
        return 0
    loop = faults.get("loop-current", sp.signal)
    if loop is not None:
        ma = loop.seconds or 0.0
    else:
        v = values.get(sp.signal)
        if v is None:
            return 0
        ma = point.module_value(float(v))
    if ma > 20.0:
        return 2
    four_to_twenty = point.range_eng is not None and min(point.range_eng) == 4.0
    if four_to_twenty and ma < E1240_BURN_OUT_MA:
        return 1
    if four_to_twenty and ma < 4.0:
        return 3
    return 0


def waveform_samples(p: Point, p2p: float, now: float) -> list[float]:
    """The last `p.samples` samples up to `now` of a phase current whose peak-to-peak is
    `p2p`: a sine of WAVEFORM_HZ (fast enough that one window of the conditioning holds a
    full period), continuous in absolute time so consecutive blocks join up."""
    n, fs = p.samples, p.sample_rate_hz
    amp = p2p / 2.0
    return [amp * math.sin(2 * math.pi * WAVEFORM_HZ * (now - (n - 1 - k) / fs)) for k in range(n)]


def _put(registers: list[int], index: int, word: int) -> None:
    if 0 <= index < len(registers):
        registers[index] = word
