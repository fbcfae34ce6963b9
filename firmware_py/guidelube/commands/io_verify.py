"""`guidelube io verify`: a guided, bounded commissioning check of a config's modules.

It checks, on the modules in hand, what the device profiles were transcribed from manuals to
say (docs/io.md, "Where each block comes from"):

1. inputs: every signal read once, raw words and scaled value with their quality; a signal
   that is not good fails the block it was read from;
2. outputs: each output pulsed ON for at most 1 s, read back ON and then OFF, only after the
   engineer confirms (a prompt on stdin, or --yes); the pump relay only with --with-pump;
   then the engineer says whether the output switched what it is wired to;
3. watchdog: each module whose watchdog is set over Modbus is armed with a short test time,
   an output of it is switched ON (after confirmation), every request stops, and after a
   bounded wait the module must have run out and dropped the output; the watchdog is then
   stopped and cleared (the controller arms it at start);
4. a report, Markdown and JSON (--report DIR), for the commissioning record.

Every output is switched OFF on every path (end, error, Ctrl-C, SIGTERM). Exit 0 only when
every step passed; a step the engineer declined, or that could not run, is not a pass (exit
1). An output pulsed under --yes is "unconfirmed": it switched, but nobody saw what, so the
addressing (ADAM 0- or 1-based) is not settled; a run whose only shortfall is that exits 3.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import time
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, TextIO

MAX_PULSE_S = 1.0
# the watchdog's test time and the wait for it: bounded, so the check ends by itself
MAX_TEST_TIMEOUT_S = 30.0
WAIT_MARGIN_S = 1.5
# a vendor-set watchdog is tested with the device's own watchdog_timeout_s, up to this wait
MAX_VENDOR_WAIT_S = 60.0


def register(isub: Any) -> None:
    v = isub.add_parser(
        "verify",
        help="commissioning check: signals, output pulses, watchdog, report",
        description="A guided, bounded commissioning check on the real modules: every "
        "signal raw and scaled with its quality; each output pulsed ON for at most 1 s after "
        "you confirm (the pump relay only with --with-pump); each Modbus watchdog armed and "
        "shown to drop its outputs when polling stops; a Markdown and JSON report. Exit 0 "
        "only when every step passed; 3 when outputs switched under --yes but nobody "
        "confirmed what they switched (addressing not confirmed); 1 otherwise.",
    )
    v.add_argument("--config", required=True, type=Path, metavar="FILE")
    v.add_argument("--yes", action="store_true",
                   help="confirm every step without asking (scripted commissioning)")
    v.add_argument("--with-pump", action="store_true",
                   help="also pulse the pump relay (pump_relay), at most 1 s")
    v.add_argument("--pulse", type=float, default=0.5, metavar="S",
                   help="how long each output is ON, s (default 0.5, at most 1)")
    v.add_argument("--watchdog-timeout", type=float, default=2.0, metavar="S",
                   help="the watchdog's time for the check, s (default 2, at most 30)")
    v.add_argument("--report", type=Path, metavar="DIR",
                   help="write io-verify-<UTC time>.md and .json here")
    v.add_argument("--json", action="store_true", help="print the report as JSON")
    v.set_defaults(func=run_verify)


@dataclass
class Step:
    kind: str  # "signal", "range", "output", "watchdog"
    name: str
    block: str  # the register block it checks, e.g. "wago-750-352-lube group relay"
    # "pass"; "fail"; "declined" (the engineer said no: not verified, the run fails);
    # "unconfirmed" (switching seen under --yes, addressing not confirmed: not a pass);
    # "not_checked" (by design: the pump without --with-pump, a watchdog set with the
    # vendor's tool; listed, and the run may still pass)
    status: str
    detail: str
    data: dict[str, Any] = field(default_factory=dict)
    source: str = ""

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "name": self.name,
            "block": self.block,
            "status": self.status,
            "detail": self.detail,
            "source": self.source,
            **self.data,
        }


class _Terminated(Exception):
    pass


class _Guard:
    """SIGTERM and Ctrl-C stop the check at once (a prompt, a pulse's wait), except inside a
    Modbus call: there the stop waits until the call returns. An exception raised in the
    middle of a transaction or of the bus lock could leave the bus held, and the OFFs of
    the `finally` waiting forever with an output ON. After the first stop, further signals
    are ignored, so that every output's OFF is written."""

    def __init__(self) -> None:
        self.depth = 0
        self.pending = False
        self.fired = False

    def handler(self, _signum: int, _frame: object) -> None:
        if self.fired:
            return
        if self.depth:
            self.pending = True
            return
        self.fired = True
        raise _Terminated()

    def call(self, fn: Any, *args: Any, **kwargs: Any) -> Any:
        self.depth += 1
        try:
            return fn(*args, **kwargs)
        finally:
            self.depth -= 1
            if not self.depth and self.pending and not self.fired:
                self.fired = True
                raise _Terminated()


class _GuardedIO:
    """A ModbusIO whose calls run under a _Guard."""

    def __init__(self, io: Any, guard: _Guard) -> None:
        self._io, self._guard = io, guard

    def __getattr__(self, name: str) -> Any:
        attr = getattr(self._io, name)
        if not callable(attr):
            return attr
        return lambda *a, **k: self._guard.call(attr, *a, **k)


class _Ask:
    """Questions on stdin (or --yes). No terminal and no answer is a no, never a yes."""

    def __init__(self, yes: bool, inp: TextIO, out: TextIO) -> None:
        self.yes, self.inp, self.out = yes, inp, out

    def __call__(self, question: str) -> tuple[bool, str]:
        if self.yes:
            return True, "--yes"
        print(f"{question} [y/N] ", end="", file=self.out, flush=True)
        line = self.inp.readline()
        if not line:
            print("(no answer: no)", file=self.out)
            return False, "no answer"
        ok = line.strip().lower() in ("y", "yes")
        return ok, "yes" if ok else "no"


def _block_of(cfg: Any, name: str) -> tuple[str, str, Any]:
    """(block name, its manual source, the resolved channel or None) of a signal."""
    sig = cfg.io.signals[name]
    dev = cfg.io.devices[sig.device]
    if sig.channel is None or dev.profile is None:
        return f"raw {sig.function} {sig.address} of device {sig.device}", "", None
    profile = cfg.io.profile(dev.profile)
    ch = profile.resolve(sig.group, sig.channel, sig.input_range)
    group = profile.groups[ch.group]
    return f"{profile.id} group {ch.group}", group.source or profile.source, ch


def _check_signals(cfg: Any, io: Any, out: TextIO, quiet: bool) -> list[Step]:
    steps: list[Step] = []
    readings = io.read_all(force=True)
    for name, r in readings.items():
        block, source, ch = _block_of(cfg, name)
        raw = io.last_raw(name)
        where = ""
        if ch is not None:
            where = f"{ch.function} {ch.address}"
            if ch.readback_address is not None:
                where += f" (read back at {ch.readback_function} {ch.readback_address})"
            if ch.status is not None:
                where += f", status {ch.status.function} {ch.status.address}"
        else:
            sig = cfg.io.signals[name]
            where = f"{sig.function} {sig.address}"
        ok = r.ok
        detail = f"{r.quality}" + (f": {r.detail}" if r.detail else "")
        steps.append(Step(
            "signal", name, block, "pass" if ok else "fail", detail,
            {"value": r.value, "unit": r.unit, "quality": str(r.quality),
             "raw": raw["words"], "status_raw": raw["status"], "where": where},
            source,
        ))
        if not quiet:
            shown = _shown(r.value)
            print(f"  {'ok  ' if ok else 'FAIL'} {name:<18} raw {raw['words']} "
                  f"-> {shown} {r.unit} {r.quality}{(' (' + r.detail + ')') if r.detail else ''}"
                  f"   [{block}, {where}]", file=out)
    return steps


def _check_ranges(cfg: Any, io: Any, out: TextIO) -> list[Step]:
    """Each channel's range as its module reports it (ADAM type code, E1240 AI mode) against
    the config's input_range: another range fails its block; a module that refuses the
    register is listed, not passed."""
    steps = []
    for r in io.check_ranges():
        block, source, _ch = _block_of(cfg, r.signal)
        status = {"ok": "pass", "wrong": "fail"}.get(r.status, "not_checked")
        detail = r.detail if r.status != "unreadable" else (
            f"range not confirmed: the module did not give its range code ({r.detail})")
        steps.append(Step("range", r.signal, f"{block} range", status, detail, {}, source))
        mark = {"pass": "ok  ", "fail": "FAIL"}.get(status, "--  ")
        print(f"  {mark} range of {r.signal}: {detail}", file=out)
    return steps


def _outputs(cfg: Any, io: Any) -> list[str]:
    return list(io.output_names)


def _switch(io: Any, name: str, on: bool) -> Any:
    r = io.write_coil(name, on)
    if not r.ok and not on:
        r = io.write_coil(name, False)  # the OFF matters more than a prompt end
    return r


def _pulse_outputs(cfg: Any, io: Any, args: argparse.Namespace, ask: _Ask, out: TextIO,
                   pump_signal: str | None) -> list[Step]:
    steps: list[Step] = []
    for name in _outputs(cfg, io):
        block, source, _ch = _block_of(cfg, name)
        if name == pump_signal and not args.with_pump:
            steps.append(Step("output", name, block, "not_checked",
                              "the pump relay is pulsed only with --with-pump", {}, source))
            continue
        ok, answer = ask(f"Pulse {name} ON for {args.pulse:g} s?")
        if not ok:
            steps.append(Step("output", name, block, "declined", f"not confirmed ({answer})",
                              {}, source))
            continue
        problems: list[str] = []
        on = off = None
        try:
            on = io.write_coil(name, True)
            if not on.ok:
                problems.append(f"ON not confirmed: {on.quality}: {on.detail}")
            else:
                time.sleep(args.pulse)
        finally:
            off = _switch(io, name, False)
        if not off.ok:
            problems.append(f"OFF NOT confirmed: {off.quality}: {off.detail}: switch it off "
                            "at the cabinet")
        seen: str | None = None
        if not problems:
            saw, seen = ask(f"Did {name} switch what it is wired to (lamp, contactor, pump)?")
            if not saw:
                problems.append(f"the engineer did not see it switch ({seen})")
        if problems:
            status, detail = "fail", "; ".join(problems)
        elif seen == "--yes":
            # the module switched something, but nobody looked at what: whether this is
            # the output wired to it (ADAM 0- or 1-based addressing) is still open
            status = "unconfirmed"
            detail = ("read back ON, then OFF; switching seen, addressing not confirmed "
                      "(--yes: nobody looked at what it switched)")
        else:
            status, detail = "pass", "read back ON, then OFF; seen switching (confirmed)"
        steps.append(Step("output", name, block, status, detail,
                          {"pulse_s": args.pulse, "on": on.to_dict() if on else None,
                           "off": off.to_dict() if off else None}, source))
        mark = {"pass": "ok  ", "unconfirmed": "??  "}.get(status, "FAIL")
        print(f"  {mark} {name}: {detail}", file=out)
    return steps


def _check_watchdogs(cfg: Any, io: Any, args: argparse.Namespace, ask: _Ask, out: TextIO,
                     pump_signal: str | None) -> list[Step]:
    steps: list[Step] = []
    reports = io.arm_watchdog(test_timeout_s=args.watchdog_timeout)
    for rep in reports:
        prof = cfg.io.profile(rep.profile)
        wd = prof.watchdog
        block = f"{rep.profile} watchdog"
        source = (wd.source if wd is not None else "") or prof.source
        if rep.status == "manual":
            steps.append(_silence_test(cfg, io, args, ask, out, pump_signal, rep, block,
                                       source))
            continue
        if rep.status != "armed":
            steps.append(Step("watchdog", rep.device, block, "fail",
                              f"arming failed: {rep.detail}", {}, source))
            print(f"  FAIL watchdog of {rep.device}: {rep.detail}", file=out)
            continue
        outs = [n for n in _outputs(cfg, io) if cfg.io.signals[n].device == rep.device]
        candidates = [n for n in outs if n != pump_signal] or (
            [n for n in outs if n == pump_signal and args.with_pump])
        if not candidates:
            io.stop_watchdog(rep.device)
            steps.append(Step("watchdog", rep.device, block, "not_checked",
                              "armed, but no output of this module may be switched for the "
                              "drop test (the pump relay needs --with-pump)", {}, source))
            continue
        name = candidates[0]
        ok, answer = ask(f"Switch {name} ON and stop polling: the watchdog of {rep.device} "
                         f"should drop it within {args.watchdog_timeout:g} s. Go?")
        if not ok:
            io.stop_watchdog(rep.device)
            steps.append(Step("watchdog", rep.device, block, "declined",
                              f"armed; drop test not confirmed ({answer})", {}, source))
            continue
        problems: list[str] = []
        data: dict[str, Any] = {"output": name, "timeout_s": args.watchdog_timeout}
        try:
            on = io.write_coil(name, True)
            if not on.ok:
                problems.append(f"{name} ON not confirmed: {on.quality}: {on.detail}")
            else:
                # silence: no request to anyone for the test time and a margin
                wait = args.watchdog_timeout + WAIT_MARGIN_S
                data["waited_s"] = wait
                time.sleep(wait)
                state = io.watchdog_state(rep.device)
                data["state_after"] = state
                if state != "expired":
                    problems.append(f"after {wait:g} s of silence the watchdog is {state}, "
                                    "not run out")
                # a run-out coupler answers exception 4 to everything but its watchdog
                # registers: stopped (which resets the fault), the output reads what the
                # time-out left, before anything switches it again
                stopped = io.stop_watchdog(rep.device)
                if stopped:
                    problems.append(f"stopping the watchdog: {stopped}")
                r = io.read([name], force=True)[name]
                data["output_after"] = r.to_dict()
                if not (r.ok and r.value is False):
                    problems.append(f"{name} still reads {r.value} ({r.quality}) after the "
                                    "time-out: the module did not drop it")
        finally:
            stopped = io.stop_watchdog(rep.device)
            if stopped:
                problems.append(f"stopping the watchdog: {stopped}")
            off = _switch(io, name, False)
            if not off.ok:
                problems.append(f"{name} OFF NOT confirmed: {off.detail}: switch it off at the "
                                "cabinet")
        status = "fail" if problems else "pass"
        detail = "; ".join(problems) or (
            f"armed ({rep.detail.split(';')[0]}); {name} ON, polling stopped: the module ran "
            f"out and dropped {name}; then stopped and cleared")
        steps.append(Step("watchdog", rep.device, block, status, detail, data, source))
        print(f"  {'ok  ' if status == 'pass' else 'FAIL'} watchdog of {rep.device}: {detail}",
              file=out)
    return steps


def _silence_test(cfg: Any, io: Any, args: argparse.Namespace, ask: _Ask, out: TextIO,
                  pump_signal: str | None, rep: Any, block: str, source: str) -> Step:
    """A watchdog set with the vendor's tool, proven by silence: an output ON, no request to
    any module for the device's watchdog_timeout_s and a margin, then the output must read
    OFF. The box cannot read that setting; only this shows it is there."""
    dev_cfg = cfg.io.devices[rep.device]
    profile = cfg.io.profile(rep.profile)
    from guidelube.io.watchdog import vendor_setting

    setting = vendor_setting(profile.vendor)
    timeout_s = dev_cfg.watchdog_timeout_s
    outs = [n for n in _outputs(cfg, io) if cfg.io.signals[n].device == rep.device]
    candidates = [n for n in outs if n != pump_signal] or (
        [n for n in outs if n == pump_signal and args.with_pump])
    if not candidates:
        return Step("watchdog", rep.device, block, "not_checked",
                    f"set with the vendor's tool ({setting}); no output of this module may "
                    "be switched for the silence test (the pump relay needs --with-pump)",
                    {}, source)
    if timeout_s + WAIT_MARGIN_S > MAX_VENDOR_WAIT_S:
        return Step("watchdog", rep.device, block, "not_checked",
                    f"set with the vendor's tool ({setting}); watchdog_timeout_s = "
                    f"{timeout_s:g} is longer than this check waits ({MAX_VENDOR_WAIT_S:g} s)",
                    {}, source)
    name = candidates[0]
    ok, answer = ask(f"Switch {name} ON and stop polling: the watchdog set on {rep.device} "
                     f"(watchdog_timeout_s = {timeout_s:g}) should drop it. Go?")
    if not ok:
        return Step("watchdog", rep.device, block, "declined",
                    f"silence test not confirmed ({answer})", {}, source)
    problems: list[str] = []
    wait = timeout_s + WAIT_MARGIN_S
    data: dict[str, Any] = {"output": name, "timeout_s": timeout_s, "waited_s": wait}
    try:
        on = io.write_coil(name, True)
        if not on.ok:
            problems.append(f"{name} ON not confirmed: {on.quality}: {on.detail}")
        else:
            time.sleep(wait)  # silence: no request to anyone
            r = io.read([name], force=True)[name]
            data["output_after"] = r.to_dict()
            if not (r.ok and r.value is False):
                problems.append(
                    f"{name} still reads {_shown(r.value)} ({r.quality}) after {wait:g} s of "
                    f"silence: the module's watchdog is not set; set it {setting}")
    finally:
        off = _switch(io, name, False)
        if not off.ok:
            problems.append(f"{name} OFF NOT confirmed: {off.detail}: switch it off at the "
                            "cabinet")
    status = "fail" if problems else "pass"
    detail = "; ".join(problems) or (
        f"set with the vendor's tool; {name} ON, polling stopped: the module dropped it "
        f"within {wait:g} s")
    print(f"  {'ok  ' if status == 'pass' else 'FAIL'} watchdog of {rep.device}: {detail}",
          file=out)
    return Step("watchdog", rep.device, block, status, detail, data, source)


def _shown(value: Any) -> str:
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "ON" if value else "OFF"
    return f"{value:.6g}"


STATUSES = ("pass", "unconfirmed", "fail", "declined", "not_checked")


def _counts_text(counts: dict[str, int]) -> str:
    return (f"{counts['pass']} passed, {counts['unconfirmed']} unconfirmed, "
            f"{counts['fail']} failed, {counts['declined']} declined, "
            f"{counts['not_checked']} not checked")


def _verdict(report: dict[str, Any]) -> str:
    if report["passed"]:
        return "PASS"
    counts = report["counts"]
    if not report["interrupted"] and counts["unconfirmed"] and not (
            counts["fail"] or counts["declined"]):
        return "UNCONFIRMED"
    return "FAIL"


def render_markdown(report: dict[str, Any]) -> str:
    lines = [
        "# guidelube io verify",
        "",
        f"- config: `{report['config']}`",
        f"- started: {report['started']}, finished: {report['finished']}",
        f"- guidelube {report['version']}",
        f"- result: **{_verdict(report)}** "
        f"({_counts_text(report['counts'])})",
        "",
    ]
    titles = {"signal": "Signals (raw and scaled)", "range": "Channel ranges on the modules",
              "output": "Outputs (pulsed)", "watchdog": "Module watchdogs"}
    for kind, title in titles.items():
        rows = [s for s in report["steps"] if s["kind"] == kind]
        if not rows:
            continue
        lines += [f"## {title}", ""]
        if kind == "signal":
            lines += ["| signal | result | raw | value | quality | block | where |",
                      "|---|---|---|---|---|---|---|"]
            for s in rows:
                value = _shown(s["value"])
                lines.append(f"| {s['name']} | {s['status']} | {s['raw']} | {value} "
                             f"{s['unit']} | {s['detail']} | {s['block']} | {s['where']} |")
        else:
            lines += ["| name | result | block | detail |", "|---|---|---|---|"]
            for s in rows:
                lines.append(f"| {s['name']} | {s['status']} | {s['block']} | {s['detail']} |")
        lines.append("")
    failed = [s for s in report["steps"] if s["status"] == "fail"]
    if failed:
        lines += ["## Failed blocks", ""]
        for s in failed:
            lines.append(f"- **{s['block']}** ({s['name']}): {s['detail']}"
                         + (f" Source: {s['source']}" if s["source"] else ""))
        lines.append("")
    return "\n".join(lines)


def run_verify(args: argparse.Namespace) -> int:
    from guidelube import __version__
    from guidelube.clock import RealClock
    from guidelube.config import load_config
    from guidelube.errors import ConfigError, InputError
    from guidelube.inputs import open_inputs

    if not 0 < args.pulse <= MAX_PULSE_S:
        raise InputError(f"--pulse {args.pulse:g}: must be > 0 and <= {MAX_PULSE_S:g} s")
    if not 0 < args.watchdog_timeout <= MAX_TEST_TIMEOUT_S:
        raise InputError(f"--watchdog-timeout {args.watchdog_timeout:g}: must be > 0 and <= "
                         f"{MAX_TEST_TIMEOUT_S:g} s")
    cfg = load_config(args.config)
    if not cfg.io.signals:
        raise ConfigError(f"{args.config.name} [io]: no signals configured")
    pump_signal = cfg.controller.signals.pump_relay or None
    if args.with_pump and args.pulse > cfg.pump.max_on_s:
        raise InputError(f"--pulse {args.pulse:g}: above [pump] max_on_s")
    if args.report is not None and not args.report.is_dir():
        raise InputError(f"--report {args.report}: not a directory")
    out = sys.stderr if args.json else sys.stdout
    ask = _Ask(args.yes, sys.stdin, out)
    started = datetime.now(UTC)
    guard = _Guard()
    io = _GuardedIO(open_inputs(cfg.io, RealClock()), guard)
    previous = signal.signal(signal.SIGTERM, guard.handler)
    previous_int = signal.signal(signal.SIGINT, guard.handler)
    steps: list[Step] = []
    interrupted = False
    try:
        io.open()
        print("1. signals", file=out)
        steps += _check_signals(cfg, io, out, quiet=False)
        steps += _check_ranges(cfg, io, out)
        print("2. outputs", file=out)
        steps += _pulse_outputs(cfg, io, args, ask, out, pump_signal)
        print("3. module watchdogs", file=out)
        steps += _check_watchdogs(cfg, io, args, ask, out, pump_signal)
    except (KeyboardInterrupt, _Terminated):
        interrupted = True
    finally:
        for name in _outputs(cfg, io):
            off = _switch(io, name, False)
            if not off.ok:
                print(f"{name} OFF NOT confirmed: {off.detail}: switch it off at the cabinet",
                      file=sys.stderr)
        io.close()
        signal.signal(signal.SIGTERM, previous)
        signal.signal(signal.SIGINT, previous_int)
    counts = {k: sum(1 for s in steps if s.status == k) for k in STATUSES}
    passed = (not interrupted and counts["fail"] == 0 and counts["declined"] == 0
              and counts["unconfirmed"] == 0 and bool(steps))
    report = {
        "format": "guidelube.io-verify",
        "version": __version__,
        "config": str(args.config),
        "started": started.isoformat(timespec="seconds"),
        "finished": datetime.now(UTC).isoformat(timespec="seconds"),
        "interrupted": interrupted,
        "passed": passed,
        "counts": counts,
        "steps": [s.to_dict() for s in steps],
    }
    if args.report is not None:
        stamp = started.strftime("%Y%m%dT%H%M%SZ")
        md = args.report / f"io-verify-{stamp}.md"
        js = args.report / f"io-verify-{stamp}.json"
        md.write_text(render_markdown(report) + "\n", encoding="utf-8")
        js.write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
        print(f"report: {md} and {js}", file=out)
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        verdict = _verdict(report)
        print(f"{verdict}: {_counts_text(counts)}" + (" (interrupted)" if interrupted else ""))
        for s in steps:
            if s.status == "fail":
                print(f"  failed block {s.block} ({s.name}): {s.detail}")
            elif s.status == "unconfirmed":
                print(f"  unconfirmed block {s.block} ({s.name}): {s.detail}")
    if interrupted:
        return 130
    if passed:
        return 0
    return 3 if _verdict(report) == "UNCONFIRMED" else 1
