"""The one Modbus adapter: a facade over the bus, the signal map, decoding and watchdogs.

`ModbusIO` holds every signal of an [io] config and hands the work to its parts, each owning
its own state: `io.bus.ModbusBus` (one pymodbus 3.16 client, lock, reconnect backoff and RTU
pacing per bus: what Home Assistant's ModbusHub is), `io.signals` (config signals resolved
to wire terms and grouped into block reads, pure), `io.decoding` (words -> a `Reading`,
pure) and `io.watchdog.ModuleWatchdog` (a module's communication watchdog, per device).
What stays here is polling: which signals are due, a silent device's backoff so that it
does not stall the others on a shared bus, a refused merged read split up, coil writes read
back, and staleness. Every read gives a `Reading` with a quality and a timestamp: never None
for a failed read, never an old value presented as new.

Conditioning is not here: a 4-20 mA loop's NE 43 band and a waveform's peak-to-peak are
judged above io on the values read (guidelube.inputs). Threading: the API is synchronous;
each bus transaction holds that bus's lock, writes first (io.bus.BusLock), so a guard
thread may switch the pump relay OFF while the control loop polls.
"""

from __future__ import annotations

import logging
import random
from collections.abc import Iterable
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

from guidelube.errors import InputError
from guidelube.io.bus import DEVICE_FAILURE, Backoff, BusFailure, ModbusBus, OnceLog, Target
from guidelube.io.bus import quiet_pymodbus as quiet_pymodbus
from guidelube.io.decoding import decode_reading
from guidelube.io.quality import Quality, Reading, unknown
from guidelube.io.signals import Block, SignalSpec, group_blocks, resolve_signals, status_probe
from guidelube.io.watchdog import ModuleWatchdog, WatchdogReport, WatchdogStatus

if TYPE_CHECKING:
    from guidelube.clock import Clock
    from guidelube.config.io import DeviceConfig, IoConfig

log = logging.getLogger("guidelube.io")

__all__ = ["STALE_PERIODS", "ModbusIO", "RangeReport", "WatchdogReport", "WatchdogStatus",
           "quiet_pymodbus"]

# A signal is due when this fraction of its poll period has passed, so that a control loop
# ticking at the poll period is not skipped for being a millisecond early.
_DUE_FRACTION = 0.95
STALE_PERIODS = 3.0
# qualities of a reply that came: a channel's own status (burn-out, over range) overrides them
_VALUE_QUALITIES = (Quality.good, Quality.out_of_range, Quality.loop_fault, Quality.open_circuit)


@dataclass(frozen=True)
class RangeReport:
    """One channel's range code checked against the config: ok, wrong or unreadable."""

    signal: str
    device: str
    status: str
    detail: str

    def to_dict(self) -> dict[str, str]:
        return {"signal": self.signal, "device": self.device, "status": self.status,
                "detail": self.detail}


@dataclass
class _Device:
    name: str
    cfg: DeviceConfig
    bus: ModbusBus
    target: Target
    backoff: Backoff
    merge_gaps: bool = True  # False after the device refused a read spanning a gap


