"""The controller's reports, built as values from what it hands in: the `event/lube`
payload of a cycle, the retained `state` document and the `telemetry` body. Pure: no
store, no clock, no link (the controller reads those and publishes the result).

The payloads' contract is guidelube.mqtt.payloads (LubeEvent, StatePayload,
TelemetryPayload); the envelope (machine, sequence number, event id) is the link's.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from guidelube.core.cycle import Transition
from guidelube.core.resolution import round_telemetry


def lube_event(t: Transition, record: Mapping[str, Any], *, run_mode: str,
               ended: float) -> dict[str, Any]:
    """The event/lube payload (LubeEvent): the cycle, its inputs and the reasons of its
    decision, read back from the cycle's own record."""
    d = t.decision
    mode = d.mode if d is not None else "ordinary"
    level = d.level if d is not None else None
    inputs = record.get("inputs") or {}
    cond = inputs.get("conditions") or {}
    event: dict[str, Any] = {
        "time": ended, "cycle_no": t.cycle_no, "mode": mode,
        "run_mode": record.get("run_mode", run_mode), "level": level,
        "pri_s": d.pri_s if d else None, "base_pri_s": d.base_pri_s if d else None,
        "ratio": d.ratio if d else None, "on_s": t.on_s, "oil_ml": t.oil_ml,
        "status": "completed" if t.kind == "cycle_completed" else "aborted",
        "speed_rpm": cond.get("speed_rpm"), "doc_mm": cond.get("doc_mm"),
        "feed_mm_rev": cond.get("feed_mm_rev"), "im_a": inputs.get("im_z_a"),
        "dry_current_a": inputs.get("i_dry_z_a"),
        "dry_friction_n": inputs.get("f_dry_z_n"),
        "unmargined_level": d.unmargined_level if d else None,
        "friction_margin_n": d.friction_margin_n if d and d.level is not None else None,
        "margin_raised": d.margin_raised if d and d.level is not None else None,
        "extrapolated": list(inputs.get("extrapolated") or []),
        "models": {k: v for k, v in (inputs.get("models") or {}).items() if v},
        "reasons": list(record.get("reasons") or []) + ([t.detail] if t.detail else []),
        "shadow": record.get("shadow"),
    }
    return {k: v for k, v in event.items() if v is not None or k in ("level", "pri_s")}


def baseline(run_s: float, *, ordinary_on_s: float, ordinary_off_s: float,
             pump_flow_ml_min: float) -> dict[str, float]:
    """The machine time a cycle's oil covers and what the maker's timer would have pumped
    in it (ON ordinary_on_s every ordinary_on_s + ordinary_off_s): the fleet's oil
    baseline per machine hour, not per recorded cycle."""
    return {"run_s": round(run_s, 1), "baseline_ml": round(
        run_s * ordinary_on_s / (ordinary_on_s + ordinary_off_s)
        * pump_flow_ml_min / 60.0, 1)}


def model_versions(loaded: Mapping[str, Mapping[str, Any]],
                   rollout: Mapping[str, Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    """The `models` of the state document: each slot's loaded model, and what the signed
    roll-out says of it (version, staged version, status) when there is one."""
    models: dict[str, dict[str, Any]] = {
        slot: {"model_id": v.get("identity"), "name": v.get("name"),
               "status": v.get("error", "ok")}
        for slot, v in loaded.items()}
    for slot, v in rollout.items():
        models.setdefault(slot, {}).update(
            {k: v[k] for k in ("version", "model_id", "status", "staged_version")
             if v.get(k) is not None})
    return models


def state_doc(*, software: str, mode: str, fallback: bool,
              models: dict[str, dict[str, Any]], alarms: list[str],
              today: Mapping[str, Any], total: Mapping[str, Any],
              forecast: Mapping[str, Any], reservoir_low: bool,
              shadow: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """What `state` says besides online/offline (StatePayload); `shadow` the shadow
    ledger's summary once a shadow cycle is recorded (StateStore.shadow_summary)."""
    return ({"shadow": dict(shadow)} if shadow is not None else {}) | {
        "software": software, "mode": mode,
        "effective_mode": "ordinary" if fallback else mode,
        "models": models,
        "alarms": alarms,
        "oil_today_ml": round(float(today.get("oil_ml", 0.0)), 1),
        "oil_total_ml": round(float(total.get("oil_ml", 0.0)), 1),
        "cycles_today": int(today.get("cycles", 0)),
        "reservoir_ml": forecast["reservoir_ml"],
        "reservoir_low": reservoir_low,
        "refill_days": forecast["refill_days"],
    }


def telemetry(*, now: float, signals: dict[str, float | None], mode: str, fallback: bool,
              phase: str, cutting: bool, view: Mapping[str, Any],
              units: dict[str, str]) -> dict[str, Any]:
    """The telemetry body (TelemetryPayload): `signals` holds numbers (or None when not
    good and fresh: never an old value shown as current); the controller's estimates ride
    along; rounded to each signal's resolution."""
    decision = view.get("decision") or {}
    body: dict[str, Any] = {
        "time": now, "signals": signals, "mode": mode,
        "effective_mode": "ordinary" if fallback else mode,
        "phase": phase, "pump_on": bool(view.get("pump_on")),
        "cutting": cutting, "conditions": view.get("conditions"),
        "im_a": view.get("im_a"), "f_dry_n": view.get("f_dry_n"),
        "i_dry_a": view.get("i_dry_a"), "level": decision.get("level"),
        "pri_s": decision.get("pri_s"),
    }
    return round_telemetry(body, units)
