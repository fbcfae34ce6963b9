"""Signed model roll-out on the box: verify, stage, activate between cycles, trial, commit
or revert, and operator rollback.

The control loop owns the timing: `offer()` (from the `fis-update` command) verifies and
stages; `apply_staged()` is called by the loop between pump cycles and makes a staged model
active on trial; `record_cycle(healthy)` after each cycle counts healthy cycles and commits
after `trial_cycles`, or reverts at the first unhealthy one; `rollback(slot)` serves the
`fis-rollback` command. Every outcome is an `Outcome` the loop turns into an event (outbox
kind "rollout") and a reply.

Durability: model files live content-addressed in `store/<sha256>.json`, each written with
write + fsync + rename; the single state file `rollout.json` (also written atomically) names
which file is active, previous, on trial or staged. Replacing that one file is the commit
point, so a power cut (kill -9) at any moment leaves exactly the old or the new state.

Slots are the [models] config keys: friction_z, current_z, friction_x, current_x. A slot
without a rolled-out model uses the model named in the config (active_file() is None).
"""

from __future__ import annotations

import itertools
import json
import math
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

from guidelube import safejson
from guidelube.atomic import atomic_write_bytes
from guidelube.errors import GuidelubeError
from guidelube.limits import sanity_points_per_input
from guidelube.signing import EnvelopeRejected, Manifest, TrustStore, verify_envelope

STATE_FILE = "rollout.json"
SLOTS = ("friction_z", "current_z", "friction_x", "current_x")

# What a model's output may plausibly be over its input range, by role. Far wider than any
# real lathe (the source's F_dry is 480-600 N, I_dry 2-3.5 A), narrow enough to catch a
# model whose output has the wrong unit or blew up between grid points.
PLAUSIBLE_OUTPUT = {"friction": (0.0, 50_000.0), "current": (0.0, 500.0)}
SANITY_GRID_POINTS = 7  # per input: 7**3 = 343 evaluations for a three-input model
# (at most: guidelube.limits.sanity_points_per_input takes fewer for a wide model, so the
# check's cost is bounded by MODEL_CHECK_CELLS whatever the model)
SANITY_CHUNK_POINTS = 4096
# the roll-out state file is ours, but read with the same care as anything on disk
MAX_STATE_BYTES = 1024 * 1024

Action = Literal["staged", "activated", "committed", "reverted", "rolled_back", "rejected"]
ModelCheck = Callable[[bytes, Manifest], None]


@dataclass(frozen=True)
class Outcome:
    action: Action
    slot: str
    version: int | None
    model_id: str | None
    reason: str | None = None
    detail: str | None = None

    def to_event(self) -> dict[str, Any]:
        """The body of a rollout event (the outbox adds machine, seq, event_id)."""
        return {k: v for k, v in asdict(self).items() if v is not None}


def rejected_outcome(exc: EnvelopeRejected) -> Outcome:
    """The event of a refused update. Slot, version and model id come from the manifest
    only once its signature was verified; before that nothing of the envelope is recorded
    but the reason code and its bounded, printable detail (an unsigned update must not
    write what it likes into durable storage and the outbox)."""
    m = exc.manifest
    if m is None:
        return Outcome("rejected", "unknown", None, None, exc.reason, exc.detail)
    return Outcome("rejected", m.slot, m.version, m.model_id, exc.reason, exc.detail)


