"""Device profiles: the published register maps of real I/O modules, kept as data.

A profile file (guidelube/profiles/<id>.json) names the module, cites the manual it was taken
from, and lists channel groups (analog inputs, thermocouple inputs, digital inputs, relay
outputs) with their register addresses, raw encoding and ranges, the thermocouple
open-circuit code, and the module's communication watchdog / safe-value registers where the
module has them. A config signal can then say "channel 3 of group tc of an adam-6018"
instead of raw registers.

Addresses are zero-based PDU addresses (the manual's 40001 is holding register 0).
Conversion of a channel: engineering = eng_lo + (raw - raw_lo) * (eng_hi - eng_lo) /
(raw_hi - raw_lo), then the signal's own scale and offset. Where a module packs status bits
into the value word (WAGO 750-455: B0/B1), `value_mask` keeps the value bits and
`fault_bits` names the status bits; where it reports a channel's state in a register or coil
of its own (ADAM-6018 burn-out flags, ioLogik E1240 AI status), `status` says where and what
each code means.

Profiles come from the package (guidelube/profiles/) and, when the config names one, from a
site directory (`[io] profile_dir`): a site profile is validated like a packaged one and
shadows the packaged profile of the same id, with a warning. This module is pure data +
parsing: no sockets. It is its own package, below both the config (which checks a
signal's channel against its profile) and the I/O adapter (which reads it), so that neither
imports the other's package for it.
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from guidelube.errors import InputRefused

log = logging.getLogger("guidelube.io")

PROFILE_FORMAT = "guidelube.device-profile"
# the largest profile file read (the packaged ones are under 8 KiB)
MAX_PROFILE_BYTES = 256 * 1024
PROFILE_VERSIONS = (1,)

Function = Literal["coil", "discrete_input", "input_register", "holding_register"]
DataType = Literal["bool", "int16", "uint16", "int32", "uint32", "float32", "float64"]
WordOrder = Literal["ABCD", "CDAB", "BADC", "DCBA"]
Kind = Literal[
    "analog_input", "thermocouple_input", "digital_input", "digital_output", "relay_output"
]

_ID = re.compile(r"^[a-z0-9][a-z0-9_.-]{0,63}$")


class ProfileError(InputRefused):
    """A profile that does not exist, cannot be parsed, or has no such channel."""


class _Model(BaseModel):
    # defer_build: validators only for what is validated (start-up time and memory)
    model_config = ConfigDict(extra="forbid", frozen=True, defer_build=True)


class RawRange(_Model):
    """A linear map from raw counts to the module's engineering unit for one input range."""

    raw: tuple[float, float]
    eng: tuple[float, float]
    unit: str
    note: str = ""

    @model_validator(mode="after")
    def _nonempty(self) -> RawRange:
        if self.raw[0] == self.raw[1]:
            raise ValueError("raw range must not be empty")
        return self

    def to_engineering(self, raw: float) -> float:
        (r0, r1), (e0, e1) = self.raw, self.eng
        return e0 + (raw - r0) * (e1 - e0) / (r1 - r0)


StatusQuality = Literal["open_circuit", "loop_fault", "out_of_range"]


class StatusCode(_Model):
    """What one value of a channel's status register (or flag) means."""

    quality: StatusQuality
    what: str


class ChannelStatus(_Model):
    """A per-channel status kept apart from the value: a flag coil (ADAM-6018 burn-out,
    coils 00121-00128) or a status register (ioLogik E1240 AI status, 30061-30068)."""

    function: Function
    address: int = Field(ge=0, le=65_535, description="address of channel 0's status")
    stride: int = Field(1, ge=1, le=16)
    # status value (as a decimal string: JSON keys) -> meaning; other values are normal
    codes: dict[str, StatusCode]
    # the input ranges the status applies to (empty: all); E1240: the current ranges only
    ranges: list[str] = Field(default_factory=list)
    source: str = ""

    @model_validator(mode="after")
    def _codes_are_numbers(self) -> ChannelStatus:
        for key in self.codes:
            if not key.isdigit():
                raise ValueError(f"status code {key!r} must be a decimal number")
        return self


