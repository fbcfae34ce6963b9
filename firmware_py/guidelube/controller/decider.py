"""The decision at the start of a cycle, as a value: `Decider.decide` takes this tick's
signals (a `SignalView`), the models and what the controller knows of the machine (a
`DecisionContext`), and returns a `DecisionRecord`: the decision (None: skip, the machine
is idle or its conditions are about to arrive), the inputs and reasons the cycle record
keeps, where the inputs came from, the shadow decision, and the effects the controller
is to carry out (alarms raised or cleared, the trust rule's new state).

It owns no state and changes none: it reads the supervisors' judgements through their
pure methods (`TrustSupervisor.judge`, `PlausibilitySupervisor.judge`) and leaves
committing them to the controller, so every rule of the decision can be tested without a
loop, a bus or a clock.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from guidelube.cnc.link import CncView
from guidelube.config import Config
from guidelube.controller.models import ModelSet
from guidelube.controller.supervisors import (
    PlausibilitySupervisor,
    TrustSupervisor,
    TrustVerdict,
)
from guidelube.core.control_law import (
    Decision,
    decide,
    highest_level_decision,
    ordinary_decision,
    resolve_friction_margin,
)
from guidelube.errors import InputError
from guidelube.signals import SignalView

# how long a cycle due just as the machine starts moving waits for the cutting conditions
CONDITIONS_GRACE_S = 10.0

Conditions = dict[str, float | None]


def conditions_key(cond: Mapping[str, float | None]) -> tuple[float, ...]:
    """The conditions as a key: an IM measured under them is used only under the same."""
    return tuple(round(float(v), 6) if v is not None else math.nan for v in cond.values())


def _cnc_doc(cfg: Config, job: Mapping[str, float] | None,
             cnc: CncView | None) -> tuple[float | None, str]:
    """With the CNC as the source: the DOC of [cnc] programs for the active program, else
    the job command's, else [cutting] doc_mm; and where it came from."""
    if cnc is not None and cnc.doc_mm is not None:
        return cnc.doc_mm, f"program {cnc.program}"
    if job is not None and job.get("doc_mm") is not None:
        return job.get("doc_mm"), "job"
    if cfg.cutting.doc_mm is not None:
        return cfg.cutting.doc_mm, "config"
    return None, "unknown"


def condition_sources(cfg: Config, job: Mapping[str, float] | None,
                      cnc: CncView | None = None) -> dict[str, str]:
    """Where each cutting condition of this tick comes from (the cycle record's
    inputs.sources): cnc, program NAME, job, plc or config."""
    src = cfg.cutting.source
    if src == "cnc":
        return {"speed_rpm": "cnc", "feed_mm_rev": "cnc", "doc_mm": _cnc_doc(cfg, job, cnc)[1]}
    name = {"plc": "plc", "command": "job" if job is not None else "config"}.get(src, "config")
    return dict.fromkeys(("speed_rpm", "doc_mm", "feed_mm_rev"), name)


def cutting_conditions(cfg: Config, view: SignalView,
                       job: Mapping[str, float] | None,
                       cnc: CncView | None = None) -> Conditions:
    """S, a_p and f as the configured source says: the PLC's signals, the CNC bridge (S and
    f; the DOC of the active program, the job's or the config's), the last job command, or
    the configuration's fixed values."""
    c = cfg.cutting
    sig = cfg.controller.signals
    default = {"speed_rpm": c.speed_rpm, "doc_mm": c.doc_mm, "feed_mm_rev": c.feed_mm_rev}
    if c.source == "cnc":
        # the bridge's values as the link judged them: unknown when stale or refused
        return {"speed_rpm": cnc.speed_rpm if cnc is not None else None,
                "doc_mm": _cnc_doc(cfg, job, cnc)[0],
                "feed_mm_rev": cnc.feed_mm_rev if cnc is not None else None}
    if c.source == "plc":
        # a stopped spindle reads 0: no cutting conditions, not conditions of 0
        return {
            k: (v if v is not None and v > 0 else None)
            for k, v in (
                ("speed_rpm", view.value(sig.plc_speed)),
                ("doc_mm", view.value(sig.plc_doc)),
                ("feed_mm_rev", view.value(sig.plc_feed)),
            )
        }
    if c.source == "command" and job is not None:
        return {k: job.get(k) for k in default}
    return dict(default)


