"""The simulator's register map: which register of which device carries which signal, and how
an engineering value becomes the raw words a real module would put there.

It is built from the same [io] section the controller reads (buses, devices with their
profiles, signals), so the simulator is the controller's wiring's virtual twin: a signal
"channel 0 of group ai of an adam-6017 on device 1, scale 100" is served as the raw counts an
ADAM-6017 gives for that voltage. Encoding is the exact inverse of the conversion the
profiles document (guidelube.io.profiles), words through guidelube.io.codec.encode. Every
channel of every group of a device's profile exists on the wire (unwired thermocouple
channels read the open-circuit code, unwired analog inputs 0 V); raw-addressed signals (a
PLC) get exactly their registers. A module's watchdog and range-code registers are not
here: the module emulation builds them from the module's manual (manuals.py, wago.py), so
that the profile being checked is not its own proof.

A profile channel knows its module's own range (raw counts over mA, V or C), so a value is
served as the module would show it, out of its range too: a 4-20 mA loop below 4 mA reads
what the module shows below 4 mA (a WAGO 750-455 0x0003, its status bits), and per-channel
status (ADAM-6018 burn-out flags, ioLogik E1240 AI status) is served beside the value.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from guidelube.config.io import IoConfig, SignalConfig
from guidelube.errors import ConfigError
from guidelube.io.codec import encode, register_count
from guidelube.io.profiles import DeviceProfile, ResolvedChannel, WatchdogSpec

TABLE_OF_FUNCTION = {
    "coil": "c",
    "discrete_input": "d",
    "holding_register": "h",
    "input_register": "i",
}
TABLE_OF_CODE = {1: "c", 5: "c", 15: "c", 2: "d", 3: "h", 6: "h", 16: "h", 22: "h", 23: "h", 4: "i"}
_INT_LIMITS = {
    "int16": (-32768, 32767),
    "uint16": (0, 65535),
    "int32": (-(2**31), 2**31 - 1),
    "uint32": (0, 2**32 - 1),
}


@dataclass(frozen=True)
class Point:
    """One signal at one place on the wire (an output read back elsewhere has two)."""

    signal: str
    table: str  # c, d, h, i
    address: int
    words: int  # registers it spans (1 for a bit)
    data_type: str
    to_raw: Callable[[float], float]  # engineering value -> raw number before encoding
    word_order: str = "ABCD"
    bit: int | None = None  # a bool packed in a register
    open_circuit_raw: tuple[int, ...] = ()
    writable: bool = False
    # engineering units per raw count (0 for floats and bits): the wire's resolution
    resolution: float = 0.0
    invert: bool = False  # a normally-closed contact: the wire shows the opposite
    # A waveform block: `samples` consecutive values sampled at `sample_rate_hz`, the
    # signal's value being their peak-to-peak (guidelube.config.io.WaveformConfig).
    samples: int = 1
    sample_rate_hz: float = 1000.0
    # The module's own range of a profile channel: value -> module units (mA, V, C) ->
    # raw counts, clamped and flagged as the module does it.
    scale: float = 1.0
    offset: float = 0.0
    range_raw: tuple[float, float] | None = None
    range_eng: tuple[float, float] | None = None
    range_unit: str = ""
    value_mask: int | None = None
    fault_bits: int | None = None

    @property
    def current_loop(self) -> bool:
        return self.range_unit == "mA"

    def module_value(self, value: float) -> float:
        """The value in the module's own unit (the loop current of a current input)."""
        return (float(value) - self.offset) / self.scale

    def module_words(self, module_value: float) -> list[int]:
        """What the module puts on the wire for this value in its own unit, out of its range
        too (clamped, or the module's status bits set)."""
        assert self.range_raw is not None and self.range_eng is not None
        (r0, r1), (e0, e1) = self.range_raw, self.range_eng
        raw = r0 + (module_value - e0) * (r1 - r0) / (e1 - e0)
        if self.data_type.startswith("float"):
            return encode(raw, self.data_type, self.word_order)
        lo, hi = min(r0, r1), max(r0, r1)
        if self.fault_bits is not None:
            keep = self.value_mask if self.value_mask is not None else 0xFFFF
            step = (~keep) & 0x7FFF  # the non-value bits below the sign
            if raw < lo - 0.5:
                return encode(float(int(lo) | self.fault_bits), self.data_type, self.word_order)
            if raw > hi + step:
                return encode(float(int(hi) | step), self.data_type, self.word_order)
        if not math.isfinite(raw):
            raw = hi
        elif self.current_loop:
            # a current input's range is the module's whole scale: it clamps there (a
            # thermocouple's "range" may be only its slope, 0.1 C per digit)
            raw = float(min(max(round(raw), lo), hi))
        else:
            raw = float(round(raw))
        if self.data_type in _INT_LIMITS:
            ilo, ihi = _INT_LIMITS[self.data_type]
            raw = float(min(max(raw, ilo), ihi))
        if self.value_mask is not None:
            raw = float(int(raw) & self.value_mask)
        return encode(raw, self.data_type, self.word_order)

    @property
    def is_bit(self) -> bool:
        return self.table in ("c", "d")

    @property
    def span(self) -> int:
        """Registers (or bits) the point covers."""
        return self.words * self.samples

    def raw_words(self, value: float | bool) -> list[int]:
        if isinstance(value, bool) and self.invert:
            value = not value
        if self.is_bit:
            return [1 if value else 0]
        if self.bit is not None:
            return [(1 << self.bit) if value else 0]
        if self.range_raw is not None:
            return self.module_words(self.module_value(float(value)))
        raw = self.to_raw(float(value))
        if self.data_type in _INT_LIMITS:
            lo, hi = _INT_LIMITS[self.data_type]
            raw = float(min(max(round(raw), lo), hi)) if math.isfinite(raw) else float(hi)
        return encode(raw, self.data_type, self.word_order)

    def code_words(self, raw: int) -> list[int]:
        """The words of a raw code (an open-circuit code)."""
        return encode(float(raw), self.data_type, self.word_order)