class RangeRegister(_Model):
    """A channel's input range as the module reports it (ADAM type code, E1240 AI mode)."""

    function: Function
    address: int = Field(ge=0, le=65_535, description="address of channel 0's code")
    stride: int = Field(1, ge=1, le=16)
    # range name -> the codes that mean it (a range the box may read: E1240 4-20 mA only
    # in the burn-out mode, whose status the profile relies on)
    codes: dict[str, list[int]]
    note: str = ""
    source: str = ""


class ChannelGroup(_Model):
    kind: Kind
    function: Function
    address: int = Field(ge=0, le=65_535, description="address of channel 0")
    count: int = Field(ge=1, le=256)
    stride: int = Field(1, ge=1, le=16, description="addresses between channels")
    data_type: DataType = "uint16"
    word_order: WordOrder = "ABCD"
    ranges: dict[str, RawRange] = Field(default_factory=dict)
    default_range: str | None = None
    # Raw codes the module reports instead of a measurement.
    open_circuit_raw: list[int] = Field(default_factory=list)
    over_range_raw: list[int] = Field(default_factory=list)
    under_range_raw: list[int] = Field(default_factory=list)
    # Where the module says which range (type code, AI mode) each channel is set to, and
    # the codes of the profile's ranges: read at start and by `io verify`.
    range_register: RangeRegister | None = None
    # Bits of the raw word that carry the value (the rest is status): WAGO 750-455 0x7FF8.
    value_mask: int | None = Field(None, ge=1, le=65_535)
    # Status bits of the raw word: any set means the module flags the reading, at the
    # bottom of the raw range as under-range or wire break, at the top as over-range.
    fault_bits: int | None = Field(None, ge=1, le=65_535)
    status: ChannelStatus | None = None
    # Outputs whose state is read back from another address (WAGO couplers: +0x200).
    readback_function: Function | None = None
    readback_address: int | None = Field(None, ge=0, le=65_535)
    note: str = ""
    source: str = Field("", description="the manual section this block was taken from")

    @model_validator(mode="after")
    def _consistent(self) -> ChannelGroup:
        bits = self.function in ("coil", "discrete_input")
        if bits and self.data_type != "bool":
            raise ValueError(f"a {self.function} group must have data_type bool")
        if not bits and self.data_type == "bool":
            raise ValueError("a register group cannot have data_type bool")
        if self.default_range is not None and self.default_range not in self.ranges:
            raise ValueError(f"default_range {self.default_range!r} is not one of ranges")
        if self.ranges and self.default_range is None:
            raise ValueError("a group with ranges needs default_range")
        if (self.readback_function is None) != (self.readback_address is None):
            raise ValueError("readback_function and readback_address go together")
        if (self.value_mask is not None or self.fault_bits is not None) and self.data_type not in (
            "int16",
            "uint16",
        ):
            raise ValueError("value_mask and fault_bits apply to 16-bit registers")
        if self.status is not None:
            for name in self.status.ranges:
                if name not in self.ranges:
                    raise ValueError(f"status.ranges: {name!r} is not one of ranges")
        if self.range_register is not None:
            for name in self.range_register.codes:
                if name not in self.ranges:
                    raise ValueError(f"range_register.codes: {name!r} is not one of ranges")
        return self

    @property
    def writable(self) -> bool:
        return self.function in ("coil", "holding_register") and self.kind in (
            "digital_output",
            "relay_output",
        )


class RegisterWrite(_Model):
    function: Literal["coil", "holding_register"]
    address: int = Field(ge=0, le=65_535)
    value: int = Field(ge=0, le=65_535)
    what: str
    # Some registers are write-only or change on their own (a trigger): no read-back.
    verify: bool = True
    source: str = ""


