"""The box's inputs as the control loop uses them: the Modbus adapter's readings, conditioned.

io decodes and scales (guidelube.io); conditioning is core, fed with values
(guidelube.core). This layer sits above both and joins them: a 4-20 mA loop outside its
NAMUR NE 43 band is a loop fault, not a value (`core.ne43.ne43_fault` on the loop current the
adapter read, `Reading.module_value`), and a waveform block becomes its filtered
peak-to-peak (`core.conditioning.block_p2p_a` on `Reading.samples`). Everything else is the
adapter's, passed through: `ConditionedIO` offers the adapter's whole API.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import replace
from typing import TYPE_CHECKING, Any

from guidelube.core.ne43 import ne43_fault
from guidelube.io.adapter import ModbusIO
from guidelube.io.quality import Quality, Reading

if TYPE_CHECKING:
    from guidelube.clock import Clock
    from guidelube.config.io import IoConfig

# a value that came and may be judged by its NE 43 band (a failed read stays what it is)
_JUDGED = (Quality.good, Quality.out_of_range)


def condition(io: ModbusIO, reading: Reading) -> Reading:
    """One reading of the adapter, conditioned (see the module docstring)."""
    spec = io.signal_spec(reading.name)
    if reading.samples is not None:
        return _peak_to_peak(spec.cfg, reading)
    if spec.ne43 is not None and reading.quality in _JUDGED and reading.module_value is not None:
        fault = ne43_fault(reading.module_value, *spec.ne43)
        if fault is not None:
            return Reading(reading.name, None, reading.unit, Quality.loop_fault,
                           reading.timestamp, fault, mono=reading.mono)
    return reading


def _peak_to_peak(cfg: Any, reading: Reading) -> Reading:
    """A waveform block -> its filtered peak-to-peak (the largest over the block's windows)."""
    from guidelube.core.conditioning import block_p2p_a

    wf = cfg.waveform
    assert wf is not None and reading.samples is not None
    p2p = block_p2p_a(
        reading.samples, sample_rate_hz=wf.sample_rate_hz, cutoff_hz=wf.lowpass_hz,
        window_s=wf.window_s,
    )
    value = float(p2p.max())
    if cfg.valid_max is not None and value > cfg.valid_max:
        return replace(reading, value=value, samples=None, quality=Quality.out_of_range,
                       detail=f"above valid_max {cfg.valid_max:g}")
    return replace(reading, value=value, samples=None, detail=f"p2p of {wf.samples} samples")


class ConditionedIO:
    """The adapter with its readings conditioned: `read`, `read_all` and `last` give
    conditioned readings; every other attribute is the adapter's own (`io`)."""

    def __init__(self, io: ModbusIO) -> None:
        self.io = io

    def read_all(self, *, force: bool = False) -> dict[str, Reading]:
        return self._conditioned(self.io.read_all(force=force))

    def read(self, names: Iterable[str], *, force: bool = False) -> dict[str, Reading]:
        return self._conditioned(self.io.read(names, force=force))

    def last(self, names: Iterable[str] | None = None) -> dict[str, Reading]:
        return self._conditioned(self.io.last(names))

    def _conditioned(self, readings: dict[str, Reading]) -> dict[str, Reading]:
        return {name: condition(self.io, r) for name, r in readings.items()}

    def __enter__(self) -> ConditionedIO:
        self.io.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.io.close()

    def __getattr__(self, name: str) -> Any:
        # open, close, write_coil, arm_watchdog, watchdog_status, ...: the adapter's
        return getattr(self.io, name)


def open_inputs(io_config: IoConfig, clock: Clock, **kwargs: Any) -> ConditionedIO:
    """The adapter for an [io] config with its readings conditioned (what `run` uses)."""
    return ConditionedIO(ModbusIO(io_config, clock, **kwargs))
