"""Every MQTT payload as a pydantic model; schemas/mqtt/*.schema.json are generated from these
(`write_schemas`) and a test checks that the committed files agree.

Outgoing messages (state, telemetry, events, replies) allow extra keys: a consumer must
ignore what it does not know, so the box can add a field without breaking the fleet (the
topic's v1 changes only for a breaking change). Incoming commands forbid extra keys: a typo
in a command is an error, not a silently ignored option.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from guidelube.controller.commands import COMMAND_MODELS

# the controller rounds telemetry (MQTT-free, in core); re-exported for the payload's users
from guidelube.core.resolution import round_telemetry as round_telemetry

Name = Annotated[str, Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.-]+$")]
Finite = Annotated[float, Field(allow_inf_nan=False)]
NonNeg = Annotated[float, Field(ge=0, allow_inf_nan=False)]


class _Out(BaseModel):
    # strict, so that the model accepts exactly what the JSON Schema accepts ("yes" is not
    # a boolean, "3" is not a number)
    # defer_build: a payload's validator is built when that payload is first made
    model_config = ConfigDict(extra="allow", frozen=True, strict=True, defer_build=True)


class _Event(_Out):
    machine: Name
    event_id: str = Field(min_length=1, max_length=64)
    seq: int = Field(ge=1)
    epoch: int | None = Field(
        None, ge=0, description="the state database's epoch (the whole second of its first "
        "event): a new database restarts seq at 1 in a later epoch; key on event_id, or on "
        "(epoch, seq)")
    time: Finite = Field(description="epoch seconds")


class ModelVersion(_Out):
    version: int | None = None
    model_id: str | None = None
    status: str | None = None
    staged_version: int | None = None


class StatePayload(_Out):
    """Retained on `state`: online birth, offline Last Will / clean shutdown. Republished
    when the mode, the alarms, the models or the oil counters change."""

    machine: Name
    site: Name
    online: bool
    status: Literal["online", "offline"]
    time: Finite = Field(description="epoch seconds")
    reason: str | None = Field(None, description="offline: shutdown or lost (Last Will)")
    software: str | None = Field(None, description="guidelube version")
    mode: Literal["smart", "ordinary", "shadow"] | None = None
    effective_mode: str | None = Field(
        None, description="the mode the box lubricates in now (ordinary when it falls back)"
    )
    models: dict[str, ModelVersion] = Field(default_factory=dict)
    alarms: list[str] = Field(default_factory=list, description="active alarm codes")
    oil_today_ml: NonNeg | None = Field(None, description="oil pumped today (local day), ml, 0.1")
    oil_total_ml: NonNeg | None = Field(None, description="oil pumped ever, ml, 0.1")
    cycles_today: int | None = Field(None, ge=0, description="pump cycles today (local day)")
    reservoir_ml: NonNeg | None = Field(
        None, description="estimated oil left in the reservoir, ml, 1"
    )
    reservoir_low: bool | None = Field(None, description="the low-level switch reads low")
    refill_days: NonNeg | None = Field(
        None,
        description="days until the reservoir reaches its low level at the recent daily "
        "use, 0.1 (null: no use recorded yet)",
    )
    shadow: ShadowSummary | None = Field(
        None, description="shadow mode: what the timer pumped against what smart mode would "
        "have pumped (present once a shadow cycle is recorded)")


class ShadowFigures(_Out):
    """Shadow cycles (pumped on the timer with smart's decision recorded) of one period."""

    cycles: int = Field(ge=0)
    pumped_ml: NonNeg = Field(description="oil the timer pumped in them, ml, 0.1")
    smart_ml: NonNeg = Field(description="oil smart mode would have pumped, ml, 0.1")
    saving_pct: Finite | None = Field(
        None, description="100 x (1 - smart_ml / pumped_ml), % (null: nothing pumped)")


class ShadowSummary(ShadowFigures):
    """The shadow ledger in the retained state (guidelube status's `shadow`, trimmed)."""

    undecided: int = Field(0, ge=0, description="shadow cycles smart could not decide (it "
                           "would have used the timer)")
    undecided_reasons: dict[str, int] = Field(
        default_factory=dict,
        description="untrusted_input, extrapolated, no_model, other -> cycles")
    periods: dict[str, ShadowFigures] = Field(
        default_factory=dict, description="today, this_week, last_7_days, total")


class Conditions(_Out):
    """The cutting conditions the decision used."""

    speed_rpm: NonNeg | None = Field(None, description="spindle speed, rpm, 1")
    doc_mm: NonNeg | None = Field(None, description="depth of cut, mm, 0.001")
    feed_mm_rev: NonNeg | None = Field(None, description="feed, mm/rev, 0.001")
    source: str | None = Field(None, description="plc, command or default")


class TelemetryPayload(_Event):
    """Periodic signals and estimates. Every number is rounded to its resolution (the last
    figure in each description); a value that was not read good and fresh is null."""

    signals: dict[str, Finite | None] = Field(
        default_factory=dict,
        description="signal name -> value in the signal's configured unit ([io.signals] "
        "unit), rounded by unit (A, V, mA 0.001; °C 0.1; rpm 1; others 6 significant "
        "figures); null when not good and fresh",
    )
    mode: Literal["smart", "ordinary", "shadow"] | None = Field(None, description="set mode")
    effective_mode: str | None = Field(None, description="the mode it lubricates in now")
    phase: str | None = Field(None, description="pump cycle phase: idle, pumping, pausing, fault")
    pump_on: bool | None = Field(None, description="the pump relay is ON")
    cutting: bool | None = Field(None, description="the machine cuts (current or PLC)")
    conditions: Conditions | None = None
    im_a: NonNeg | None = Field(None, description="IM: Z current while cutting, A, 0.001")
    f_dry_n: Finite | None = Field(None, description="predicted dry friction, N, 0.1")
    i_dry_a: NonNeg | None = Field(None, description="predicted dry current, A, 0.001")
    level: int | None = Field(None, ge=1, description="lubrication level of the last decision")
    pri_s: NonNeg | None = Field(None, description="pump response interval of the last "
                                 "decision, s, 0.01")




class ShadowDecision(_Out):
    """What smart mode would have done in a shadow cycle (the timer pumped it)."""

    level: int | None = Field(None, ge=1, le=5, description="would-be lubrication level")
    pri_s: NonNeg | None = Field(None, description="would-be PRI (pump ON time), s, 0.01")
    oil_ml: NonNeg | None = Field(None, description="would-be oil of the cycle, ml, 0.01")
    base_pri_s: NonNeg | None = Field(None, description="base PRI of the level, s, 0.01")
    ratio: NonNeg | None = Field(None, description="R = IM / I_dry, 0.0001")
    pause_s: NonNeg | None = Field(None, description="pause after the cycle, s, 0.1")
    mode: Literal["smart"] | None = None
    unmargined_level: int | None = Field(None, ge=1, le=5)
    friction_margin_n: NonNeg | None = Field(None, description="N, 0.1")
    margin_raised: bool | None = None


class LubeEvent(_Event):
    """One pump cycle, with the inputs and the reasons of its decision. Every number is
    rounded to its resolution (the last figure in each description)."""

    mode: Literal["smart", "ordinary", "shadow"]
    level: int | None = Field(ge=1, le=5)
    # null only for a cycle aborted before its decision was taken
    pri_s: NonNeg | None = Field(description="PRI (pump ON time) decided, s, 0.01")
    oil_ml: NonNeg = Field(description="oil pumped (confirmed ON time), ml, 0.01")
    base_pri_s: NonNeg | None = Field(None, description="base PRI of the level, s, 0.01")
    ratio: NonNeg | None = Field(None, description="R = IM / I_dry, 0.0001")
    on_s: NonNeg | None = Field(None, description="confirmed ON time, s, 0.01")
    cycle_no: int | None = None
    speed_rpm: NonNeg | None = Field(None, description="spindle speed, rpm, 1")
    doc_mm: NonNeg | None = Field(None, description="depth of cut, mm, 0.001")
    feed_mm_rev: NonNeg | None = Field(None, description="feed, mm/rev, 0.001")
    im_a: NonNeg | None = Field(None, description="IM used by the decision, A, 0.001")
    dry_current_a: NonNeg | None = Field(None, description="predicted dry current, A, 0.001")
    dry_friction_n: Finite | None = Field(None, description="predicted dry friction, N, 0.1")
    unmargined_level: int | None = Field(
        None, ge=1, le=5, description="the level of dry_friction_n alone, without the margin"
    )
    friction_margin_n: NonNeg | None = Field(
        None, description="[control] friction_margin applied to dry_friction_n, N, 0.1"
    )
    margin_raised: bool | None = Field(
        None, description="true when the friction margin gave a higher level than dry_friction_n"
    )
    extrapolated: list[str] = Field(
        default_factory=list,
        description="model slots evaluated outside their training domain (or range)",
    )
    models: dict[str, Any] = Field(default_factory=dict)
    reasons: list[str] = Field(default_factory=list)
    shadow: ShadowDecision | None = Field(
        None, description="shadow mode: what smart mode would have done in this cycle "
        "(null: not in shadow mode, or smart could not decide: see reasons)")
    status: Literal["completed", "aborted"] | None = Field(
        None, description="completed, or aborted (a fault or a stop cut the pump phase)")
    run_mode: Literal["smart", "ordinary", "shadow"] | None = Field(
        None, description="the mode the box was set to (mode is how this cycle was "
        "lubricated: ordinary when it fell back)")
    run_s: NonNeg | None = Field(
        None, description="machine time since the box's previous lube event (or its "
        "start), s, 0.1: the running time this cycle's oil covers")
    baseline_ml: NonNeg | None = Field(
        None, description="what the maker's timer (ordinary mode) would have pumped in "
        "run_s, ml, 0.1: the fleet's oil baseline")


class AlarmEvent(_Event):
    code: str = Field(min_length=1, max_length=64)
    state: Literal["raised", "cleared", "acknowledged"]
    severity: Literal["info", "warning", "critical"] = "warning"
    message: str = ""


class RolloutEvent(_Event):
    action: Literal["staged", "activated", "committed", "reverted", "rolled_back", "rejected"]
    slot: str
    version: int | None = None
    model_id: str | None = None
    reason: str | None = None
    detail: str | None = None


class ReplyPayload(_Out):
    """On reply/{name} (and on the MQTT 5 response topic when the command gave one)."""

    ok: bool
    command: str
    machine: Name
    time: Finite
    request_id: str | None = None
    error: str | None = Field(None, description="why the command was refused (ok false)")
    result: dict[str, Any] = Field(default_factory=dict)


EVENT_MODELS: dict[str, type[_Event]] = {
    "lube": LubeEvent,
    "alarm": AlarmEvent,
    "rollout": RolloutEvent,
    "telemetry": TelemetryPayload,
}


# -- commands ------------------------------------------------------------------------------
# The command models (COMMAND_MODELS) are the controller's command contract, MQTT-free and
# shared with the web page: guidelube.controller.commands. Their cmd-*.schema.json files are
# generated here with every other payload's.


# -- schemas -------------------------------------------------------------------------------

SCHEMA_MODELS: dict[str, type[BaseModel]] = {
    "state": StatePayload,
    "telemetry": TelemetryPayload,
    "event-lube": LubeEvent,
    "event-alarm": AlarmEvent,
    "event-rollout": RolloutEvent,
    "reply": ReplyPayload,
    **{f"cmd-{name}": model for name, model in COMMAND_MODELS.items()},
}


def schema_for(name: str) -> dict[str, Any]:
    model = SCHEMA_MODELS[name]
    schema = model.model_json_schema()
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    schema["$id"] = f"https://guidelube.example/schemas/mqtt/{name}.schema.json"
    return schema


def schema_text(name: str) -> str:
    return json.dumps(schema_for(name), indent=2, sort_keys=True) + "\n"


def write_schemas(directory: str | Path) -> list[Path]:
    """Regenerate schemas/mqtt/*.schema.json (run when a payload model changes)."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    written = []
    for name in SCHEMA_MODELS:
        p = d / f"{name}.schema.json"
        p.write_text(schema_text(name), "utf-8")
        written.append(p)
    return written


def finite_json(value: Any) -> bool:
    """True when `value` has no NaN or infinity anywhere (JSON cannot carry them)."""
    if isinstance(value, float):
        return math.isfinite(value)
    if isinstance(value, dict):
        return all(finite_json(v) for v in value.values())
    if isinstance(value, list | tuple):
        return all(finite_json(v) for v in value)
    return True