class WatchdogSpec(_Model):
    """How the module drops its outputs when the master falls silent."""

    settable: bool = Field(description="can be set and verified over Modbus")
    note: str
    # Timeout register: value written = ceil(timeout_s / unit_s).
    timeout_function: Literal["holding_register"] | None = None
    timeout_address: int | None = Field(None, ge=0, le=65_535)
    timeout_unit_s: float | None = Field(None, gt=0)
    timeout_max: int = Field(65_535, ge=1, le=65_535)
    # Written before the timeout (masks, modes) and after it (start), in order.
    before: list[RegisterWrite] = Field(default_factory=list)
    after: list[RegisterWrite] = Field(default_factory=list)
    # Written to stop a watchdog and clear a run-out one before (re)arming it (WAGO 0x1008 =
    # 0xAA55): a running watchdog refuses a new time or mask.
    clear: RegisterWrite | None = None
    # Written to restart a watchdog that has run out, with its time and mask unchanged
    # (WAGO 0x1007 = 1: it restarts only after a time-out).
    restart: RegisterWrite | None = None
    # A register whose change (to a non-zero value different from the last) starts or
    # retriggers the watchdog (WAGO 0x1003 WD_TRIGGER): the other way to keep it alive.
    trigger_address: int | None = Field(None, ge=0, le=65_535)
    # Per-channel safe values of an output group, set to OFF (0).
    safe_value_group: str | None = None
    safe_value_function: Literal["coil", "holding_register"] | None = None
    safe_value_address: int | None = Field(None, ge=0, le=65_535)
    # A register showing the watchdog state, and the value meaning "running".
    status_function: Function | None = None
    status_address: int | None = Field(None, ge=0, le=65_535)
    status_active_value: int | None = None
    status_expired_value: int | None = None
    source: str = ""

    @model_validator(mode="after")
    def _complete(self) -> WatchdogSpec:
        if self.settable and (self.timeout_address is None or self.timeout_unit_s is None):
            raise ValueError("a settable watchdog needs timeout_address and timeout_unit_s")
        if (self.safe_value_function is None) != (self.safe_value_address is None):
            raise ValueError("safe_value_function and safe_value_address go together")
        return self


class DeviceProfile(_Model):
    format: Literal["guidelube.device-profile"]
    version: int
    id: str
    vendor: str
    model: str
    title: str
    source: str = Field(min_length=10, description="the manual the map was taken from")
    groups: dict[str, ChannelGroup]
    watchdog: WatchdogSpec | None = None
    notes: list[str] = Field(default_factory=list)

    @model_validator(mode="after")
    def _check(self) -> DeviceProfile:
        if self.version not in PROFILE_VERSIONS:
            raise ValueError(f"version {self.version} is not supported (know {PROFILE_VERSIONS})")
        if not _ID.match(self.id):
            raise ValueError(f"id {self.id!r} must be lower-case letters, digits, - _ .")
        if not self.groups:
            raise ValueError("a profile needs at least one channel group")
        wd = self.watchdog
        if wd is not None and wd.safe_value_group is not None:
            if wd.safe_value_group not in self.groups:
                raise ValueError(f"watchdog.safe_value_group {wd.safe_value_group!r} not a group")
        return self

    def resolve(self, group: str | None, channel: int, input_range: str | None) -> ResolvedChannel:
        if group is None:
            if len(self.groups) != 1:
                raise ProfileError(
                    f"profile {self.id} has groups {', '.join(self.groups)}: say group = ..."
                )
            group = next(iter(self.groups))
        g = self.groups.get(group)
        if g is None:
            raise ProfileError(
                f'group = "{group}": profile {self.id} has no such group '
                f"(have: {', '.join(self.groups)})"
            )
        if not 0 <= channel < g.count:
            raise ProfileError(
                f"channel = {channel}: {self.id} group {group} has channels 0..{g.count - 1}"
            )
        rng: RawRange | None = None
        if input_range is not None:
            if input_range not in g.ranges:
                have = ", ".join(g.ranges) or "none"
                raise ProfileError(
                    f'input_range = "{input_range}": {self.id} group {group} has ranges {have}'
                )
            rng = g.ranges[input_range]
        elif g.default_range is not None:
            rng = g.ranges[g.default_range]
        readback_address = None
        if g.readback_address is not None:
            readback_address = g.readback_address + channel * g.stride
        status: ResolvedStatus | None = None
        range_name = input_range if input_range is not None else g.default_range
        if g.status is not None and (not g.status.ranges or range_name in g.status.ranges):
            st = g.status
            status = ResolvedStatus(
                function=st.function,
                address=st.address + channel * st.stride,
                codes={int(k): v for k, v in st.codes.items()},
            )
        return ResolvedChannel(
            profile_id=self.id,
            group=group,
            channel=channel,
            kind=g.kind,
            function=g.function,
            address=g.address + channel * g.stride,
            data_type=g.data_type,
            word_order=g.word_order,
            raw_range=rng,
            open_circuit_raw=tuple(g.open_circuit_raw),
            over_range_raw=tuple(g.over_range_raw),
            under_range_raw=tuple(g.under_range_raw),
            writable=g.writable,
            readback_function=g.readback_function,
            readback_address=readback_address,
            range_name=range_name,
            value_mask=g.value_mask,
            fault_bits=g.fault_bits,
            status=status,
            range_check=_range_check(g.range_register, channel, range_name),
        )