def check_fis_model(model_bytes: bytes, manifest: Manifest, *,
                    friction_levels_n: Sequence[float] | None = None) -> None:
    """Schema and sanity of a FIS file, through the FIS part (guidelube.fis).

    Schema: the file parses as our FIS format. Sanity: over a grid spanning each input's
    range, every output is finite and within PLAUSIBLE_OUTPUT for the manifest's role, and
    within half its training targets' span of that span (`fis check` applies the same),
    and plausible (guidelube.fis.plausible: a target span that has a width, from
    `output.range` or the training domain; a friction model whose predictions reach at
    least two of `friction_levels_n`, the source's levels when not given).
    Any failure, of any kind, is an EnvelopeRejected: a hostile model is refused, it never
    stops the caller. The grid is generated and evaluated in chunks: bounded memory.
    """
    try:
        from guidelube import fis
    except ImportError as exc:  # pragma: no cover - the FIS part ships with the firmware
        raise EnvelopeRejected("schema", f"cannot check the model: {exc}") from None
    try:
        model = fis.parse_fis_bytes(model_bytes, f"model {manifest.model_id} v{manifest.version}")
    except GuidelubeError as exc:
        raise EnvelopeRejected("schema", str(exc)) from None
    except Exception as exc:  # parse_fis_bytes refuses with FisFileError; never let a
        # parser's surprise through as anything but a refusal
        raise EnvelopeRejected("schema", f"not a usable FIS file ({type(exc).__name__})") from None
    if model.role != manifest.role or model.axis != manifest.axis:
        raise EnvelopeRejected(
            "schema",
            f"the file is a {model.role} model for axis {model.axis}; the manifest says "
            f"{manifest.role} for axis {manifest.axis}",
        )
    low, high = PLAUSIBLE_OUTPUT[manifest.role]
    try:
        evaluator = fis.Evaluator(model)
        ranges = _input_ranges(model)
        per_input = min(
            SANITY_GRID_POINTS, sanity_points_per_input(len(ranges), evaluator.n_rules)
        )
        for chunk in _grid_chunks(ranges, per_input, SANITY_CHUNK_POINTS):
            outputs = _evaluate_batch(evaluator, chunk)
            for point, y in zip(chunk, outputs, strict=True):
                if not math.isfinite(y):
                    raise EnvelopeRejected("sanity", f"output {y} is not finite at inputs {point}")
                if not low <= y <= high:
                    raise EnvelopeRejected(
                        "sanity",
                        f"output {y:.6g} at inputs {point} is outside the plausible "
                        f"{manifest.role} range {low:g}..{high:g}",
                    )
    except EnvelopeRejected:
        raise
    except GuidelubeError as exc:
        raise EnvelopeRejected("sanity", f"evaluation failed: {exc}") from None
    except Exception as exc:  # the limits make this unreachable; a refusal all the same
        raise EnvelopeRejected("sanity", f"evaluation failed ({type(exc).__name__})") from None
    try:
        _check_span(fis, model)
    except EnvelopeRejected:
        raise
    except Exception as exc:
        raise EnvelopeRejected("sanity", f"span scan failed ({type(exc).__name__})") from None
    from guidelube.fis.plausible import plausibility_problem

    problem = plausibility_problem(model, friction_levels_n, excursion=False)
    if problem is not None:
        raise EnvelopeRejected(
            "sanity", f"model {manifest.model_id} v{manifest.version} is not plausible: "
            f"{problem}")


def _check_span(fis: Any, model: Any) -> None:
    """The validation gate's span check (guidelube.fis.gate), bounded like `fis check`'s: a
    model whose output leaves its training targets' span by more than half is refused."""
    from guidelube.fis.gate import check_output_span

    try:
        span = check_output_span(model)
    except GuidelubeError as exc:
        raise EnvelopeRejected("sanity", f"span scan failed: {exc}") from None
    if span is not None and not span.ok:
        raise EnvelopeRejected("sanity", str(span.problem()))


def _input_ranges(model: Any) -> list[tuple[float, float]]:
    ranges: list[tuple[float, float]] = []
    for inp in model.inputs:
        lo, hi = inp.range
        ranges.append((float(lo), float(hi)))
    return ranges


def _grid(ranges: list[tuple[float, float]], n: int) -> Iterator[tuple[float, ...]]:
    """The n**inputs grid points, last input fastest, one at a time (never a list)."""
    axes = [[lo + (hi - lo) * i / (n - 1) for i in range(n)] for lo, hi in ranges]
    return itertools.product(*axes)


def _grid_chunks(
    ranges: list[tuple[float, float]], n: int, size: int
) -> Iterator[list[tuple[float, ...]]]:
    points = _grid(ranges, n)
    while chunk := list(itertools.islice(points, size)):
        yield chunk


def _evaluate_batch(evaluator: Any, grid: list[tuple[float, ...]]) -> list[float]:
    import numpy as np

    values, _extrapolated = evaluator.evaluate_batch(np.asarray(grid, dtype=float))
    return [float(v) for v in np.asarray(values, dtype=float).ravel()]


