"""Configured signals in wire terms, and how they are grouped into block reads. Pure.

`resolve_signal` looks a config signal up once (through its device's profile when it names a
channel) and gives a `SignalSpec`: function, address, data type, word order, the module's raw
range and codes, the channel's own status register. `group_blocks` puts neighbouring
signals of one function of a device into as few requests as its limits allow. Nothing here
talks to a socket or a clock.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from guidelube.io.bus import BIT_FUNCTIONS
from guidelube.io.codec import register_count
from guidelube.profiles import RawRange, ResolvedRangeCheck, ResolvedStatus

if TYPE_CHECKING:
    from guidelube.config.io import DeviceConfig, IoConfig, SignalConfig


@dataclass(frozen=True)
class SignalSpec:
    """A configured signal resolved to wire terms (profile channels looked up once)."""

    name: str
    cfg: SignalConfig
    device: str
    function: str  # where it is read
    address: int
    data_type: str
    word_order: str
    raw_range: RawRange | None
    open_circuit_raw: tuple[int, ...]
    over_range_raw: tuple[int, ...]
    unit: str
    writable: bool
    write_function: str
    write_address: int
    # Status bits in the value word (WAGO 750-455) and a per-channel status kept apart
    # (ADAM-6018 burn-out flag, E1240 AI status), from the profile.
    value_mask: int | None = None
    fault_bits: int | None = None
    status: ResolvedStatus | None = None
    # a 4-20 mA loop: the module's own over-range / wire-break codes mean a loop fault; the
    # NAMUR NE 43 band (low, high) in mA is judged above io (guidelube.inputs)
    ne43: tuple[float, float] | None = None
    # set on the internal probe that reads another signal's status
    status_of: str | None = None
    # raw codes meaning below the module's range (ADAM-6018: 0x0000)
    under_range_raw: tuple[int, ...] = ()
    # where the module says which range the channel is set to (checked at start)
    range_check: ResolvedRangeCheck | None = None

    @property
    def width(self) -> int:
        """Registers (or bits) the signal occupies."""
        if self.function in BIT_FUNCTIONS or self.status_of is not None:
            return 1
        n = register_count(self.data_type)  # type: ignore[arg-type]
        return n * self.cfg.waveform.samples if self.cfg.waveform is not None else n


@dataclass
class Block:
    """One read request: `count` registers or bits of one function from `start`."""

    function: str
    start: int
    count: int
    signals: list[SignalSpec] = field(default_factory=list)


def status_probe(sig: SignalSpec) -> SignalSpec:
    """An internal signal reading `sig`'s status register or flag in the same poll."""
    st = sig.status
    assert st is not None
    return SignalSpec(
        name=f"{sig.name}#status",
        cfg=sig.cfg,
        device=sig.device,
        function=st.function,
        address=st.address,
        data_type="bool" if st.function in BIT_FUNCTIONS else "uint16",
        word_order="ABCD",
        raw_range=None,
        open_circuit_raw=(),
        over_range_raw=(),
        unit="",
        writable=False,
        write_function=st.function,
        write_address=st.address,
        status_of=sig.name,
    )


def resolve_signal(name: str, sig: SignalConfig, dev: DeviceConfig, io: IoConfig) -> SignalSpec:
    """The wire terms of one config signal (its profile channel looked up)."""
    if sig.channel is not None:
        assert dev.profile is not None  # checked by the config
        ch = io.profile(dev.profile).resolve(sig.group, sig.channel, sig.input_range)
        read_fn = ch.readback_function or ch.function
        read_addr = ch.readback_address if ch.readback_address is not None else ch.address
        rng = ch.raw_range
        unit = sig.unit or (
            rng.unit if rng is not None and sig.scale == 1 and sig.offset == 0 else ""
        )
        oc = ch.open_circuit_raw + (
            (sig.open_circuit_raw,) if sig.open_circuit_raw is not None else ()
        )
        ne43_on = ch.is_current_loop if sig.ne43 is None else sig.ne43
        return SignalSpec(
            name=name,
            cfg=sig,
            device=sig.device,
            function=read_fn,
            address=read_addr,
            data_type=ch.data_type,
            word_order=ch.word_order,
            raw_range=rng,
            open_circuit_raw=oc,
            over_range_raw=ch.over_range_raw,
            unit=unit,
            writable=ch.writable,
            write_function=ch.function,
            write_address=ch.address,
            value_mask=ch.value_mask,
            fault_bits=ch.fault_bits,
            status=ch.status,
            ne43=(sig.ne43_low_ma, sig.ne43_high_ma) if ne43_on else None,
            under_range_raw=ch.under_range_raw,
            range_check=ch.range_check,
        )
    assert sig.function is not None and sig.address is not None
    return SignalSpec(
        name=name,
        cfg=sig,
        device=sig.device,
        function=sig.function,
        address=sig.address,
        data_type=sig.resolved_data_type,
        word_order=sig.word_order,
        raw_range=None,
        open_circuit_raw=(sig.open_circuit_raw,) if sig.open_circuit_raw is not None else (),
        over_range_raw=(),
        unit=sig.unit,
        writable=sig.function == "coil",
        write_function=sig.function,
        write_address=sig.address,
    )


def resolve_signals(io: IoConfig) -> dict[str, SignalSpec]:
    """Every signal of an [io] config in wire terms."""
    return {
        name: resolve_signal(name, sig, io.devices[sig.device], io)
        for name, sig in io.signals.items()
    }


def group_blocks(sigs: list[SignalSpec], dev: DeviceConfig, merge_gaps: bool) -> list[Block]:
    """Block reads: neighbouring signals of one function in one request, within limits."""
    blocks: list[Block] = []
    by_fn: dict[str, list[SignalSpec]] = {}
    for sig in sigs:
        by_fn.setdefault(sig.function, []).append(sig)
    for fn, group in by_fn.items():
        limit = dev.max_block_bits if fn in BIT_FUNCTIONS else dev.max_block_registers
        gap_allowed = dev.max_gap_registers if merge_gaps else 0
        current: Block | None = None
        for sig in sorted(group, key=lambda s: (s.address, s.width)):
            end = sig.address + sig.width
            if current is not None:
                cur_end = current.start + current.count
                if (
                    sig.address - cur_end <= gap_allowed
                    and max(end, cur_end) - current.start <= limit
                ):
                    current.count = max(end, cur_end) - current.start
                    current.signals.append(sig)
                    continue
            current = Block(fn, sig.address, sig.width, [sig])
            blocks.append(current)
    return blocks
