"""Builders of FIS model data for the tests of guidelube.fis (shared by tests/test_fis_*.py)."""

from __future__ import annotations

import itertools
import math
from typing import Any

LATHE_INPUTS = [
    ("speed_rpm", "rpm", (250.0, 1000.0), 4),
    ("doc_mm", "mm", (0.5, 1.5), 3),
    ("feed_mm_rev", "mm/rev", (0.1, 0.5), 4),
]


def bell_mfs(lo: float, hi: float, n: int, prefix: str) -> list[dict[str, Any]]:
    """genfis1-style generalised bells spread evenly over [lo, hi]."""
    if n == 1:
        return [
            {"name": f"{prefix}1", "type": "gbellmf", "params": [(hi - lo) / 2, 2, (lo + hi) / 2]}
        ]
    step = (hi - lo) / (n - 1)
    return [
        {"name": f"{prefix}{k + 1}", "type": "gbellmf", "params": [step / 2, 2.0, lo + k * step]}
        for k in range(n)
    ]


def lathe_grid_model(order: int = 1, role: str = "friction", seed: int = 3) -> dict[str, Any]:
    """A 3-input [4 3 4] gbellmf grid model with deterministic, plausible consequents."""
    inputs = [
        {"name": n, "unit": u, "range": list(r), "mfs": bell_mfs(r[0], r[1], k, f"in{i + 1}mf")}
        for i, (n, u, r, k) in enumerate(LATHE_INPUTS)
    ]
    n_rules = math.prod(k for *_, k in LATHE_INPUTS)
    consequents = []
    for r in range(n_rules):
        base = 500.0 + 3.0 * ((r * 7 + seed) % 11)
        if order == 1:
            consequents.append([0.01 * ((r + seed) % 5), 20.0 + r % 3, 40.0 - r % 4, base])
        else:
            consequents.append([base])
    data = {
        "format": "guidelube-fis",
        "format_version": 1,
        "name": "test-friction-434",
        "role": role,
        "axis": "z",
        "inputs": inputs,
        "output": {"name": "kinetic_friction_z_n", "unit": "N"},
        "order": order,
        "and_method": "prod",
        "defuzz": "wtaver",
        "rules": {"grid": True, "consequents": consequents},
        "provenance": {"trainer": "tests", "trainer_version": "0", "options": {}, "metrics": {}},
    }
    # the "training targets' span" a trainer would write: the model's own output range over
    # its input grid (a model needs a span to be plausible, guidelube.fis.plausible)
    data["output"]["range"] = _grid_output_span(data)
    return data


def _grid_output_span(data: dict[str, Any]) -> list[float]:
    from guidelube.fis import Evaluator, FisModel

    ev = Evaluator(FisModel.model_validate(data))
    axes = [[lo + (hi - lo) * k / 6 for k in range(7)]
            for lo, hi in (i["range"] for i in data["inputs"])]
    values = [float(ev.evaluate(list(p)).value) for p in itertools.product(*axes)]
    return [round(min(values), 6), round(max(values), 6)]


def explicit_rules_from_grid(data: dict[str, Any]) -> dict[str, Any]:
    """The same model written as an explicit rule list (1-based antecedents)."""
    counts = [len(i["mfs"]) for i in data["inputs"]]
    rules = [
        {"antecedent": [k + 1 for k in combo], "consequent": c}
        for combo, c in zip(
            itertools.product(*(range(n) for n in counts)),
            data["rules"]["consequents"],
            strict=True,
        )
    ]
    out = dict(data)
    out["rules"] = rules
    return out


def reference_output(data: dict[str, Any], xs: list[float]) -> float:
    """Rule-by-rule weighted average of a grid model straight from the file's definition
    (grid order: last input varies fastest; inputs clamped); the evaluator's independent check."""
    from guidelube.fis.membership import membership_scalar

    xs = [
        min(max(x, i["range"][0]), i["range"][1]) for x, i in zip(xs, data["inputs"], strict=True)
    ]
    mus = [
        [membership_scalar(mf["type"], mf["params"], x) for mf in i["mfs"]]
        for x, i in zip(xs, data["inputs"], strict=True)
    ]
    counts = [len(i["mfs"]) for i in data["inputs"]]
    num = den = 0.0
    combos = itertools.product(*(range(n) for n in counts))
    for combo, c in zip(combos, data["rules"]["consequents"], strict=True):
        terms = [mus[i][j] for i, j in enumerate(combo)]
        w = min(terms) if data.get("and_method") == "min" else math.prod(terms)
        z = c[-1] + sum(p * x for p, x in zip(c[:-1], xs, strict=False))
        num += w * z
        den += w
    return num / den