def _entry(manifest: Manifest) -> dict[str, Any]:
    return {"version": manifest.version, "model_id": manifest.model_id, "sha256": manifest.sha256}


class Rollout:
    """The box's model roll-out state. Single-threaded: called from the control loop."""

    def __init__(
        self,
        models_dir: str | Path,
        trust: TrustStore,
        *,
        machine_type: str,
        trial_cycles: int = 3,
        model_check: ModelCheck = check_fis_model,
        time: Callable[[], float],
    ) -> None:
        if trial_cycles < 1:
            raise GuidelubeError(f"rollout trial_cycles = {trial_cycles}: must be >= 1")
        self.dir = Path(models_dir)
        (self.dir / "store").mkdir(parents=True, exist_ok=True)
        self.trust = trust
        self.machine_type = machine_type
        self.trial_cycles = trial_cycles
        self.model_check = model_check
        self._time = time
        self._state = self._load()

    # -- state ---------------------------------------------------------------------------
    def _load(self) -> dict[str, Any]:
        path = self.dir / STATE_FILE
        if not path.exists():
            return {"slots": {}, "staged": {}}
        try:
            state = safejson.loads(path.read_bytes(), str(path), max_bytes=MAX_STATE_BYTES)
        except OSError as exc:
            raise GuidelubeError(f"{path}: roll-out state unreadable: {exc.strerror}") from None
        except safejson.JsonRefused as exc:
            raise GuidelubeError(f"roll-out state unreadable: {exc}") from None
        if not isinstance(state, dict) or "slots" not in state or "staged" not in state:
            raise GuidelubeError(f"{path}: roll-out state has the wrong shape")
        return state

    def _save(self) -> None:
        data = json.dumps(self._state, sort_keys=True, indent=1).encode("utf-8")
        atomic_write_bytes(self.dir / STATE_FILE, data)

    def _slot(self, slot: str) -> dict[str, Any]:
        slots: dict[str, Any] = self._state["slots"]
        return slots.setdefault(
            slot, {"active": None, "previous": None, "trial": None, "high_water": 0}
        )

    def _file(self, sha256: str) -> Path:
        return self.dir / "store" / f"{sha256}.json"

    # -- queries -------------------------------------------------------------------------
    def current_version(self, slot: str) -> int:
        """The highest version ever accepted for the slot (rollback protection)."""
        s = self._state["slots"].get(slot)
        return int(s["high_water"]) if s else 0

    def active_file(self, slot: str) -> Path | None:
        """The model file in use for the slot, or None: use the config's model."""
        s = self._state["slots"].get(slot)
        if not s or not s["active"]:
            return None
        return self._file(s["active"]["sha256"])

    def versions(self) -> dict[str, dict[str, Any]]:
        """For the retained state message: per slot version, model id, trial or active."""
        out: dict[str, dict[str, Any]] = {}
        for slot, s in sorted(self._state["slots"].items()):
            if s["active"]:
                out[slot] = {
                    "version": s["active"]["version"],
                    "model_id": s["active"]["model_id"],
                    "status": "trial" if s["trial"] else "active",
                }
        for slot, st in sorted(self._state["staged"].items()):
            out.setdefault(slot, {})["staged_version"] = st["version"]
        return out

    def on_trial(self) -> list[str]:
        return sorted(k for k, s in self._state["slots"].items() if s["trial"])

    def has_staged(self) -> bool:
        return bool(self._state["staged"])

    # -- transitions ---------------------------------------------------------------------
    def verify(self, envelope: Any) -> tuple[Manifest, bytes]:
        """Every check of an update, without changing anything. Raises EnvelopeRejected."""
        manifest_slot = None
        raw = envelope.get("manifest") if isinstance(envelope, dict) else None
        if isinstance(raw, dict):
            manifest_slot = f"{raw.get('role')}_{raw.get('axis')}"
        staged = self._state["staged"].get(manifest_slot) if manifest_slot else None
        current = self.current_version(manifest_slot) if manifest_slot else 0
        if staged:
            current = max(current, int(staged["version"]))
        verified = verify_envelope(
            envelope,
            self.trust,
            machine_type=self.machine_type,
            now=self._time(),
            current_version=current,
        )
        try:
            self.model_check(verified.model_bytes, verified.manifest)
        except EnvelopeRejected as exc:
            raise EnvelopeRejected(exc.reason, exc.detail, verified.manifest) from None
        except Exception as exc:  # a check that fails in any other way refuses the update
            raise EnvelopeRejected(
                "schema", f"model check failed ({type(exc).__name__})", verified.manifest
            ) from None
        return verified.manifest, verified.model_bytes

    def offer(self, envelope: Any) -> Outcome:
        """Verify and stage an update; it becomes active at the next apply_staged()."""
        manifest, model_bytes = self.verify(envelope)
        atomic_write_bytes(self._file(manifest.sha256), model_bytes)
        self._state["staged"][manifest.slot] = _entry(manifest)
        self._save()
        return Outcome("staged", manifest.slot, manifest.version, manifest.model_id)

    def apply_staged(self) -> list[Outcome]:
        """Between pump cycles: staged models become active, on trial."""
        outcomes: list[Outcome] = []
        staged: dict[str, Any] = self._state["staged"]
        if not staged:
            return outcomes
        for slot, entry in sorted(staged.items()):
            s = self._slot(slot)
            if not s["trial"]:
                # the committed model is what a revert returns to; during a trial the
                # previous committed one stays the fallback
                s["previous"] = s["active"]
            s["active"] = entry
            s["trial"] = {"healthy": 0, "required": self.trial_cycles}
            s["high_water"] = max(int(s["high_water"]), int(entry["version"]))
            outcomes.append(Outcome("activated", slot, entry["version"], entry["model_id"]))
        self._state["staged"] = {}
        self._save()
        return outcomes

    def record_cycle(self, healthy: bool, detail: str | None = None) -> list[Outcome]:
        """After a pump cycle: count it for every slot on trial; commit or revert."""
        outcomes: list[Outcome] = []
        trial_slots = self.on_trial()
        for slot in trial_slots:
            s = self._slot(slot)
            entry = s["active"]
            if healthy:
                s["trial"]["healthy"] += 1
                if s["trial"]["healthy"] >= s["trial"]["required"]:
                    s["trial"] = None
                    outcomes.append(Outcome("committed", slot, entry["version"], entry["model_id"]))
            else:
                s["active"] = s["previous"]
                s["previous"] = None
                s["trial"] = None
                outcomes.append(
                    Outcome(
                        "reverted",
                        slot,
                        entry["version"],
                        entry["model_id"],
                        reason="unhealthy_trial",
                        detail=detail or "an unhealthy cycle during the trial",
                    )
                )
        if trial_slots:
            self._save()  # the healthy count too: a restart must not restart the trial
        return outcomes

    def rollback(self, slot: str) -> Outcome:
        """Operator's rollback to the previous model of a slot (the config's if none)."""
        if slot not in SLOTS:
            raise GuidelubeError(f"fis-rollback slot {slot!r}: must be one of {', '.join(SLOTS)}")
        s = self._state["slots"].get(slot)
        if not s or not s["active"]:
            raise GuidelubeError(f"fis-rollback {slot}: no rolled-out model to roll back")
        gone = s["active"]
        s["active"] = s["previous"]
        s["previous"] = None
        s["trial"] = None
        self._save()
        back = s["active"]["version"] if s["active"] else None
        return Outcome(
            "rolled_back",
            slot,
            gone["version"],
            gone["model_id"],
            detail=f"now on version {back}" if back is not None else "now on the config's model",
        )


def from_config(
    mqtt_cfg: Any, *, machine_type: str, config_dir: Path, time: Callable[[], float]
) -> Rollout | None:
    """The box's Rollout from its [mqtt] section; None when no trust store is configured
    (then fis-update is refused: an unsigned path to the models does not exist)."""
    if mqtt_cfg is None or not getattr(mqtt_cfg, "trust_store_dir", None):
        return None
    trust_dir = Path(mqtt_cfg.trust_store_dir)
    if not trust_dir.is_absolute():
        trust_dir = config_dir / trust_dir
    models_dir = Path(mqtt_cfg.rollout_dir)
    if not models_dir.is_absolute():
        models_dir = config_dir / models_dir
    return Rollout(
        models_dir,
        TrustStore.from_dir(trust_dir),
        machine_type=machine_type,
        trial_cycles=mqtt_cfg.trial_cycles,
        time=time,
    )
