"""What the control loop hands to the web page: an immutable snapshot per poll.

The loop calls `SnapshotBox.publish(controller)` at the end of each tick. It builds a fresh
tree of plain values behind a read-only mapping (nothing in it is shared with the
controller, and the loop never touches a published one again) and swaps one reference; the
web server's threads only ever read the latest reference. The loop never takes a lock the
server holds and never waits for a reader: publishing costs one pass over the signals (0.1-0.2
ms on the build box; what changes only with the config or a model reload is built
once), and a reader cannot see a half-built snapshot.

A short in-memory trace (time, Z current, pump ON) for the history chart is kept here too:
the loop appends one point per `trace_every_s`, at most `trace_points` of them.
"""

from __future__ import annotations

import logging
import math
import threading
from collections import deque
from collections.abc import Mapping
from types import MappingProxyType
from typing import Any

from guidelube import __version__
from guidelube.signals import Reading

log = logging.getLogger("guidelube.hmi")


def _num(v: Any) -> float | None:
    if v is None or isinstance(v, bool):
        return None
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def thaw(value: Any) -> Any:
    """The snapshot as JSON-ready plain dicts and lists."""
    if isinstance(value, Mapping):
        return {k: thaw(v) for k, v in value.items()}
    if isinstance(value, tuple):
        return [thaw(v) for v in value]
    return value


def signal_roles(signals: Any) -> dict[str, str]:
    """signal name -> its role(s) in [controller.signals] (z_current, pump_relay, ...)."""
    roles: dict[str, list[str]] = {}
    for role, name in signals.model_dump().items():
        names = name if isinstance(name, list | tuple) else [name]
        for n in names:
            if n:
                roles.setdefault(str(n), []).append(role)
    return {n: ", ".join(r) for n, r in roles.items()}


def models_doc(models: Any) -> dict[str, Any]:
    return {slot: {"identity": v.get("identity"), "name": v.get("name"), "error": v.get("error")}
            for slot, v in models.versions().items()}


def _cnc_doc(ctl: Any) -> dict[str, Any] | None:
    """The CNC bridge's link as the controller judged it this tick ([cutting] source cnc)."""
    if ctl.cfg.cutting.source != "cnc":
        return None
    view = getattr(getattr(ctl, "observer", None), "cnc", None)
    if view is None:
        return {"problem": "not read yet"}
    return {"speed_rpm": _num(view.speed_rpm), "feed_mm_rev": _num(view.feed_mm_rev),
            "doc_mm": _num(view.doc_mm), "program": view.program, "cutting": view.cutting,
            "spindle_stopped": view.spindle_stopped, "problem": view.problem}


def build_snapshot(ctl: Any, roles: Mapping[str, str] | None = None,
                   models: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The Now data, read from the controller in its own thread (between two ticks).
    `roles` and `models`: what changes only with the config and a model reload, when the
    caller keeps them (they are built here otherwise)."""
    cfg = ctl.cfg
    now = ctl.clock.time()
    state = ctl.cycle.state
    view = ctl.view
    signals: dict[str, Any] = {}
    readings: Mapping[str, Reading] = ctl.readings
    for name, r in readings.items():
        signals[name] = {
            "value": r.value if isinstance(r.value, bool) else _num(r.value),
            "unit": r.unit,
            "quality": r.quality.value,
            "detail": r.detail,
            "timestamp": _num(r.timestamp),
            "raw": _num(r.raw),
        }
    decision = state.decision.to_dict() if state.decision is not None else None
    relay = ctl.relay.status
    fallback = ctl.trust.fallback_reason
    # the cycle's times are monotonic (docs/controller.md, Time): time left on that clock,
    # the phase's start and end shown as wall stamps
    mono = ctl.clock.monotonic()
    until = state.until

    def wall(t: float | None) -> float | None:
        return None if t is None else now - (mono - t)
    return {
        "time": now,
        "site": cfg.machine.site,
        "machine": cfg.machine.machine_id,
        "software": __version__,
        "poll_period_s": cfg.controller.poll_period_s,
        "ticks": ctl.ticks,
        "mode": ctl.mode,
        "effective_mode": "ordinary" if fallback else ctl.mode,
        "fallback_reason": fallback,
        "phase": state.phase.value,
        "phase_since": wall(state.since),
        "phase_until": wall(until),
        "time_left_s": max(0.0, until - mono) if until is not None else None,
        "cycle_no": state.cycle_no,
        "fault_reason": state.fault_reason,
        "pump_on": bool(view.get("pump_on")),
        "relay": {"on": relay.on, "confirmed": relay.confirmed, "tripped": relay.tripped},
        "max_on_s": cfg.pump.max_on_s,
        "cutting": bool(ctl.cutting.cutting),
        "conditions": dict(view.get("conditions") or {}),
        "conditions_source": cfg.cutting.source,
        "cnc": _cnc_doc(ctl),
        "job": {**ctl.job, **ctl.job_label} if ctl.job else None,
        "decision": decision,
        "f_dry_n": _num(view.get("f_dry_n")),
        "i_dry_a": _num(view.get("i_dry_a")),
        "im_a": _num(view.get("im_a")),
        "im_used_a": _num(view.get("im_used_a")),
        "ratio": _num(view.get("ratio")),
        "level": view.get("level"),
        "margin_n": decision.get("friction_margin_n") if decision else None,
        "reasons": tuple(str(x) for x in view.get("reasons") or ()),
        "shadow": view.get("shadow"),
        "alarm_codes": sorted(ctl.store.active_codes()),
        "signals": signals,
        "roles": roles if roles is not None else signal_roles(cfg.controller.signals),
        "models": models if models is not None else models_doc(ctl.models),
    }


class SnapshotBox:
    """The one hand-over point from the loop to the web server."""

    def __init__(self, trace_points: int = 720, trace_every_s: float = 5.0) -> None:
        self._latest: Mapping[str, Any] | None = None
        self._trace: deque[tuple[float, float | None, bool]] = deque(maxlen=trace_points)
        self._trace_every_s = trace_every_s
        self._last_trace = -math.inf
        self._failed = False
        self._static: tuple[Any, Any, Mapping[str, str], Mapping[str, Any]] | None = None
        self.published = threading.Event()

    def publish(self, ctl: Any) -> None:
        """Called by the loop once per tick; never raises (the page is not worth a poll)."""
        try:
            if self._static is None or self._static[0] is not ctl.cfg or \
                    self._static[1] is not ctl.models:  # a model reload: new identities
                self._static = (ctl.cfg, ctl.models,
                                MappingProxyType(signal_roles(ctl.cfg.controller.signals)),
                                MappingProxyType(models_doc(ctl.models)))
            snap = MappingProxyType(build_snapshot(ctl, self._static[2], self._static[3]))
            now = snap["time"]
            if now - self._last_trace >= self._trace_every_s or snap["pump_on"] != (
                    self._trace[-1][2] if self._trace else None):
                z = snap["signals"].get(ctl.cfg.controller.signals.z_current) or {}
                zv = z.get("value") if z.get("quality") == "good" else None
                self._trace.append((now, _num(zv), bool(snap["pump_on"])))
                self._last_trace = now
            self._latest = snap  # one reference swap: readers see the old or the new one
            self._failed = False
            self.published.set()
        except Exception:
            if not self._failed:  # once, then quietly until it works again
                log.exception("web page snapshot failed (control goes on)")
            self._failed = True

    def latest(self) -> Mapping[str, Any] | None:
        return self._latest

    def trace(self) -> list[tuple[float, float | None, bool]]:
        while True:
            try:
                return list(self._trace)
            except RuntimeError:  # appended to while copied: copy again
                continue