def _range_check(reg: RangeRegister | None, channel: int,
                 range_name: str | None) -> ResolvedRangeCheck | None:
    if reg is None or range_name is None:
        return None
    return ResolvedRangeCheck(
        function=reg.function, address=reg.address + channel * reg.stride,
        range_name=range_name, codes=tuple(reg.codes.get(range_name, ())),
        known={c: n for n, cs in reg.codes.items() for c in cs},
    )


@dataclass(frozen=True)
class ResolvedRangeCheck:
    """Where one channel's range code is, and the codes that mean the configured range."""

    function: Function
    address: int
    range_name: str
    codes: tuple[int, ...]  # empty: the profile knows no code for this range
    known: dict[int, str]  # every code the profile names -> its range

    def judge(self, code: int) -> str:
        """'' when `code` is the configured range, else what is wrong."""
        if code in self.codes:
            return ""
        what = self.known.get(code)
        shown = f"0x{code:02X}" + (f" ({what})" if what else " (a range this profile has no "
                                   "name for)")
        want = ", ".join(f"0x{c:02X}" for c in self.codes) or "unknown"
        return (f"the module's channel is set to {shown}, the config reads it as "
                f"{self.range_name} (code {want})")


@dataclass(frozen=True)
class ResolvedStatus:
    """Where one channel's status lives, and what its codes mean."""

    function: Function
    address: int
    codes: dict[int, StatusCode]


@dataclass(frozen=True)
class ResolvedChannel:
    """One channel of one profile: where it is and how its raw counts convert."""

    profile_id: str
    group: str
    channel: int
    kind: str
    function: Function
    address: int
    data_type: DataType
    word_order: WordOrder
    raw_range: RawRange | None
    open_circuit_raw: tuple[int, ...]
    over_range_raw: tuple[int, ...]
    writable: bool
    readback_function: Function | None
    readback_address: int | None
    range_name: str | None = None
    value_mask: int | None = None
    fault_bits: int | None = None
    status: ResolvedStatus | None = None
    under_range_raw: tuple[int, ...] = ()
    range_check: ResolvedRangeCheck | None = None

    @property
    def detects_broken_loop(self) -> bool:
        """A 4-20 mA input that can tell a broken loop from 4 mA: the module flags it (status
        bits, a status register for this range) or its range reaches below 4 mA, where NE 43
        sees it."""
        rng = self.raw_range
        return (self.fault_bits is not None or self.status is not None
                or bool(self.under_range_raw)
                or (rng is not None and min(rng.eng) < 4.0))

    @property
    def is_current_loop(self) -> bool:
        """A 4-20 mA input range: NAMUR NE 43 applies to it."""
        rng = self.raw_range
        return (
            rng is not None
            and rng.unit == "mA"
            and min(rng.eng) == 4.0
            and max(rng.eng) == 20.0
        )