class ModbusIO:
    """All signals of an [io] config, read and written over Modbus TCP/RTU (see module)."""

    def __init__(
        self,
        io_config: IoConfig,
        clock: Clock,
        *,
        rng: random.Random | None = None,
        wire_clock: Clock | None = None,
    ) -> None:
        self.config = io_config
        self.clock = clock
        self._rng = rng or random.Random()
        # Wire time: RTU pacing and the backoff of silent devices and lost buses are about
        # physical time spent on the wire (a timeout costs real seconds), whatever the
        # controller's clock says: a demo at --speed 60 must not retry a dead device every
        # scaled half second. Poll periods and staleness are in the controller's time.
        # Tests pass a simulated clock here to step backoff without waiting.
        self._wire: Clock = wire_clock or clock.wire
        self._log = OnceLog()
        self._buses: dict[str, ModbusBus] = {}
        self._devices: dict[str, _Device] = {}
        self._watchdogs: dict[str, ModuleWatchdog] = {}
        # devices whose watchdog the box stops feeding (hold_watchdog_feed): it runs out
        # and the module drops the outputs the box cannot switch OFF itself
        self._unfed: set[str] = set()
        self._signals: dict[str, SignalSpec] = resolve_signals(io_config)
        self._last: dict[str, Reading] = {}
        # what the status probes of the last poll read, by signal: the raw code or a failure
        self._status_read: dict[str, int | BusFailure] = {}
        self._raw: dict[str, list[int]] = {}  # the last words read, by signal (commissioning)
        self._last_attempt: dict[str, float] = {}
        # signals whose module channel reads back another range than the config's
        self._range_faults: dict[str, str] = {}
        self._opened = False
        # Requests sent, per device (for tests and `io read --json` diagnostics).
        self.requests_sent: dict[str, int] = {name: 0 for name in io_config.devices}

    # ---------------------------------------------------------------- lifecycle
    def open(self) -> None:
        """Create one client per bus and try to connect; a bus that fails is retried later."""
        if self._opened:
            return
        quiet_pymodbus()
        for name, bus_cfg in self.config.buses.items():
            self._buses[name] = ModbusBus(name, bus_cfg, self._wire, self._rng, self._log,
                                          self.requests_sent)
        for name, dev_cfg in self.config.devices.items():
            bus = self._buses[dev_cfg.bus]
            target = Target(name, dev_cfg.device_id, dev_cfg.timeout_s, dev_cfg.retries)
            self._devices[name] = _Device(
                name, dev_cfg, bus, target,
                Backoff(bus.cfg.backoff_initial_s, bus.cfg.backoff_max_s, self._rng),
            )
            drives = any(s.device == name and s.writable for s in self._signals.values())
            if dev_cfg.profile is not None and drives:
                profile = self.config.profile(dev_cfg.profile)
                self._watchdogs[name] = ModuleWatchdog(
                    name, profile.id, profile.watchdog, bus, target,
                    dev_cfg.watchdog_timeout_s, self._log,
                )
        self._opened = True
        for bus in self._buses.values():
            with bus.lock:
                bus.connect(force=True)

    def close(self) -> None:
        """Close every client. Safe to call twice, and after a failed open."""
        for bus in self._buses.values():
            with bus.lock:
                bus.close()
        self._buses.clear()
        self._devices.clear()
        self._watchdogs.clear()
        self._opened = False

    def __enter__(self) -> ModbusIO:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def signal_names(self) -> list[str]:
        return list(self._signals)

    @property
    def output_names(self) -> list[str]:
        """The signals that can be switched (coil outputs)."""
        return [n for n, s in self._signals.items() if s.writable]

    def signal_spec(self, name: str) -> SignalSpec:
        """A signal in wire terms (where it is read, its range, its NE 43 band)."""
        sig = self._signals.get(name)
        if sig is None:
            raise InputError(f"no signal {name!r} in the config (have: {', '.join(self._signals)})")
        return sig

    def hold_watchdog_feed(self, signal: str, held: bool) -> None:
        """Stop (held) or resume feeding the watchdog of `signal`'s module: an OFF that does
        not read back is left to the module's watchdog, which runs out only unfed."""
        dev = self._signals[signal].device if signal in self._signals else ""
        if dev in self._watchdogs and held != (dev in self._unfed):
            (self._unfed.add if held else self._unfed.discard)(dev)
            log.log(logging.ERROR if held else logging.WARNING, "I/O watchdog %s: %s", dev,
                    f"no longer fed (an OFF of {signal} does not read back)" if held
                    else "fed again")

    # ---------------------------------------------------------------- reading
    def read_all(self, *, force: bool = False) -> dict[str, Reading]:
        return self.read(self._signals, force=force)

    def read(self, names: Iterable[str], *, force: bool = False) -> dict[str, Reading]:
        """Readings for `names`: signals due for polling (or all, with force) are read now;
        the others give their last reading, marked stale when older than 3 poll periods.
        Each device polled with an armed watchdog is fed and checked once."""
        names = list(names)
        for n in names:
            if n not in self._signals:
                raise InputError(
                    f"no signal {n!r} in the config (have: {', '.join(self._signals)})"
                )
        if not self._opened:
            self.open()
        now_mono = self.clock.monotonic()
        due = [
            self._signals[n]
            for n in names
            if force
            or n not in self._last_attempt
            or now_mono - self._last_attempt[n]
            >= _DUE_FRACTION * self._signals[n].cfg.poll_period_s
        ]
        by_device: dict[str, list[SignalSpec]] = {}
        for sig in due:
            by_device.setdefault(sig.device, []).append(sig)
        for dev_name, sigs in by_device.items():
            self._poll_device(self._devices[dev_name], sigs)
            wd = self._watchdogs.get(dev_name)
            if wd is not None and wd.was_armed and dev_name not in self._unfed:
                # checked first: a run-out one is restarted with a warning, not silently by
                # the feed's new trigger value (which also resets the fault)
                wd.check(now_mono)
                self._log.report(f"watchdog feed {dev_name}", wd.feed() or None)
        # ages as of this call's start: a value refreshed by it is fresh, however long the
        # devices polled after it took (a timing-out one, a loaded box on a fast clock)
        return {n: self._current(n, now_mono) for n in names}

    def last(self, names: Iterable[str] | None = None) -> dict[str, Reading]:
        """What is known without asking the wire (unknown for a signal never read)."""
        chosen = list(self._signals) if names is None else list(names)
        return {n: self._current(n) for n in chosen}

    def _keep(self, name: str, reading: Reading) -> None:
        """The last reading of a signal, stamped with the monotonic clock (for its age)."""
        self._last[name] = replace(reading, mono=self.clock.monotonic())

    def _current(self, name: str, at: float | None = None) -> Reading:
        """The last reading, marked stale when older than 3 poll periods at monotonic `at`
        (now by default)."""
        sig = self._signals[name]
        reading = self._last.get(name)
        if reading is None:
            return unknown(name, sig.unit)
        wrong_range = self._range_faults.get(name)
        if wrong_range is not None and reading.quality in _VALUE_QUALITIES:
            # decoded with a range the module's channel is not set to: not a value
            return Reading(name, None, sig.unit, Quality.out_of_range, reading.timestamp,
                           wrong_range, mono=reading.mono)
        if reading.quality is Quality.good:
            # the age on the monotonic clock: a step of the wall clock changes no age
            mono = self.clock.monotonic() if at is None else at
            age = mono - (reading.mono if reading.mono is not None else mono)
            if age > STALE_PERIODS * sig.cfg.poll_period_s:
                return reading.requalified(
                    Quality.stale, f"last good read {age:.1f} s ago, not refreshed since"
                )
        return reading

    def _poll_device(self, dev: _Device, sigs: list[SignalSpec]) -> None:
        probes = [status_probe(sig) for sig in sigs if sig.status is not None]
        for sig in sigs:
            self._status_read.pop(sig.name, None)
        self._poll_device_blocks(dev, sigs + probes)
        for sig in sigs:
            if sig.status is not None:
                self._apply_status(sig)

    def _apply_status(self, sig: SignalSpec) -> None:
        """A channel whose own status says burn-out / over range is that, not its value."""
        status = sig.status
        assert status is not None
        reading = self._last.get(sig.name)
        if reading is None or reading.quality not in _VALUE_QUALITIES:
            return  # the value read failed already: that failure stands
        got = self._status_read.pop(sig.name, None)
        where = f"{status.function} {status.address}"
        if got is None:
            return
        if isinstance(got, BusFailure):
            # a value whose status flag cannot be read is not known to be good
            self._keep(sig.name, Reading(
                sig.name, None, sig.unit, got.quality, reading.timestamp,
                f"status {where} unreadable: {got.detail}",
            ))
            return
        code = status.codes.get(got)
        if code is None:
            return
        self._keep(sig.name, Reading(
            sig.name, None, sig.unit, Quality(code.quality), reading.timestamp,
            f"{code.what} ({where} = {got})",
        ))

    def _poll_device_blocks(self, dev: _Device, sigs: list[SignalSpec]) -> None:
        now_mono = self.clock.monotonic()
        for sig in sigs:
            self._last_attempt[sig.name] = now_mono
        if dev.backoff.waiting(self._wire.monotonic()):
            # Skip while backing off: a silent device costs one timeout per backoff period,
            # not one per poll, so the others on its bus keep their pace.
            for sig in sigs:
                if sig.name not in self._last:
                    self._store_failure(
                        sig, Quality.timeout, f"device {dev.name} not answering, backing off"
                    )
            return
        bus = dev.bus
        with bus.lock:
            if not bus.connect():
                detail = f"bus {bus.name} not connected (retrying)"
                for sig in sigs:
                    self._store_failure(sig, Quality.not_connected, detail)
                return
            blocks = group_blocks(sigs, dev.cfg, dev.merge_gaps)
            for i, block in enumerate(blocks):
                try:
                    values = bus.read(dev.target, block.function, block.start, block.count)
                except BusFailure as failure:
                    if failure.quality in (Quality.not_connected, Quality.timeout):
                        if failure.quality is Quality.timeout:
                            wait = dev.backoff.failed(self._wire.monotonic())
                            # the wait is left out of the logged text so it is logged once
                            self._log.report(f"device {dev.name}", failure.detail)
                            log.debug("device %s: next try in %.2f s", dev.name, wait)
                        for b in blocks[i:]:
                            for sig in b.signals:
                                self._store_failure(sig, failure.quality, failure.detail)
                        return
                    if (len(block.signals) > 1 and failure.quality is Quality.exception
                            and failure.code != DEVICE_FAILURE):
                        # The merged read may have spanned registers the device refuses;
                        # ask for each signal alone and stop merging gaps on this device.
                        self._read_one_by_one(dev, block, failure)
                        continue
                    for sig in block.signals:
                        self._store_failure(sig, failure.quality, failure.detail)
                        self._log.report(f"signal {sig.name}", failure.detail)
                    continue
                self._store_block(block, values)
            dev.backoff.succeeded()
            self._log.report(f"device {dev.name}", None)

    def _read_one_by_one(self, dev: _Device, block: Block, merged: BusFailure) -> None:
        any_ok = False
        for sig in block.signals:
            try:
                values = dev.bus.read(dev.target, sig.function, sig.address, sig.width)
            except BusFailure as failure:
                self._store_failure(sig, failure.quality, failure.detail)
                self._log.report(f"signal {sig.name}", failure.detail)
                continue
            any_ok = True
            self._store_block(Block(sig.function, sig.address, sig.width, [sig]), values)
        if any_ok and dev.merge_gaps:
            dev.merge_gaps = False
            self._log.report(
                f"device {dev.name} merging",
                f"refused a read spanning a gap ({merged.detail}); reading signals apart",
            )

    def _store_block(self, block: Block, values: list[int]) -> None:
        ts = self.clock.time()
        for sig in block.signals:
            off = sig.address - block.start
            chunk = values[off : off + sig.width]
            self._raw[sig.name] = list(chunk)
            if sig.status_of is not None:
                self._status_read[sig.status_of] = int(chunk[0])
                continue
            self._keep(sig.name, decode_reading(sig, list(chunk), ts))
            self._log.report(f"signal {sig.name}", None)  # logs a recovery, if it had failed

    def _store_failure(self, sig: SignalSpec, quality: Quality, detail: str) -> None:
        if sig.status_of is not None:
            self._status_read[sig.status_of] = BusFailure(quality, detail)
            return
        self._keep(sig.name, Reading(sig.name, None, sig.unit, quality, self.clock.time(),
                                     detail))

    # ---------------------------------------------------------------- writing
    def write_coil(self, name: str, on: bool, *, _after_restart: bool = False) -> Reading:
        """Switch an output and read it back. Tried even while the device is backing off:
        switching the pump OFF must never wait for a retry timer."""
        sig = self._signals.get(name)
        if sig is None:
            raise InputError(f"no signal {name!r} in the config")
        if not sig.writable:
            raise InputError(f"signal {name} is not a coil output: cannot be switched")
        if not self._opened:
            self.open()
        dev = self._devices[sig.device]
        bus = dev.bus
        wanted = "ON" if on else "OFF"
        failure: BusFailure | None = None
        state = None
        with bus.lock.writing():
            if not bus.connect(force=True):
                return self._fail_write(sig, Quality.not_connected, f"bus {bus.name} not connected")
            try:
                bus.write_coil(dev.target, sig.write_address, on)
            except BusFailure as exc:
                failure = BusFailure(exc.quality, exc.detail, exc.code)
            else:
                try:
                    state = bool(bus.read(dev.target, sig.function, sig.address, 1,
                                          yield_first=False)[0])
                except BusFailure as exc:
                    failure = BusFailure(exc.quality, f"read-back: {exc.detail}", exc.code)
        wd = self._watchdogs.get(dev.name)
        refused = (failure is not None and failure.code == DEVICE_FAILURE) or (
            failure is None and state != on and on)
        if refused and not _after_restart and wd is not None and not wd.recover():
            # The module's watchdog had run out (the master was silent past its time: a
            # stall, or the previous run's stop): it answers exception 4 / drops output
            # writes until restarted. Restarted: write again, OFF too (an OFF that cannot be
            # read back is not confirmed, even though the time-out set the outputs to 0).
            return self.write_coil(name, on, _after_restart=True)
        if failure is not None:
            return self._fail_write(sig, failure.quality, failure.detail)
        reading = Reading(name, bool(state), sig.unit, Quality.good, self.clock.time())
        self._keep(name, reading)  # the coil as read, also when not as written (welded)
        self._last_attempt[name] = self.clock.monotonic()
        if state != on:
            detail = f"read-back shows {'ON' if state else 'OFF'} after writing {wanted}"
            self._log.report(f"write {sig.name}", detail)
            return Reading(name, None, sig.unit, Quality.exception, reading.timestamp, detail)
        return reading

    def _fail_write(self, sig: SignalSpec, quality: Quality, detail: str) -> Reading:
        self._log.report(f"write {sig.name}", detail)
        reading = Reading(sig.name, None, sig.unit, quality, self.clock.time(), detail)
        self._keep(sig.name, reading)
        return reading

    # ---------------------------------------------------------------- module ranges
    def check_ranges(self) -> list[RangeReport]:
        """Read each channel's range code (ADAM type code, E1240 AI mode) where the profile
        says where it is, and compare it with the configured range. A channel set to
        another range is not read as a value until the next check says it is right."""
        if not self._opened:
            self.open()
        reports = []
        for name, sig in self._signals.items():
            if sig.range_check is not None:
                dev = self._devices[sig.device]
                report = _check_range(name, sig, dev)
                if report.status == "wrong":
                    self._range_faults[name] = report.detail
                elif report.status == "ok":
                    self._range_faults.pop(name, None)
                self._log.report(f"range {name}", report.detail
                                 if report.status == "wrong" else None)
                reports.append(report)
        return reports

    # ---------------------------------------------------------------- watchdogs
    def arm_watchdog(self, *, test_timeout_s: float | None = None) -> list[WatchdogReport]:
        """Set, start and confirm the communication watchdog of every module that drives an
        output, where its profile can do it over Modbus; say what to set by hand where it
        cannot. `test_timeout_s`: a short time for a commissioning check of the time-out
        (`io verify`), instead of each device's watchdog_timeout_s and its 3-poll minimum."""
        if not self._opened:
            self.open()
        reports: list[WatchdogReport] = []
        for dev_name, wd in self._watchdogs.items():
            if wd.settable and test_timeout_s is None:
                poll_s = min(s.cfg.poll_period_s for s in self._signals.values()
                             if s.device == dev_name)
                timeout_s = self._devices[dev_name].cfg.watchdog_timeout_s
                if timeout_s < STALE_PERIODS * poll_s:
                    reports.append(WatchdogReport(
                        dev_name, wd.profile, "failed",
                        f"watchdog_timeout_s = {timeout_s:g} is shorter than 3 poll periods "
                        f"({STALE_PERIODS * poll_s:g} s): it would trip in normal running",
                    ))
                    continue
            reports.append(wd.arm(test_timeout_s))
        self.check_watchdogs()
        return reports

    def check_watchdogs(self) -> dict[str, WatchdogStatus]:
        """Check every module watchdog now (status register, restart, re-arm: see
        io.watchdog.ModuleWatchdog.check); by device."""
        now = self.clock.monotonic()
        return {name: wd.check(now) for name, wd in self._watchdogs.items()}

    def watchdog_status(self) -> dict[str, WatchdogStatus]:
        """The last check of every module watchdog (each poll of its device checks it), by
        device; a device never checked yet is `not_armed`. For the controller's safety
        rule: alarm while any is not `armed`."""
        now = self.clock.monotonic()
        out: dict[str, WatchdogStatus] = {}
        for name, wd in self._watchdogs.items():
            out[name] = wd.status or WatchdogStatus(name, wd.profile, "not_armed",
                                                    "not checked yet", now)
        return out

    def watchdog(self, device: str) -> ModuleWatchdog:
        wd = self._watchdogs.get(device)
        if wd is None:
            raise InputError(f"no device {device!r} with a profile that drives an output")
        return wd

    def stop_watchdog(self, device: str) -> str:
        """Stop the module's watchdog and clear a run-out fault (WAGO 0x1008 = 0xAA55), as a
        commissioning check leaves it; '' when done, else why not."""
        wd = self._watchdogs.get(device)
        if wd is None:
            return f"no device {device!r} with a profile"
        return wd.stop()

    def watchdog_state(self, device: str) -> str:
        """'off', 'running', 'expired' or 'unknown: why', from the module's status register
        (for `io verify` and the write path)."""
        wd = self._watchdogs.get(device)
        if wd is None:
            return "unknown: no such device with a profile"
        return wd.state()

    def last_raw(self, name: str) -> dict[str, Any]:
        """The words (or bits) the last read of a signal got, and its status code, if any:
        for commissioning (`io verify` shows raw beside scaled)."""
        return {
            "words": self._raw.get(name),
            "status": self._raw.get(f"{name}#status", [None])[0],
        }


def _check_range(name: str, sig: SignalSpec, dev: _Device) -> RangeReport:
    """One channel's range code read and judged."""
    rc = sig.range_check
    assert rc is not None
    with dev.bus.lock:
        if not dev.bus.connect(force=True):
            return RangeReport(name, sig.device, "unreadable", f"bus {dev.bus.name} not connected")
        try:
            code = dev.bus.read(dev.target, rc.function, rc.address, 1, yield_first=False)[0]
        except BusFailure as failure:
            return RangeReport(name, sig.device, "unreadable",
                               f"{rc.function} {rc.address}: {failure.detail}")
    where = f"{rc.function} {rc.address} = 0x{code:02X}"
    problem = rc.judge(code)
    if problem:
        return RangeReport(name, sig.device, "wrong", f"{problem} ({where})")
    return RangeReport(name, sig.device, "ok", f"{rc.range_name} ({where})")
