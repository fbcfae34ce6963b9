"""[io] section: buses, devices and named signals (owned by the Modbus I/O part).

The signal map says where each value the controller knows lives on the wire::

    [io.buses.cabinet]            # Modbus TCP
    type = "tcp"
    host = "192.168.1.20"
    port = 502

    [io.buses.rs485]              # Modbus RTU
    type = "rtu"
    port = "/dev/ttyUSB0"
    baudrate = 19200
    parity = "E"

    [io.devices.ai]
    bus = "cabinet"
    device_id = 1
    profile = "adam-6017"         # register map from guidelube/profiles/adam-6017.json

    [io.signals.z_current]        # by profile channel
    device = "ai"
    group = "ai"
    channel = 0
    input_range = "+-5V"
    scale = 100.0                 # clamp 0.01 V/A: volts x 100 = amps
    unit = "A"

    [io.signals.spindle_speed]    # raw registers
    device = "plc"
    function = "holding_register"
    address = 100                 # zero-based PDU address (manual's 40101)
    data_type = "float32"
    word_order = "CDAB"
    unit = "rpm"

Addresses are the zero-based addresses on the wire, never the 1-based "40001" notation of
manuals. Cross-references (a signal's device, a device's bus and profile, a profile channel)
are checked here so that a bad file fails at `config check`, not at the first poll.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Literal

from pydantic import Field, PrivateAttr, ValidationInfo, field_validator, model_validator
from pydantic_core import PydanticCustomError

from guidelube.config.base import Section

if TYPE_CHECKING:
    from guidelube.profiles import DeviceProfile

# Signal names the controller looks for; other names may be configured (for commissioning).
KNOWN_SIGNALS: tuple[str, ...] = (
    "z_current",
    "x_current",
    "spindle_current",
    "temp_ta",
    "temp_tb",
    "temp_tc",
    "temp_td",
    "pump_relay",
    "pressure_switch",
    "low_level_switch",
    "alarm_output",
    "spindle_speed",
    "feed",
    "depth_of_cut",
    "cutting",
    "ambient_temp",
    "pump_current",
)

Function = Literal["coil", "discrete_input", "input_register", "holding_register"]
DataType = Literal["bool", "int16", "uint16", "int32", "uint32", "float32", "float64"]
WordOrder = Literal["ABCD", "CDAB", "BADC", "DCBA"]
Name = Annotated[str, Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.-]+$")]


class TcpBus(Section):
    """A Modbus TCP bus (one connection to a coupler or gateway)."""

    type: Literal["tcp"]
    """Modbus TCP."""
    host: str = Field(min_length=1)
    """Host name or address of the module or gateway."""
    port: int = Field(502, ge=1, le=65_535)
    """TCP port."""
    connect_timeout_s: float = Field(2.0, gt=0, le=60)
    """Give up connecting after this, s (a dead host must not hold the loop for long)."""
    backoff_initial_s: float = Field(0.5, gt=0, le=60)
    """First wait before reconnecting after a failure, s (doubles up to backoff_max_s)."""
    backoff_max_s: float = Field(30.0, gt=0, le=3_600)
    """Longest wait between reconnection attempts, s."""


class RtuBus(Section):
    """A Modbus RTU bus (RS-485 serial line)."""

    type: Literal["rtu"]
    """Modbus RTU."""
    port: str = Field(min_length=1, description="serial device, e.g. /dev/ttyUSB0")
    baudrate: int = Field(19_200, ge=300, le=921_600)
    """Line speed, baud."""
    parity: Literal["N", "E", "O"] = "N"
    """Parity: none, even or odd."""
    stopbits: Literal[1, 2] = 1
    """Stop bits."""
    bytesize: Literal[7, 8] = 8
    """Data bits."""
    inter_frame_s: float | None = Field(None, ge=0, le=1)
    """Silence between frames, s. Absent: 3.5 character times, and 1.75 ms above 19200
    baud, as the Modbus serial line spec (V1.02, 2.5.1.1) says."""
    backoff_initial_s: float = Field(0.5, gt=0, le=60)
    """First wait before reopening the port after a failure, s (doubles up to backoff_max_s)."""
    backoff_max_s: float = Field(30.0, gt=0, le=3_600)
    """Longest wait between reopening attempts, s."""

    @property
    def pacing_s(self) -> float:
        if self.inter_frame_s is not None:
            return self.inter_frame_s
        if self.baudrate > 19_200:
            return 0.00175
        bits_per_char = 1 + self.bytesize + (0 if self.parity == "N" else 1) + self.stopbits
        return 3.5 * bits_per_char / self.baudrate


Bus = Annotated[TcpBus | RtuBus, Field(discriminator="type")]


class DeviceConfig(Section):
    """A Modbus device (an I/O module or a PLC) on a bus."""

    bus: Name
    """The [io.buses] entry the device is on."""
    device_id: int = Field(1, ge=0, le=255)
    """Modbus unit id: 1-247 on RTU; 0 and 248-255 are legal behind a TCP gateway."""
    timeout_s: float = Field(1.0, gt=0, le=30)
    """Wait for a reply this long, s."""
    retries: int = Field(1, ge=0, le=5)
    """Repeat a request that got no reply this many times."""
    profile: Name | None = None
    """Register map of the module (guidelube/profiles/NAME.json); absent: raw signals only."""
    max_gap_registers: int = Field(8, ge=0, le=100)
    """Neighbouring registers are read in one request when the gap between them is at most
    this many registers (reading a few unused ones is cheaper than another round trip)."""
    max_block_registers: int = Field(125, ge=1, le=125)
    """Most registers read in one request."""
    max_block_bits: int = Field(2000, ge=1, le=2000)
    """Most coils or discrete inputs read in one request."""
    watchdog_timeout_s: float = Field(10.0, gt=0, le=600)
    """The relay module's communication watchdog (where its profile can set it): outputs
    drop to OFF when the master is silent this long, s. Must exceed the poll period."""


class WaveformConfig(Section):
    """A sample buffer read in one request (a DAQ that buffers, or a PLC array): the signal's
    value is the filtered peak-to-peak of the block, as the source measured the currents."""

    samples: int = Field(ge=2, le=125, description="consecutive values of data_type")
    sample_rate_hz: float = Field(1000.0, gt=0, le=100_000)
    """Rate the samples were taken at, Hz."""
    lowpass_hz: float = Field(150.0, gt=0)
    """Cut-off of the low-pass filter applied before the peak-to-peak, Hz."""
    window_s: float = Field(0.05, gt=0, le=10)
    """Length of the window the peak-to-peak is taken over, s."""

    @model_validator(mode="after")
    def _fits(self) -> WaveformConfig:
        if not self.lowpass_hz < self.sample_rate_hz / 2:
            raise PydanticCustomError(
                "waveform",
                f"lowpass_hz = {self.lowpass_hz:g} must be below half of sample_rate_hz "
                f"({self.sample_rate_hz / 2:g})",
            )
        window_n = round(self.window_s * self.sample_rate_hz)
        if not 2 <= window_n <= self.samples:
            raise PydanticCustomError(
                "waveform",
                f"window_s = {self.window_s:g} is {window_n} samples: must be 2..samples "
                f"({self.samples})",
            )
        return self


class SignalConfig(Section):
    """A named value on the wire: by profile channel (group + channel) or raw (function +
    address). value = decoded (or profile-converted) value * scale + offset."""

    device: Name
    """The [io.devices] entry the signal is read from or written to."""
    group: Name | None = None
    """The profile's channel group, when the profile has several."""
    channel: int | None = Field(None, ge=0, le=255)
    """Channel of the profile group (by profile)."""
    input_range: str | None = Field(None, min_length=1)
    """The channel's input range, as the profile names it (e.g. "4-20mA")."""
    function: Function | None = None
    """Modbus table of a raw signal."""
    address: int | None = Field(None, ge=0, le=65_535)
    """Zero-based PDU address of a raw signal (not the manual's 40001 notation)."""
    data_type: DataType | None = None
    """How the registers decode (bits are bool, registers uint16 unless said)."""
    word_order: WordOrder = "ABCD"
    """Order of the 16-bit words of a 32- or 64-bit value."""
    bit: int | None = Field(None, ge=0, le=15, description="a bit of a 16-bit register")
    open_circuit_raw: int | None = None
    """A raw value that means a broken wire (added to the profile's)."""
    ne43: bool | None = None
    """NAMUR NE 43 for a 4-20 mA loop (outside ne43_low_ma..ne43_high_ma: loop_fault). Unset:
    on for a profile channel on a 4-20 mA range; true: also on a 0-20 mA range with a 4-20 mA
    transmitter wired to it; false: off."""
    ne43_low_ma: float = Field(3.6, ge=0.0, le=4.0)
    """Below this loop current, mA, the reading is a loop_fault (NE 43: broken loop, failed
    transmitter)."""
    ne43_high_ma: float = Field(21.0, ge=20.0, le=24.0)
    """Above this loop current, mA, the reading is a loop_fault (NE 43: short circuit,
    failed transmitter)."""
    invert: bool = Field(False, description="a normally-closed contact: read true as false")
    scale: float = 1.0
    """Multiplier to engineering units (not 0)."""
    offset: float = 0.0
    """Added after scale, in engineering units."""
    unit: str = ""
    """Engineering unit of the value (shown, not converted)."""
    valid_min: float | None = None
    """Below this the value is out of range (quality out_of_range), in engineering units."""
    valid_max: float | None = None
    """Above this the value is out of range (quality out_of_range), in engineering units."""
    poll_period_s: float = Field(1.0, gt=0, le=3_600)
    """Read the signal this often, s."""
    waveform: WaveformConfig | None = None
    """Read a buffer of samples and take its filtered peak-to-peak."""

    @field_validator("scale", "offset", "valid_min", "valid_max")
    @classmethod
    def _finite(cls, value: float | None) -> float | None:
        if value is not None and not math.isfinite(value):
            raise PydanticCustomError("finite", "must be a finite number")
        return value

    @field_validator("scale")
    @classmethod
    def _nonzero(cls, value: float) -> float:
        if value == 0:
            raise PydanticCustomError("nonzero", "must not be 0")
        return value

    @model_validator(mode="after")
    def _one_way_of_addressing(self) -> SignalConfig:
        by_channel = self.channel is not None
        raw = self.function is not None or self.address is not None
        if by_channel and raw:
            raise PydanticCustomError(
                "addressing", "give either channel (profile) or function + address, not both"
            )
        if not by_channel and not raw:
            raise PydanticCustomError(
                "addressing", "give either channel (profile) or function + address"
            )
        if raw and (self.function is None or self.address is None):
            missing = "function" if self.function is None else "address"
            raise PydanticCustomError("addressing", f"raw signal needs {missing}")
        if not by_channel and (self.group is not None or self.input_range is not None):
            raise PydanticCustomError(
                "addressing", "group and input_range belong to a profile channel"
            )
        if raw:
            bits = self.function in ("coil", "discrete_input")
            if bits and self.data_type not in (None, "bool"):
                raise PydanticCustomError(
                    "data_type", f"a {self.function} is a bit: data_type must be bool"
                )
            if not bits and self.data_type == "bool" and self.bit is None:
                raise PydanticCustomError(
                    "data_type", "data_type bool on a register needs bit = 0..15"
                )
            if self.bit is not None and (bits or self.data_type not in (None, "bool")):
                raise PydanticCustomError("bit", "bit applies to a register read as bool")
        if self.waveform is not None:
            if self.function not in ("input_register", "holding_register"):
                raise PydanticCustomError(
                    "waveform", "a waveform is read from input or holding registers"
                )
            dt = self.resolved_data_type
            if dt == "bool":
                raise PydanticCustomError("waveform", "a waveform needs a numeric data_type")
            words = {"int16": 1, "uint16": 1, "int32": 2, "uint32": 2, "float32": 2}.get(dt, 4)
            if self.waveform.samples * words > 125:
                raise PydanticCustomError(
                    "waveform",
                    f"{self.waveform.samples} samples of {dt} are {self.waveform.samples * words} "
                    "registers: one request reads at most 125",
                )
        if (
            self.valid_min is not None
            and self.valid_max is not None
            and not self.valid_min < self.valid_max
        ):
            raise PydanticCustomError(
                "range", f"valid_min = {self.valid_min} must be < valid_max = {self.valid_max}"
            )
        return self

    @property
    def resolved_data_type(self) -> DataType:
        """The data type of a raw signal (bool for bits, uint16 unless said otherwise)."""
        if self.data_type is not None:
            return self.data_type
        if self.function in ("coil", "discrete_input") or self.bit is not None:
            return "bool"
        return "uint16"