@dataclass(frozen=True)
class StatusPoint:
    """A channel's status beside its value: a burn-out flag (a coil, ADAM-6018) or an AI
    status register (ioLogik E1240: 0 normal, 1 burn-out, 2 over range, 3 under range)."""

    table: str
    address: int
    kind: str  # "flag" or "ai_status"
    signal: str | None = None  # None: an unwired channel


@dataclass
class DeviceMap:
    name: str
    device_id: int
    bus: str
    profile: DeviceProfile | None
    points: list[Point] = field(default_factory=list)
    # fixed words of unwired channels, by table and address
    fill: dict[str, dict[int, int]] = field(default_factory=dict)
    # every address that exists, by table
    addresses: dict[str, set[int]] = field(default_factory=dict)
    statuses: dict[tuple[str, int], StatusPoint] = field(default_factory=dict)

    @property
    def watchdog(self) -> WatchdogSpec | None:
        return self.profile.watchdog if self.profile is not None else None

    def add_address(self, table: str, address: int, words: int = 1) -> None:
        self.addresses.setdefault(table, set()).update(range(address, address + words))

    def spans(self, table: str) -> list[tuple[int, int]]:
        """Contiguous (start, count) runs of existing addresses."""
        addrs = sorted(self.addresses.get(table, ()))
        out: list[tuple[int, int]] = []
        for a in addrs:
            if out and out[-1][0] + out[-1][1] == a:
                out[-1] = (out[-1][0], out[-1][1] + 1)
            else:
                out.append((a, 1))
        return out

    def points_of(self, signal: str) -> list[Point]:
        return [p for p in self.points if p.signal == signal]


def _channel_to_raw(
    ch: ResolvedChannel, sig: SignalConfig
) -> tuple[Callable[[float], float], float]:
    rng = ch.raw_range
    scale, offset = sig.scale, sig.offset
    if rng is None:
        return (lambda v: (v - offset) / scale), 0.0 if ch.data_type.startswith("float") else abs(
            scale
        )
    (r0, r1), (e0, e1) = rng.raw, rng.eng

    def to_raw(v: float) -> float:
        eng = (v - offset) / scale
        return r0 + (eng - e0) * (r1 - r0) / (e1 - e0)

    if ch.data_type.startswith("float"):
        return to_raw, 0.0
    return to_raw, abs(scale * (e1 - e0) / (r1 - r0))


def _group_fill(profile: DeviceProfile, dm: DeviceMap) -> None:
    """Every channel of every group exists; unwired ones read a neutral value."""
    for gname, g in profile.groups.items():
        table = TABLE_OF_FUNCTION[g.function]
        words = 1 if g.data_type == "bool" else register_count(g.data_type)
        for chn in range(g.count):
            addr = g.address + chn * g.stride
            dm.add_address(table, addr, words)
            if g.readback_address is not None and g.readback_function is not None:
                dm.add_address(
                    TABLE_OF_FUNCTION[g.readback_function], g.readback_address + chn * g.stride
                )
            if g.status is not None:  # the module always has it; it reads 0 when normal
                st_table = TABLE_OF_FUNCTION[g.status.function]
                st_addr = g.status.address + chn * g.status.stride
                dm.add_address(st_table, st_addr)
                kind = "flag" if st_table in ("c", "d") else "ai_status"
                dm.statuses[(st_table, st_addr)] = StatusPoint(st_table, st_addr, kind)
            if g.data_type == "bool":
                continue
            words_of: list[int]
            if g.kind == "thermocouple_input" and g.open_circuit_raw:
                words_of = encode(float(g.open_circuit_raw[0]), g.data_type, g.word_order)
            elif g.default_range is not None:
                rng = g.ranges[g.default_range]
                unwired = Point(
                    signal="", table=table, address=addr, words=words, data_type=g.data_type,
                    to_raw=float, word_order=g.word_order, range_raw=rng.raw,
                    range_eng=rng.eng, range_unit=rng.unit, value_mask=g.value_mask,
                    fault_bits=g.fault_bits,
                )
                # an unwired current loop carries 0 mA, a voltage 0 V; an unwired
                # thermocouple reads full scale (burn-out up-scale) and sets its flag
                if g.kind == "thermocouple_input":
                    module_value = max(rng.eng)
                else:
                    module_value = 0.0
                words_of = unwired.module_words(module_value)
            else:
                words_of = encode(0.0, g.data_type, g.word_order)
            for i, w in enumerate(words_of):
                dm.fill.setdefault(table, {})[addr + i] = w
        _ = gname
    # the watchdog's registers are the module emulation's, from its manual (server.py,
    # wago.py), not the profile's: the profile is what is being checked


