"""The controller's view of its fuzzy models: load the [models] slots, predict I_dry and
F_dry for the current cutting conditions, and say when a prediction cannot be trusted.

A slot names a FIS file (relative to the config file) or "faithful"/"default" for the
models shipped in guidelube/models/. Loading and evaluating are the FIS part's
(guidelube.fis); this module only adapts them: it maps conditions onto the model's inputs
by name and flags conditions beyond the trained range by more than the configured margin.
A slot that fails to load, for any reason (a refused file, an unreadable one, an
evaluator that cannot be built, even a bug), is kept as an error string, not raised: the
controller then lubricates in ordinary mode with a `model_invalid` alarm and says why,
rather than refusing to start (under Restart=always a restart loop that never
lubricates) and leaving the guideway dry.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from guidelube.config.controller import ModelsConfig
from guidelube.errors import GuidelubeError
from guidelube.limits import printable_line

log = logging.getLogger(__name__)

SHIPPED = ("faithful", "default")
MODELS_DIR = Path(__file__).resolve().parent.parent / "models"
SLOT_ROLES = {
    "friction_z": "friction",
    "current_z": "current",
    "friction_x": "friction",
    "current_x": "current",
}


def resolve_model_path(slot: str, spec: str, config_dir: Path | None = None) -> Path:
    if spec in SHIPPED:
        return MODELS_DIR / f"{SLOT_ROLES[slot]}_{spec}.json"
    p = Path(spec)
    if not p.is_absolute() and config_dir is not None:
        p = config_dir / p
    return p


@dataclass(frozen=True)
class Prediction:
    value: float
    extrapolated: bool  # an input clamped to its range, or outside the training domain
    problems: tuple[str, ...]  # why this value must not be trusted (empty when fine)
    # the conditions lie away from every condition the model was trained on (its file's
    # training_domain; False when the file has none)
    outside_domain: bool = False


class Predictor:
    """One loaded model with its evaluator."""

    def __init__(self, slot: str, source: str, model: Any) -> None:
        from guidelube.fis import Evaluator
        from guidelube.fis.gate import TrainingDomainIndex

        self.slot = slot
        self.source = source
        self.model = model
        self.evaluator = Evaluator(model)
        self.domain = TrainingDomainIndex.of(model)
        self.input_names: list[str] = [inp.name for inp in model.inputs]
        self.ranges: dict[str, tuple[float, float]] = {
            inp.name: (float(inp.range[0]), float(inp.range[1])) for inp in model.inputs
        }

    @property
    def identity(self) -> str:
        return str(self.model.identity)

    @property
    def residual_quantiles(self) -> dict[str, float] | None:
        """The model's held-out residual quantiles (its file's validation), and under
        "safe" its safe margin when the file carries one; None without validation."""
        v = self.model.validation
        if v is None:
            return None
        out = dict(v.residual_quantiles.model_dump())
        if v.safe_margin is not None:
            out["safe"] = float(v.safe_margin.margin_n)
        return out

    def predict(self, conditions: dict[str, float | None], margin: float) -> Prediction:
        problems: list[str] = []
        values: list[float] = []
        for name in self.input_names:
            v = conditions.get(name)
            if v is None or not math.isfinite(v):
                problems.append(f"{self.slot}: input {name} unknown")
                values.append(math.nan)
                continue
            lo, hi = self.ranges[name]
            slack = (hi - lo) * margin
            if v < lo - slack or v > hi + slack:
                problems.append(
                    f"{self.slot}: {name} = {v:g} far outside the trained range "
                    f"{lo:g}..{hi:g}"
                )
            values.append(float(v))
        if problems:
            return Prediction(math.nan, True, tuple(problems))
        try:
            result = self.evaluator.evaluate(values)
        except GuidelubeError as exc:
            return Prediction(math.nan, True, (f"{self.slot}: {exc}",))
        except Exception as exc:  # an untrustworthy prediction, never a stopped loop
            return Prediction(
                math.nan, True, (f"{self.slot}: evaluation failed ({type(exc).__name__})",)
            )
        value = float(result.value)
        if not math.isfinite(value) or value <= 0:
            return Prediction(value, True, (f"{self.slot}: prediction {value} not usable",))
        outside = self.domain.outside_one(values) if self.domain is not None else False
        return Prediction(value, bool(result.extrapolated) or outside, (), outside)


class ModelSet:
    """The configured slots: a Predictor each, or the reason it could not be loaded."""

    def __init__(self) -> None:
        self.predictors: dict[str, Predictor] = {}
        self.errors: dict[str, str] = {}
        self.specs: dict[str, str] = {}

    @classmethod
    def load(
        cls,
        cfg: ModelsConfig,
        config_dir: Path | None = None,
        overrides: dict[str, Path] | None = None,
        *,
        friction_levels_n: Sequence[float] | None = None,
    ) -> ModelSet:
        """overrides: slot -> file that replaces the configured one (a rolled-out model).
        friction_levels_n: the configured levels ([control]; the source's when not given)
        a friction model's predictions must span (guidelube.fis.plausible): a model that
        is not plausible is not used, as one that does not load."""
        out = cls()
        for slot in SLOT_ROLES:
            spec = getattr(cfg, slot)
            override = (overrides or {}).get(slot)
            if spec is None and override is None:
                continue
            path = override or resolve_model_path(slot, spec, config_dir)
            out.specs[slot] = str(path)
            try:
                from guidelube.fis import load_fis
                from guidelube.fis.plausible import plausibility_problem

                predictor = Predictor(slot, str(path), load_fis(path))
                problem = plausibility_problem(predictor.model, friction_levels_n,
                                               predictor.evaluator, excursion=False)
                if problem is not None:
                    out.errors[slot] = printable_line(f"{path}: not plausible: {problem}")
                    continue
                out.predictors[slot] = predictor
            except GuidelubeError as exc:
                out.errors[slot] = printable_line(str(exc))
            except ImportError as exc:  # the evaluator is not installed on this box
                out.errors[slot] = f"FIS evaluator unavailable: {exc}"
            except Exception as exc:  # any other failure is a missing model, not a crash
                log.exception("model %s (%s) failed to load", slot, path)
                out.errors[slot] = printable_line(
                    f"{path}: cannot be loaded ({type(exc).__name__}: {exc})"
                )
        return out

    def plausibility(self, conditions: dict[str, float | None], margin: float) -> list[str]:
        """Warnings for cutting conditions (a job's): where a model would not be trusted
        with them, or would extrapolate beyond its trained range (within the margin)."""
        out: list[str] = []
        for slot, p in self.predictors.items():
            pred = p.predict(conditions, margin)
            out.extend(pred.problems)
            if not pred.problems and pred.outside_domain:
                out.append(f"{slot}: outside the model's training domain: the prediction "
                           "is extrapolated")
            elif not pred.problems and pred.extrapolated:
                out.append(f"{slot}: outside the trained range: the prediction is "
                           "extrapolated")
        return out

    def axes(self) -> list[str]:
        return [a for a in ("z", "x") if f"friction_{a}" in self.specs]

    def versions(self) -> dict[str, dict[str, str]]:
        out: dict[str, dict[str, str]] = {}
        for slot, p in self.predictors.items():
            out[slot] = {"source": p.source, "identity": p.identity, "name": p.model.name}
        for slot, err in self.errors.items():
            out[slot] = {"source": self.specs.get(slot, ""), "error": err}
        return out