class IoConfig(Section):
    profile_dir: str | None = Field(None, min_length=1)
    """A directory of site device profiles (relative to the config file): validated like the
    packaged ones; one with a packaged profile's id shadows it, with a warning."""
    buses: dict[Name, Bus] = Field(default_factory=dict)
    """Modbus buses by name (TCP or RTU)."""
    devices: dict[Name, DeviceConfig] = Field(default_factory=dict)
    """Modbus devices by name."""
    signals: dict[Name, SignalConfig] = Field(default_factory=dict)
    """Named signals: where each value lives on the wire."""

    _site_dir: Path | None = PrivateAttr(None)

    @property
    def site_profile_dir(self) -> Path | None:
        """profile_dir resolved against the config file's directory (None: packaged only)."""
        return self._site_dir

    def profile(self, profile_id: str) -> DeviceProfile:
        """The device profile of that id, site profiles first."""
        from guidelube.profiles import load_profile

        return load_profile(profile_id, self._site_dir)

    def current_loop_signals(self) -> list[str]:
        """The signals NAMUR NE 43 applies to: profile channels on a 4-20 mA range, and those
        on another current range that say ne43 = true."""
        names = []
        for name, sig in self.signals.items():
            dev = self.devices[sig.device]
            if sig.channel is None or dev.profile is None or sig.ne43 is False:
                continue
            ch = self.profile(dev.profile).resolve(sig.group, sig.channel, sig.input_range)
            if sig.ne43 or ch.is_current_loop:
                names.append(name)
        return names

    @model_validator(mode="after")
    def _references(self, info: ValidationInfo) -> IoConfig:
        # Imported here: the profile loader reads package data, config/io.py stays light.
        from guidelube.profiles import ProfileError, check_site_dir

        if self.profile_dir is not None:
            base = (info.context or {}).get("config_dir") if info.context else None
            site = Path(self.profile_dir).expanduser()
            if not site.is_absolute():
                site = Path(base or ".") / site
            self._site_dir = site.resolve()
            try:
                check_site_dir(self._site_dir)
            except ProfileError as exc:
                raise _ref_error("profile_dir", self.profile_dir, str(exc), None) from None
        load_profile = self.profile
        for dev_name, dev in self.devices.items():
            bus = self.buses.get(dev.bus)
            if bus is None:
                raise _ref_error(f"devices.{dev_name}.bus", dev.bus, "no such bus", self.buses)
            if isinstance(bus, RtuBus) and not 1 <= dev.device_id <= 247:
                raise _ref_error(
                    f"devices.{dev_name}.device_id",
                    dev.device_id,
                    "must be 1..247 on an RTU bus",
                    None,
                )
            if dev.profile is not None:
                try:
                    load_profile(dev.profile)
                except ProfileError as exc:
                    raise _ref_error(
                        f"devices.{dev_name}.profile", dev.profile, str(exc), None
                    ) from None
        for sig_name, sig in self.signals.items():
            sig_dev = self.devices.get(sig.device)
            if sig_dev is None:
                raise _ref_error(
                    f"signals.{sig_name}.device", sig.device, "no such device", self.devices
                )
            if sig.channel is not None:
                if sig_dev.profile is None:
                    raise _ref_error(
                        f"signals.{sig_name}.channel",
                        sig.channel,
                        f"device {sig.device} has no profile: use function + address",
                        None,
                    )
                profile = load_profile(sig_dev.profile)
                try:
                    ch = profile.resolve(sig.group, sig.channel, sig.input_range)
                except ProfileError as exc:
                    raise _ref_error(f"signals.{sig_name}", None, str(exc), None) from None
                if ch.is_current_loop and sig.ne43 is not False and not ch.detects_broken_loop:
                    # the module cannot tell a broken loop from 4.0 mA on this range: it
                    # would be read as a good value
                    raise _ref_error(
                        f"signals.{sig_name}.input_range",
                        ch.range_name,
                        f"on {profile.id} a broken 4-20 mA loop reads 4.0 mA (the range "
                        "starts at 4 mA and the module has no burn-out flag for it): wire it "
                        "to a range that reaches 0 mA with ne43 = true, or say ne43 = false "
                        "to accept it",
                        None,
                    )
                if sig.ne43 and (ch.raw_range is None or ch.raw_range.unit != "mA"):
                    raise _ref_error(
                        f"signals.{sig_name}.ne43 = true",
                        None,
                        "NE 43 applies to a current input: the channel's range is not in mA",
                        None,
                    )
            elif sig.ne43:
                raise _ref_error(
                    f"signals.{sig_name}.ne43 = true",
                    None,
                    "NE 43 needs a profile channel on a current range (a raw signal has no mA)",
                    None,
                )
        return self


def _ref_error(
    key: str, value: object, reason: str, choices: Mapping[str, object] | None
) -> PydanticCustomError:
    shown = f'"{value}"' if isinstance(value, str) else str(value)
    head = f"{key} = {shown}: " if value is not None else f"{key}: "
    tail = ""
    if choices is not None:
        tail = f" (have: {', '.join(sorted(choices)) or 'none'})"
    return PydanticCustomError("io_reference", head + reason + tail)