@dataclass(frozen=True)
class DecisionContext:
    """What the controller knows besides this tick's signals, as values."""

    mode: str  # smart, shadow or ordinary (the run mode)
    mono: float  # the decision's monotonic time
    lubricate: bool  # the idle rule's answer: a cycle is wanted now
    lubricate_why: str  # and why (power-on, max gap, motion unknown, ...)
    motion_unknown: bool
    moving_since: float | None  # when the current spell of motion began (monotonic)
    conditions: Conditions  # as cutting_conditions read them this tick
    last_conditions: Conditions | None  # the last complete ones (the last cut's)
    # per axis: (IM, the key of the conditions it was measured under)
    im: Mapping[str, tuple[float, tuple[float, ...]]]
    over_temperature: str | None  # the over-temperature rule's reason while active
    storage_error: str | None  # the state database's write error, while failing
    # where each condition came from ([cutting] source; condition_sources)
    condition_sources: Mapping[str, str] = field(default_factory=dict)
    cnc: CncView | None = None  # the CNC bridge's values this tick (source "cnc")


@dataclass(frozen=True)
class DecisionRecord:
    """One decision and everything said about it.

    `decision` None: no cycle starts now (`skip_reason` says why). `inputs`, `reasons` and
    `shadow` go into the cycle's record as they are; `sources` says where the inputs came
    from (the conditions, each axis's IM); `alarms` are (code, message) to raise, or
    (code, None) to clear, in order; `trust` the trust rule's state after this decision
    (None when it was not consulted); `view` the values the controller shows."""

    decision: Decision | None
    inputs: dict[str, Any] = field(default_factory=dict)
    sources: dict[str, str] = field(default_factory=dict)
    reasons: list[str] = field(default_factory=list)
    shadow: dict[str, Any] | None = None
    skip_reason: str = ""
    alarms: tuple[tuple[str, str | None], ...] = ()
    trust: TrustVerdict | None = None
    view: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def manual(cls, decision: Decision) -> DecisionRecord:
        """An operator's lube-now cycle."""
        return cls(decision, inputs={"manual": True}, sources={"decision": "command"},
                   reasons=["lube-now command"])


@dataclass
class _Smart:
    """What the smart path found (internal to one call of `decide`)."""

    decision: Decision | None = None
    alarms: list[tuple[str, str | None]] = field(default_factory=list)
    trust: TrustVerdict | None = None
    view: dict[str, Any] = field(default_factory=dict)


