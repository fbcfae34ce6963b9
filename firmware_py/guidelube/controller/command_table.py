"""The controller's commands: one function per command name, in one table (COMMANDS).

Each takes the controller and the validated arguments (guidelube.controller.commands
parse_args), returns the result or raises GuidelubeError with a one-line reason, and
changes nothing when it refuses. They run on the control loop's thread, between ticks,
through the one command path (commands.run_command). Adding a command: a model in
commands.COMMAND_MODELS, a function here, an entry in COMMANDS, a line in docs.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from guidelube.config.controller import MODE_NAMES
from guidelube.controller.safety import ACK_CLEARS
from guidelube.core.cycle import Phase
from guidelube.errors import GuidelubeError, InputError

if TYPE_CHECKING:
    from guidelube.controller.loop import Controller

Handler = Callable[["Controller", dict[str, Any]], dict[str, Any]]


def job(ctl: Controller, args: dict[str, Any]) -> dict[str, Any]:
    conditions: dict[str, float] = {}
    for key in ("speed_rpm", "doc_mm", "feed_mm_rev"):
        v = args.get(key)
        if (isinstance(v, bool) or not isinstance(v, int | float)
                or not math.isfinite(v) or v <= 0):
            raise InputError(f"job {key} = {v!r}: must be a number > 0")
        conditions[key] = float(v)
    ctl.job = conditions
    # the job's name and material, for the web page; in memory only (the conditions are
    # the record)
    ctl.job_label = {k: str(args[k]) for k in ("job_id", "material") if args.get(k)}
    ctl.save_state()
    # the plausibility warning: conditions a model would not be trusted with, or would
    # extrapolate to (the job is set all the same; the decision falls back if need be)
    warnings = ctl.models.plausibility(dict(conditions),
                                       ctl.cfg.supervision.extrapolation_margin)
    return {"ok": True, "job": conditions, "warnings": warnings}


def mode(ctl: Controller, args: dict[str, Any]) -> dict[str, Any]:
    m = args.get("mode")
    if m not in MODE_NAMES:
        raise InputError(f"mode = {m!r}: must be one of {', '.join(MODE_NAMES)}")
    ctl.mode = str(m)
    ctl.store.set_meta("mode", ctl.mode)
    ctl.publish_state()
    return {"ok": True, "mode": ctl.mode}


def lube_now(ctl: Controller, args: dict[str, Any]) -> dict[str, Any]:
    # the request is judged before the pump's state: a bad argument gets the same answer
    # whatever the pump is doing
    max_on_s = ctl.cfg.pump.max_on_s
    secs = args.get("seconds", ctl.cfg.control.ordinary_on_s)
    if (isinstance(secs, bool) or not isinstance(secs, int | float)
            or not 0 < secs <= max_on_s):
        raise InputError(f"lube-now seconds = {secs!r}: must be > 0 and <= {max_on_s:g} "
                         "([pump] max_on_s)")
    s = ctl.cycle.state
    if s.phase is Phase.PUMPING:
        raise GuidelubeError("lube-now: a pump cycle is running")
    if s.phase is Phase.FAULT:
        raise GuidelubeError(f"lube-now: pump in fault ({s.fault_reason})")
    wait_s = ctl.relay.ready_in()
    if wait_s > 0:
        # the relay guard would refuse the ON: say so now instead of recording oil that
        # would never come (oil is what the relay did)
        why = (f"the pump rests for [pump] min_off_s = {ctl.cfg.pump.min_off_s:g} s after "
               f"its last OFF: {wait_s:.0f} s left" if wait_s != float("inf")
               else "the relay's last OFF is not confirmed")
        raise GuidelubeError(f"lube-now: refused by the relay guard ({why}); nothing changed")
    ctl.manual_cycle(float(secs))
    return {"ok": True, "seconds": float(secs)}


def alarm_ack(ctl: Controller, args: dict[str, Any]) -> dict[str, Any]:
    code = args.get("code")
    now = ctl.clock.time()
    acked = [a["code"] for a in ctl.store.active_alarms()
             if code in (None, a["code"]) and ctl.store.ack_alarm(a["code"], now)]
    for done in set(acked) & ACK_CLEARS:  # a past event, read and acknowledged
        ctl.store.clear_alarm(done, now)
    for rule in ctl.supervisors.rules:
        rule.acknowledged(code, ctl)
    return {"ok": True, "acked": acked}


def reservoir_refilled(ctl: Controller, args: dict[str, Any]) -> dict[str, Any]:
    cap = args.get("capacity_ml")
    if cap is not None and (isinstance(cap, bool) or not isinstance(cap, int | float)
                            or cap <= 0):
        raise InputError(f"reservoir-refilled capacity_ml = {cap!r}: must be > 0")
    ctl.store.reservoir_refilled(ctl.clock.time(), float(cap) if cap is not None else None)
    for rule in ctl.supervisors.rules:
        rule.refilled(ctl)
    return {"ok": True, "reservoir": ctl.store.reservoir()}


def _rollout(name: str) -> Handler:
    def run(ctl: Controller, args: dict[str, Any]) -> dict[str, Any]:
        if ctl.model_rollout is None:
            raise GuidelubeError(f"{name}: model roll-out is not configured on this box")
        result, models = ctl.model_rollout.command(name, args)
        if models is not None:
            ctl.models = models
        return result

    return run


COMMANDS: dict[str, Handler] = {
    "job": job,
    "mode": mode,
    "lube-now": lube_now,
    "alarm-ack": alarm_ack,
    "reservoir-refilled": reservoir_refilled,
    "fis-update": _rollout("fis-update"),
    "fis-rollback": _rollout("fis-rollback"),
}