def profile_dir() -> Path:
    """The packaged profiles (the JSON files beside this module: guidelube/profiles/). Not
    through importlib.resources, which the controller would import for this path alone."""
    return Path(__file__).parent


def available_profiles(site_dir: Path | None = None) -> list[str]:
    ids = {p.stem for p in profile_dir().glob("*.json")}
    if site_dir is not None and site_dir.is_dir():
        ids |= {p.stem for p in site_dir.glob("*.json")}
    return sorted(ids)


def load_profile(profile_id: str, site_dir: Path | None = None) -> DeviceProfile:
    """The profile of that id: from `site_dir` when it has one (shadowing a packaged profile
    of the same id, with a warning), else the packaged one. Cached: files are read once."""
    return _load(profile_id, None if site_dir is None else Path(site_dir).resolve())


def site_profile_ids(site_dir: Path) -> list[str]:
    if not site_dir.is_dir():
        raise ProfileError(f"profile_dir {site_dir}: not a directory")
    return sorted(p.stem for p in site_dir.glob("*.json"))


def check_site_dir(site_dir: Path) -> list[DeviceProfile]:
    """Every profile of a site directory, validated (the first bad one is an error)."""
    return [load_profile(pid, site_dir) for pid in site_profile_ids(site_dir)]


@cache
def _load(profile_id: str, site_dir: Path | None) -> DeviceProfile:
    if not _ID.match(profile_id):
        raise ProfileError(f"profile id {profile_id!r} is not a valid profile name")
    packaged = profile_dir() / f"{profile_id}.json"
    path = packaged
    if site_dir is not None:
        site = site_dir / f"{profile_id}.json"
        if site.is_file():
            if packaged.is_file():
                log.warning(
                    "profile %s: the site profile %s shadows the packaged one",
                    profile_id,
                    site,
                )
            path = site
    if not path.is_file():
        have = ", ".join(available_profiles(site_dir)) or "none"
        raise ProfileError(f"no profile {profile_id!r} (have: {have})")
    label = path.name if path == packaged else str(path)
    profile = parse_profile_file(path, label)
    if profile.id != profile_id:
        raise ProfileError(f"{label}: id {profile.id!r} does not match the file name")
    return profile


def parse_profile_file(path: Path, label: str | None = None) -> DeviceProfile:
    from guidelube.safejson import JsonRefused, loads

    label = label or path.name
    try:
        with path.open("rb") as f:
            raw = f.read(MAX_PROFILE_BYTES + 1)
    except OSError as exc:
        raise ProfileError(f"{label}: cannot read profile: {exc.strerror}") from None
    try:
        # a site profile is a file someone wrote: read it as strictly as a model file
        data = loads(raw, label, max_bytes=MAX_PROFILE_BYTES)
    except JsonRefused as exc:
        raise ProfileError(str(exc)) from None
    return parse_profile(data, label)


def parse_profile(data: object, source: str = "profile") -> DeviceProfile:
    if isinstance(data, dict) and data.get("format") != PROFILE_FORMAT:
        raise ProfileError(f"{source}: format must be {PROFILE_FORMAT!r}")
    try:
        return DeviceProfile.model_validate(data)
    except ValidationError as exc:
        err = exc.errors()[0]
        loc = ".".join(str(p) for p in err.get("loc", ()))
        raise ProfileError(f"{source}: {loc or 'profile'}: {err.get('msg', 'invalid')}") from None
