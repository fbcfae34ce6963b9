"""Register codecs: Modbus 16-bit registers <-> numbers, for every data type and word order.

Word orders name the four bytes of a 32-bit value A (most significant) .. D (least) in the
order they arrive on the wire:

- ``ABCD`` big-endian, high word first (the Modbus specification's own order);
- ``CDAB`` low word first, bytes in a word big-endian (most PLCs and many gateways);
- ``BADC`` high word first, bytes in each word swapped;
- ``DCBA`` fully little-endian.

For 64-bit values the same two choices are applied: "high word first" (ABCD, BADC) or "low
word first" (CDAB, DCBA, all four words reversed), bytes swapped in each word or not. For
16-bit values only the byte swap applies (BADC and DCBA swap the two bytes). Pure functions;
the simulator uses `encode` to serve exactly what the adapter's `decode` reads.
"""

from __future__ import annotations

import math
import struct
from typing import Final

from guidelube.errors import InputRefused
from guidelube.profiles import DataType, WordOrder

REGISTER_COUNT: Final[dict[str, int]] = {
    "bool": 1,
    "int16": 1,
    "uint16": 1,
    "int32": 2,
    "uint32": 2,
    "float32": 2,
    "float64": 4,
}

_STRUCT: Final[dict[str, str]] = {
    "int16": ">h",
    "uint16": ">H",
    "int32": ">i",
    "uint32": ">I",
    "float32": ">f",
    "float64": ">d",
}


class CodecError(InputRefused, ValueError):
    """Registers that cannot be decoded as asked (wrong count, value out of range): a
    device's reply is untrusted input like any other (a ValueError too, for callers that
    catch that)."""


def register_count(data_type: DataType) -> int:
    return REGISTER_COUNT[data_type]


def _swap_bytes(word: int) -> int:
    return ((word & 0xFF) << 8) | (word >> 8)


def _to_wire(words_big: list[int], word_order: WordOrder) -> list[int]:
    """Big-endian words (high word first) -> the order on the wire (an involution)."""
    words = list(words_big)
    if word_order in ("CDAB", "DCBA") and len(words) > 1:
        words.reverse()
    if word_order in ("BADC", "DCBA"):
        words = [_swap_bytes(w) for w in words]
    return words


def decode(registers: list[int], data_type: DataType, word_order: WordOrder = "ABCD") -> float:
    """The number held in `registers` (exactly register_count(data_type) of them)."""
    n = REGISTER_COUNT[data_type]
    if len(registers) != n:
        raise CodecError(f"{data_type} needs {n} registers, got {len(registers)}")
    for r in registers:
        if not 0 <= r <= 0xFFFF:
            raise CodecError(f"register value {r} is not 16-bit")
    if data_type == "bool":
        return float(registers[0] != 0)
    words = _to_wire(list(registers), word_order)  # the map is its own inverse
    raw = b"".join(w.to_bytes(2, "big") for w in words)
    value = struct.unpack(_STRUCT[data_type], raw)[0]
    return float(value)


def encode(value: float, data_type: DataType, word_order: WordOrder = "ABCD") -> list[int]:
    """Registers that `decode` turns back into `value` (integers must fit the type)."""
    if data_type == "bool":
        return [1 if value else 0]
    fmt = _STRUCT[data_type]
    if data_type.startswith("float"):
        packed = struct.pack(fmt, float(value))
    else:
        if not (isinstance(value, int) or (math.isfinite(value) and float(value).is_integer())):
            raise CodecError(f"{value} is not an integer for {data_type}")
        try:
            packed = struct.pack(fmt, int(value))
        except struct.error:
            raise CodecError(f"{value} does not fit {data_type}") from None
    words = [int.from_bytes(packed[i : i + 2], "big") for i in range(0, len(packed), 2)]
    return _to_wire(words, word_order)
