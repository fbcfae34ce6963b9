"""Words read for a signal -> a `Reading`: decoding, the module's own codes, scaling. Pure.

It knows what a module says in its words (an open-circuit code, an over-range code, WAGO
750-455 status bits, a non-finite float) and turns counts into the module's unit and then
the signal's (scale, offset, valid range). It does not condition: the NAMUR NE 43 band of a
4-20 mA loop and a waveform's peak-to-peak are judged above io on the values this gives
(`Reading.module_value`, `Reading.samples`; guidelube.inputs with guidelube.core).
"""

from __future__ import annotations

import math

from guidelube.io.bus import BIT_FUNCTIONS
from guidelube.io.codec import decode, register_count
from guidelube.io.quality import Quality, Reading
from guidelube.io.signals import SignalSpec


def decode_reading(sig: SignalSpec, raw_words: list[int], ts: float) -> Reading:
    """The reading of one signal from the words (or bits) read for it at epoch `ts`."""
    cfg = sig.cfg
    if cfg.waveform is not None:
        return _decode_waveform(sig, raw_words, ts)
    if sig.function in BIT_FUNCTIONS:
        state = bool(raw_words[0]) != cfg.invert
        return Reading(sig.name, state, sig.unit, Quality.good, ts, raw=float(raw_words[0]))
    if cfg.bit is not None:
        state = bool((raw_words[0] >> cfg.bit) & 1) != cfg.invert
        return Reading(sig.name, state, sig.unit, Quality.good, ts, raw=float(raw_words[0]))
    raw = decode(raw_words, sig.data_type, sig.word_order)  # type: ignore[arg-type]
    if not math.isfinite(raw):
        return Reading(sig.name, None, sig.unit, Quality.out_of_range, ts, f"raw value {raw}", raw)
    if raw.is_integer() and int(raw) in sig.open_circuit_raw:
        return Reading(
            sig.name, None, sig.unit, Quality.open_circuit, ts,
            f"open-circuit code {int(raw)}", raw,
        )
    if raw.is_integer() and int(raw) in sig.over_range_raw:
        if sig.ne43 is not None:
            # a 4-20 mA loop above the module's range: a short or a transmitter signalling
            # its fault (NE 43, >= 21 mA) cannot be told from saturation: not a value
            return Reading(
                sig.name, None, sig.unit, Quality.loop_fault, ts,
                f"over-range code {int(raw)} (above 20 mA: short circuit, failed transmitter "
                "or saturated)",
            )
        return Reading(
            sig.name, None, sig.unit, Quality.out_of_range, ts,
            f"over-range code {int(raw)}", raw,
        )
    if raw.is_integer() and int(raw) in sig.under_range_raw:
        # below the module's range (ADAM-6018: 0x0000): not the range's bottom value
        quality = Quality.loop_fault if sig.ne43 is not None else Quality.out_of_range
        return Reading(sig.name, None, sig.unit, quality, ts,
                       f"under-range code {int(raw)}", raw if quality is Quality.out_of_range
                       else None)
    if sig.fault_bits is not None and int(raw) & sig.fault_bits:
        return _flagged(sig, int(raw), ts)
    if sig.value_mask is not None:
        raw = float(int(raw) & sig.value_mask)
    eng = sig.raw_range.to_engineering(raw) if sig.raw_range is not None else raw
    value = eng * cfg.scale + cfg.offset
    if cfg.valid_min is not None and value < cfg.valid_min:
        return Reading(
            sig.name, value, sig.unit, Quality.out_of_range, ts,
            f"below valid_min {cfg.valid_min:g}", raw, module_value=eng,
        )
    if cfg.valid_max is not None and value > cfg.valid_max:
        return Reading(
            sig.name, value, sig.unit, Quality.out_of_range, ts,
            f"above valid_max {cfg.valid_max:g}", raw, module_value=eng,
        )
    return Reading(sig.name, value, sig.unit, Quality.good, ts, raw=raw, module_value=eng)


def _flagged(sig: SignalSpec, raw: int, ts: float) -> Reading:
    """A word whose status bits are set (WAGO 750-455 B0/B1): where its value bits sit in
    the raw range says which way the module left its range."""
    value_bits = raw & (sig.value_mask if sig.value_mask is not None else 0xFFFF)
    rng = sig.raw_range
    top = max(rng.raw) if rng is not None else 0xFFFF
    bits = raw & (sig.fault_bits or 0)
    quality = Quality.loop_fault if sig.ne43 is not None else Quality.open_circuit
    if value_bits >= top:
        return Reading(
            sig.name, None, sig.unit,
            Quality.loop_fault if sig.ne43 is not None else Quality.out_of_range, ts,
            f"over-range flag (raw 0x{raw:04X}, status bits 0x{bits:X})",
        )
    return Reading(
        sig.name, None, sig.unit, quality, ts,
        f"under-range or wire-break flag (raw 0x{raw:04X}, status bits 0x{bits:X})",
    )


def _decode_waveform(sig: SignalSpec, raw_words: list[int], ts: float) -> Reading:
    """A sample block -> its scaled samples (the peak-to-peak is taken above io)."""
    cfg = sig.cfg
    wf = cfg.waveform
    assert wf is not None
    n = register_count(sig.data_type)  # type: ignore[arg-type]
    values: list[float] = []
    for i in range(wf.samples):
        raw = decode(raw_words[i * n : (i + 1) * n], sig.data_type, sig.word_order)  # type: ignore[arg-type]
        if not math.isfinite(raw):
            return Reading(
                sig.name, None, sig.unit, Quality.out_of_range, ts, f"sample {i} is {raw}"
            )
        if raw.is_integer() and int(raw) in sig.open_circuit_raw:
            return Reading(
                sig.name, None, sig.unit, Quality.open_circuit, ts, f"sample {i}: open-circuit code"
            )
        eng = sig.raw_range.to_engineering(raw) if sig.raw_range is not None else raw
        values.append(eng * cfg.scale + cfg.offset)
    return Reading(sig.name, None, sig.unit, Quality.good, ts, f"{wf.samples} samples",
                   samples=tuple(values))