class Decider:
    """The decision rules (docs/controller.md, "The decision"). Holds only configuration
    and the supervisors' pure judges."""

    def __init__(self, cfg: Config, trust: TrustSupervisor,
                 plausibility: PlausibilitySupervisor) -> None:
        self.cfg = cfg
        self.trust = trust
        self.plausibility = plausibility

    def decide(self, view: SignalView, models: ModelSet,
               ctx: DecisionContext) -> DecisionRecord:
        if not ctx.lubricate:
            return DecisionRecord(None, skip_reason=ctx.lubricate_why)
        why = ctx.lubricate_why
        cond = dict(ctx.conditions)
        started = ctx.moving_since
        if (any(v is None for v in cond.values()) and started is not None
                and ctx.mono - started < CONDITIONS_GRACE_S and ctx.mode != "ordinary"):
            # the machine has just started: the PLC's conditions may arrive a poll later
            # than the motion (separate Modbus requests); wait for them a little
            return DecisionRecord(None, skip_reason="waiting for the cutting conditions")
        # "motion unknown" is said after the decision's own reasons (the fallback first)
        reasons = [why] if why and not ctx.motion_unknown else []
        after = [why] if why and ctx.motion_unknown else []
        sources = {"conditions": {"command": "job command", "plc": "PLC", "cnc": "CNC"}.get(
            self.cfg.cutting.source, "config")}
        if self.cfg.cutting.source == "cnc" and ctx.cnc is not None and ctx.cnc.problem:
            # announced: the fallback says why the CNC's conditions are unknown
            reasons.append(f"CNC: {ctx.cnc.problem}: cutting conditions unknown")
        spindle_stopped = (any(v is None for v in cond.values())
                           and self._spindle_stopped(view, ctx))
        if spindle_stopped and ctx.last_conditions is not None:
            # a stopped spindle is not a sensor fault: the guideways are as the last cut
            # left them, so the decision is taken for the conditions of that cut
            cond = dict(ctx.last_conditions)
            sources["conditions"] = "last cut"
            reasons.append("spindle stopped: conditions of the last cut (" + ", ".join(
                f"{k} {v:g}" for k, v in cond.items() if v is not None) + ")")
        inputs: dict[str, Any] = {"conditions": cond}
        if ctx.condition_sources:
            inputs["sources"] = dict(ctx.condition_sources)
        model_ids = {k: v.get("identity") for k, v in models.versions().items()}
        if spindle_stopped and ctx.last_conditions is None:
            # no cut seen since the start: nothing to decide with, and nothing wrong
            reasons.append("spindle stopped and no cut seen yet: ordinary")
            inputs["models"] = model_ids
            ordinary = ordinary_decision(self.cfg.control)
            return DecisionRecord(
                ordinary, inputs, sources, reasons,
                view={"decision": ordinary.to_dict(), "shadow": None, "reasons": reasons})
        smart = _Smart()
        if ctx.mode != "ordinary":
            smart = self._smart(view, models, ctx, reasons, inputs, sources)
        ordinary = ordinary_decision(self.cfg.control)
        shadow = None
        if ctx.storage_error is not None:
            # nothing can be recorded: the maker's timer, which needs no history
            reasons.append(f"ordinary: state storage failing ({ctx.storage_error})")
            chosen = ordinary
        elif ctx.mode == "smart":
            chosen = smart.decision or ordinary
        else:
            chosen = ordinary
            if ctx.mode == "shadow":
                shadow = smart.decision.to_dict() if smart.decision is not None else None
        inputs["models"] = model_ids
        reasons.extend(after)
        shown = dict(smart.view, decision=chosen.to_dict(), shadow=shadow, reasons=reasons)
        return DecisionRecord(chosen, inputs, sources, reasons, shadow,
                              alarms=tuple(smart.alarms), trust=smart.trust, view=shown)

    def _spindle_stopped(self, view: SignalView, ctx: DecisionContext) -> bool:
        """The PLC's conditions read good and fresh (a 0 among them is a stopped spindle),
        rather than unknown because a signal failed; with the CNC as the source, the bridge
        read the spindle good at 0."""
        if self.cfg.cutting.source == "cnc":
            return bool(ctx.cnc is not None and ctx.cnc.spindle_stopped)
        if self.cfg.cutting.source != "plc":
            return False
        sig = self.cfg.controller.signals
        names = (sig.plc_speed, sig.plc_doc, sig.plc_feed)
        return all(n and view.problem(n) is None for n in names)

    def _smart(self, view: SignalView, models: ModelSet, ctx: DecisionContext,
               reasons: list[str], inputs: dict[str, Any],
               sources: dict[str, str]) -> _Smart:
        out = _Smart()
        sig = self.cfg.controller.signals
        margin_cfg = self.cfg.supervision.extrapolation_margin
        problems: list[str] = []
        cond = inputs["conditions"]
        if any(v is None for v in cond.values()):
            problems.append("cutting conditions unknown")
        axes = models.axes() or ["z"]
        needed = {"z": sig.z_current, "x": sig.x_current}
        per_axis: dict[str, tuple[float, float]] = {}
        for axis in axes:
            if needed[axis]:
                problem = view.problem(needed[axis])
                p = f"{axis}_current {problem}" if problem else None
            else:
                p = f"no {axis}_current signal configured"
            if p:
                problems.append(p)
            for slot in (f"friction_{axis}", f"current_{axis}"):
                if slot in models.errors:
                    problems.append(f"no valid {slot} model")
                elif slot not in models.predictors:
                    problems.append(f"no {slot} model configured")
            if problems or any(v is None for v in cond.values()):
                continue
            f = models.predictors[f"friction_{axis}"].predict(cond, margin_cfg)
            i = models.predictors[f"current_{axis}"].predict(cond, margin_cfg)
            problems.extend(f.problems + i.problems)
            if not (f.problems or i.problems):
                per_axis[axis] = (f.value, i.value)
                inputs[f"f_dry_{axis}_n"] = f.value
                inputs[f"i_dry_{axis}_a"] = i.value
                for slot, pred in ((f"friction_{axis}", f), (f"current_{axis}", i)):
                    if pred.outside_domain:
                        # flagged, not refused: the model still answers, and the record
                        # says that the answer is an extrapolation
                        inputs.setdefault("extrapolated", []).append(slot)
                        reasons.append(
                            f"{slot}: outside the model's training domain (extrapolated)")
        # IM per axis (the last cutting window's, when it was under these conditions), and
        # whether it can be true beside I_dry: an implausible pair falls back, never doses less
        key = conditions_key(cond)
        im_used: dict[str, tuple[float, bool]] = {}
        implausible: list[str] = []
        source = {"command": "job command", "plc": "PLC", "cnc": "CNC"}.get(
            self.cfg.cutting.source, "configured")
        for axis, (_f_dry, i_dry) in per_axis.items():
            im = ctx.im.get(axis)
            measured = im is not None and im[1] == key
            im_used[axis] = (im[0] if im is not None and measured else i_dry, measured)
            sources[f"im_{axis}"] = "last cut" if measured else "I_dry"
            if measured and (why := self.plausibility.judge(
                    axis, im_used[axis][0], i_dry, source)):
                implausible.append(why)
        problems.extend(implausible)
        if implausible:
            out.alarms.append(("implausible_current", "; ".join(implausible)))
        elif per_axis:
            out.alarms.append(("implausible_current", None))
        if ctx.over_temperature is not None:
            reasons.append(f"over-temperature ({ctx.over_temperature}): highest level")
            out.decision = highest_level_decision(self.cfg.control)
            return out
        out.trust = self.trust.judge(sorted(set(problems)))
        fallback = out.trust.result
        if fallback is not None:
            reasons.append(f"ordinary fallback: {fallback}")
            if problems:
                out.alarms.append(("untrusted_inputs", fallback))
            return out
        out.alarms.append(("untrusted_inputs", None))
        best: Decision | None = None
        for axis, (f_dry, i_dry) in per_axis.items():
            im_a, measured = im_used[axis]
            if not measured:
                reasons.append(f"{axis}: IM not measured under these conditions yet: R = 1")
            inputs[f"im_{axis}_a"] = im_a
            quantiles = models.predictors[f"friction_{axis}"].residual_quantiles
            margin, margin_source = resolve_friction_margin(self.cfg.control, quantiles)
            if self.cfg.control.friction_margin == "auto" and quantiles is None:
                reasons.append(f"friction margin auto: friction_{axis} carries no validation "
                               "residuals: no margin")
            try:
                d = decide(f_dry, im_a, i_dry, self.cfg.control, friction_margin_n=margin)
            except InputError as exc:
                reasons.append(f"ordinary fallback: {axis}: {exc}")
                return out
            if d.margin_raised:
                reasons.append(
                    f"{axis}: friction margin {margin:g} N ({margin_source}): level "
                    f"{d.level} instead of {d.unmargined_level}")
            if best is None or d.pri_s > best.pri_s:
                best = d
                inputs["axis"] = axis
        if best is not None:
            # the cycle record keeps what the margin did beside the decision's columns
            inputs["unmargined_level"] = best.unmargined_level
            inputs["friction_margin_n"] = best.friction_margin_n
            inputs["margin_raised"] = best.margin_raised
            out.view = {"f_dry_n": inputs.get("f_dry_z_n"), "i_dry_a": inputs.get("i_dry_z_a"),
                        "im_used_a": inputs.get("im_z_a"), "ratio": best.ratio,
                        "level": best.level}
        out.decision = best
        return out
