"""Turning a trained network into the firmware's FIS parameter file model.

The trainer's normalised coordinates are converted back to engineering units exactly:
for z = (x - lo) / span, a bell's a and c become a * span and lo + c * span (b has no
unit), a Gaussian's sigma and c likewise, and a linear consequent p . z + q becomes
(p / span) . x + (q - sum(p * lo / span)). A model trained on ln x (`log_inputs`) is
converted the same way in ln units, and its inputs are written with `"transform": "log"`
and their range in engineering units (the evaluator clamps x, then takes ln). The file is
built through guidelube.fis's own model, so whatever the trainer writes the controller can
read.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from guidelube.fis import FisModel, GridRules, Rule

from guidelube_tools.anfis.mfs import FloatArray
from guidelube_tools.anfis.network import Anfis, grid_rules

# Units from the name suffix (DESIGN: units in names); longest suffix first.
UNIT_SUFFIXES: tuple[tuple[str, str], ...] = (
    ("_mm_rev", "mm/rev"),
    ("_rpm", "rpm"),
    ("_mm", "mm"),
    ("_ml", "ml"),
    ("_a", "A"),
    ("_n", "N"),
    ("_s", "s"),
    ("_c", "degC"),
)


def unit_of(name: str) -> str:
    lower = name.lower()
    for suffix, unit in UNIT_SUFFIXES:
        if lower.endswith(suffix):
            return unit
    return ""


def raw_mf_params(mf_type: str, params: FloatArray, lo: float, span: float) -> list[list[float]]:
    out = []
    for row in params:
        if mf_type == "gbellmf":
            a, b, c = (float(v) for v in row)
            out.append([a * span, b, lo + c * span])
        elif mf_type == "trimf":
            out.append([lo + float(v) * span for v in row])
        else:
            sigma, c = (float(v) for v in row)
            out.append([sigma * span, lo + c * span])
    return out


def raw_consequents(model: Anfis) -> list[list[float]]:
    cons = model.consequent
    if model.order == 0:
        return [[float(q)] for q in cons[:, 0]]
    p = cons[:, :-1] / model.span[None, :]
    r = cons[:, -1] - (cons[:, :-1] * (model.lo / model.span)[None, :]).sum(axis=1)
    return [[*(float(v) for v in p_row), float(r_k)] for p_row, r_k in zip(p, r, strict=True)]


def is_full_grid(model: Anfis) -> bool:
    counts = [p.shape[0] for p in model.premise]
    expected = grid_rules(counts)
    return expected.shape == model.rules.shape and bool(np.all(expected == model.rules))


def mf_labels(count: int) -> list[str]:
    if count == 2:
        return ["low", "high"]
    if count == 3:
        return ["low", "mid", "high"]
    return [f"mf{j + 1}" for j in range(count)]


def to_fis_model(
    model: Anfis,
    *,
    name: str,
    role: str,
    input_names: list[str],
    output_name: str,
    output_range: tuple[float, float] | None,
    description: str,
    provenance: dict[str, Any],
    axis: str = "z",
    validation: dict[str, Any] | None = None,
    training_domain: dict[str, Any] | None = None,
    input_ranges: list[tuple[float, float]] | None = None,
) -> FisModel:
    """The file model of a trained network. `input_ranges`: each input's range in
    engineering units as the data gave it (a log-input model's lo and span are ln units,
    and exp(ln 250) need not be 250.0 again)."""
    inputs = []
    for i, in_name in enumerate(input_names):
        lo, span = float(model.lo[i]), float(model.span[i])
        params = raw_mf_params(model.mf_type, model.premise[i], lo, span)
        labels = mf_labels(len(params))
        if input_ranges is not None:
            rng = [float(input_ranges[i][0]), float(input_ranges[i][1])]
        elif model.log_inputs:
            rng = [float(np.exp(lo)), float(np.exp(lo + span))]
        else:
            rng = [lo, lo + span]
        entry: dict[str, Any] = {
            "name": in_name,
            "unit": unit_of(in_name),
            "range": rng,
            "mfs": [{"name": lab, "type": model.mf_type, "params": prm}
                    for lab, prm in zip(labels, params, strict=True)],
        }
        if model.log_inputs:
            entry["transform"] = "log"
        inputs.append(entry)
    consequents = raw_consequents(model)
    rules: GridRules | list[Rule] | dict[str, Any] | list[dict[str, Any]]
    if is_full_grid(model):
        rules = {"grid": True, "consequents": consequents}
    else:
        rules = [{"antecedent": [int(j) + 1 for j in model.rules[k]], "consequent": c}
                 for k, c in enumerate(consequents)]
    out: dict[str, Any] = {"name": output_name, "unit": unit_of(output_name)}
    if output_range is not None and output_range[0] < output_range[1]:
        out["range"] = [float(output_range[0]), float(output_range[1])]
    data = {
        "format": "guidelube-fis",
        "format_version": 1,
        "name": name,
        "role": role,
        "axis": axis,
        "description": description,
        "inputs": inputs,
        "output": out,
        "order": model.order,
        "and_method": "prod",
        "defuzz": "wtaver",
        "rules": rules,
        "provenance": provenance,
    }
    if validation is not None:
        data["validation"] = validation
    if training_domain is not None:
        data["training_domain"] = training_domain
    from pydantic import ValidationError

    try:
        return FisModel.model_validate(data)
    except ValidationError as exc:
        # data the file format cannot hold (values near its +-1e9 limit, or so spread that
        # a regression's coefficients pass it): one line, no model, never pydantic's dump
        from guidelube.errors import DataFileError
        from guidelube.fis.io import format_validation_error

        raise DataFileError(
            format_validation_error("train: the trained model does not fit a model file", exc)
            + " (the data's values are too large or too spread for it: scale the columns)"
        ) from None