def _linear(scale: float, offset: float) -> Callable[[float], float]:
    def to_raw(v: float) -> float:
        return (v - offset) / scale

    return to_raw


def _waveform(sig: SignalConfig) -> dict[str, Any]:
    if sig.waveform is None:
        return {}
    return {"samples": sig.waveform.samples, "sample_rate_hz": sig.waveform.sample_rate_hz}


def build_register_map(io: IoConfig, bus: str | None = None) -> list[DeviceMap]:
    """The devices (of one bus, or of all) with every signal's points."""
    if not io.devices:
        raise ConfigError("[io] has no devices: nothing to simulate")
    if bus is not None and bus not in io.buses:
        raise ConfigError(f"bus {bus!r}: no such bus (have: {', '.join(sorted(io.buses))})")
    maps: dict[str, DeviceMap] = {}
    by_id: dict[int, str] = {}
    for name, dev in io.devices.items():
        if bus is not None and dev.bus != bus:
            continue
        if dev.device_id in by_id:
            raise ConfigError(
                f"[io.devices] {by_id[dev.device_id]} and {name} both have device_id "
                f"{dev.device_id}: serve one bus at a time (--bus)"
            )
        by_id[dev.device_id] = name
        profile = io.profile(dev.profile) if dev.profile else None
        dm = DeviceMap(name=name, device_id=dev.device_id, bus=dev.bus, profile=profile)
        if profile is not None:
            _group_fill(profile, dm)
        maps[name] = dm
    for sig_name, sig in io.signals.items():
        dm_or_none = maps.get(sig.device)
        if dm_or_none is None:
            continue  # a device of another bus
        dm = dm_or_none
        if sig.channel is not None:
            assert dm.profile is not None  # IoConfig checked it
            ch = dm.profile.resolve(sig.group, sig.channel, sig.input_range)
            table = TABLE_OF_FUNCTION[ch.function]
            to_raw, res = _channel_to_raw(ch, sig)
            words = 1 if ch.data_type == "bool" else register_count(ch.data_type)
            rng = ch.raw_range
            module: dict[str, Any] = {}
            if rng is not None and sig.waveform is None:
                module = {
                    "scale": sig.scale, "offset": sig.offset, "range_raw": rng.raw,
                    "range_eng": rng.eng, "range_unit": rng.unit,
                    "value_mask": ch.value_mask, "fault_bits": ch.fault_bits,
                }
            if ch.status is not None:
                st_table = TABLE_OF_FUNCTION[ch.status.function]
                kind = "flag" if st_table in ("c", "d") else "ai_status"
                dm.add_address(st_table, ch.status.address)
                dm.statuses[(st_table, ch.status.address)] = StatusPoint(
                    st_table, ch.status.address, kind, sig_name
                )
            dm.points.append(
                Point(
                    signal=sig_name,
                    table=table,
                    address=ch.address,
                    words=words,
                    data_type=ch.data_type,
                    to_raw=to_raw,
                    word_order=ch.word_order,
                    open_circuit_raw=ch.open_circuit_raw,
                    writable=ch.writable,
                    resolution=res,
                    invert=sig.invert,
                    **_waveform(sig),
                    **module,
                )
            )
            dm.add_address(table, ch.address, dm.points[-1].span)
            if ch.readback_address is not None and ch.readback_function is not None:
                rb_table = TABLE_OF_FUNCTION[ch.readback_function]
                dm.points.append(
                    Point(
                        signal=sig_name,
                        table=rb_table,
                        address=ch.readback_address,
                        words=1,
                        data_type="bool",
                        to_raw=float,
                        invert=sig.invert,
                    )
                )
                dm.add_address(rb_table, ch.readback_address)
        else:
            assert sig.function is not None and sig.address is not None
            table = TABLE_OF_FUNCTION[sig.function]
            dtype = sig.resolved_data_type
            words = 1 if dtype == "bool" else register_count(dtype)
            scale, offset = sig.scale, sig.offset
            dm.points.append(
                Point(
                    signal=sig_name,
                    table=table,
                    address=sig.address,
                    words=words,
                    data_type=dtype if dtype != "bool" else "bool",
                    to_raw=_linear(scale, offset),
                    word_order=sig.word_order,
                    bit=sig.bit,
                    open_circuit_raw=(sig.open_circuit_raw,)
                    if sig.open_circuit_raw is not None
                    else (),
                    writable=sig.function in ("coil", "holding_register"),
                    resolution=0.0 if dtype.startswith("float") or dtype == "bool" else abs(scale),
                    invert=sig.invert,
                    **_waveform(sig),
                )
            )
            dm.add_address(table, sig.address, dm.points[-1].span)
    return list(maps.values())
