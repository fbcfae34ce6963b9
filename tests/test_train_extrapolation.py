"""Extrapolation-aware selection: folds that hold out the extreme levels, the power-law
baselines as FIS files with log inputs, the guard that keeps a set-up that extrapolates
worse than the best baseline from being shipped, and the safe friction margin."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from guidelube.fis import Evaluator

pytest.importorskip("skfuzzy")

from guidelube_tools.anfis.baselines import continuation, fit_power, fit_power_pairs  # noqa: E402
from guidelube_tools.anfis.data import read_dataset  # noqa: E402
from guidelube_tools.anfis.export import to_fis_model  # noqa: E402
from guidelube_tools.anfis.folds import extrapolation_folds  # noqa: E402
from guidelube_tools.anfis.select import Candidate, CvScore, Estimate, fit  # noqa: E402
from guidelube_tools.anfis.trainer import (  # noqa: E402
    TrainOptions,
    extrapolation_guard,
    run_training,
    safe_margin,
)

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / "tools" / "guidelube_tools" / "sim" / "data"
INPUTS = ["speed_rpm", "doc_mm", "feed_mm_rev"]


def friction():  # type: ignore[no-untyped-def]
    return read_dataset(DATA / "table_4_6_friction.csv", INPUTS, "FKZ_N")


def test_extrapolation_folds_hold_out_each_extreme_level_and_each_pair_of_them() -> None:
    x = friction().x
    folds = extrapolation_folds(x, INPUTS)
    # 3 inputs x 2 extremes, then 3 pairs x 4 corners
    assert len(folds) == 18 and [f.depth for f in folds] == [1] * 6 + [2] * 12
    assert sum(int(f.test.sum()) for f in folds) == 124
    for f in folds:
        assert not np.any(f.train & f.test)
        held = [i for i in range(3) if np.unique(x[f.test, i]).size == 1
                and x[f.test, i][0] in (x[:, i].min(), x[:, i].max())
                and not np.any(x[f.train, i] == x[f.test, i][0])]
        assert len(held) >= f.depth  # every held-out level is an extreme one, absent in training
        # the held-out rows lie outside the fold's training range in those inputs
        for i in held:
            v = x[f.test, i][0]
            assert v < x[f.train, i].min() or v > x[f.train, i].max()


def test_an_input_with_two_levels_has_no_extremes_to_hold_out() -> None:
    x = np.array([[a, b] for a in (1.0, 2.0) for b in (1.0, 2.0, 3.0)] * 2)
    folds = extrapolation_folds(x, ["a", "b"])
    assert [f.label for f in folds] == ["extreme b=1", "extreme b=3"]


def test_power_law_baselines_are_fis_files_with_log_inputs_that_match_their_closed_form() -> None:
    ds = friction()
    at = np.array([[300.0, 0.7, 0.15], [900.0, 1.3, 0.45], [1000.0, 0.5, 0.1]])
    for fitter, name in ((fit_power, "power"), (fit_power_pairs, "power_pairs")):
        model = fitter(ds.x, ds.y)
        fis = to_fis_model(model, name="m", role="friction", input_names=INPUTS,
                           output_name="kinetic_friction_z_n", output_range=None,
                           description="", provenance={"trainer": "test"},
                           input_ranges=[(250.0, 1000.0), (0.5, 1.5), (0.1, 0.5)])
        assert [i.transform for i in fis.inputs] == ["log"] * 3
        assert [tuple(i.range) for i in fis.inputs] == [(250.0, 1000.0), (0.5, 1.5), (0.1, 0.5)]
        values, _ = Evaluator(fis).evaluate_batch(at)
        np.testing.assert_allclose(values, continuation(name, ds.x, ds.y, at), rtol=1e-9)
    # the power law is y linear in ln x: its residual is what a plain lstsq on the logs gives
    design = np.column_stack([np.ones(48), np.log(ds.x)])
    coef = np.linalg.lstsq(design, ds.y, rcond=None)[0]
    np.testing.assert_allclose(fit_power(ds.x, ds.y).predict(ds.x), design @ coef, rtol=1e-9)


def test_a_log_input_fuzzy_candidate_trains_on_ln_x_and_its_file_evaluates_as_trained() -> None:
    ds = friction()
    cand = Candidate(init="grid", mf_type="gaussmf", order=1, ridge=1e-4, mf_counts=(2, 2, 2),
                     transform="log", iterations=2)
    _, result = fit(cand, ds.x, ds.y, 2, 0)
    model = result.model
    assert model.log_inputs
    fis = to_fis_model(model, name="m", role="friction", input_names=INPUTS,
                       output_name="kinetic_friction_z_n", output_range=None, description="",
                       provenance={"trainer": "test"})
    values, _ = Evaluator(fis).evaluate_batch(ds.x)
    np.testing.assert_allclose(values, model.predict(ds.x), rtol=1e-7)
    assert float(np.sqrt(np.mean((values - ds.y) ** 2))) < 6.0


def _score(init: str, interior: float, extra: float) -> CvScore:
    def est(method: str, err: float) -> Estimate:
        actual = np.full(4, 500.0)
        return Estimate(method, 2, np.arange(4), np.ones(4, dtype=int), actual,
                        actual + np.array([err, -err, err, -err]))

    cand = Candidate(init=init, mf_type="gbellmf", order=1, ridge=0.0,
                     mf_counts=(2, 2, 2) if init == "grid" else ())
    return CvScore(cand, None, est("grouped-cv", interior),
                   extrapolation=est("extrapolation-cv", extra))


def test_a_setup_that_extrapolates_worse_than_the_best_baseline_is_not_shipped() -> None:
    fuzzy = _score("grid", 1.0, 7.0)  # best ranking error, but extrapolates worse
    power = _score("power", 4.0, 6.0)
    linear = _score("linear", 3.0, 8.0)
    scores = sorted([fuzzy, power, linear], key=lambda s: s.rmse)
    assert scores[0] is fuzzy
    kept, moved = extrapolation_guard(scores, scores, narrowed_search=False)
    assert kept[0] is not fuzzy and kept[0].extrapolation.rmse <= 6.0 and moved == 1
    assert fuzzy in kept  # kept for the report, behind the eligible ones
    # a search the user narrowed gets the set-up asked for
    assert extrapolation_guard(scores, scores, narrowed_search=True)[0][0] is fuzzy


def test_safe_margin_leaves_at_most_one_in_twenty_under_predictions_above_it() -> None:
    rng = np.random.default_rng(4)
    actual = rng.uniform(505.0, 565.0, 400)
    pred = actual + rng.normal(-2.0, 5.0, 400)  # a model that runs low
    est = Estimate("grouped+extrapolation-cv", 10, np.arange(400), np.ones(400, dtype=int),
                   actual, pred)
    m = safe_margin(est)
    under = actual - pred
    assert np.mean(under > m["margin_n"]) <= 0.05 < np.mean(under > m["margin_n"] - 0.02)
    assert m["under_margin_rate"] <= 0.05 and m["too_low_rate"] <= 0.05
    assert m["too_low_rate_unmargined"] > m["too_low_rate"]
    assert m["oil_vs_no_margin_pct"] > 0
    assert m["saving_vs_ordinary_pct"] < m["saving_vs_ordinary_unmargined_pct"]


def test_default_friction_training_writes_extrapolation_and_the_safe_margin_into_the_file() -> None:
    out = run_training(TrainOptions(data=str(DATA / "table_4_6_friction.csv"), inputs=INPUTS,
                                    target="FKZ_N"))
    v = out.fis.validation
    assert v is not None and v.extrapolation is not None and v.safe_margin is not None
    assert v.extrapolation.folds == 18 and v.extrapolation.rows == 124
    assert v.safe_margin.rows == 96 + 124
    assert v.safe_margin.under_margin_rate <= 0.05 and v.safe_margin.margin_n > 0
    assert out.cv is not None and out.cv.extrapolation is not None
    baselines = [s for s in out.scores if s.candidate.is_baseline]
    assert out.cv.extrapolation.rmse <= min(s.extrapolation.rmse for s in baselines)
    assert any(n.startswith("extrapolation-cv (18 folds") for n in out.notes)
    # the box reads it: "auto" with the default quantile takes the file's safe margin
    from guidelube.config.control import ControlConfig
    from guidelube.controller.models import Predictor
    from guidelube.core.control_law import resolve_friction_margin

    margin, why = resolve_friction_margin(ControlConfig(friction_margin="auto"),
                                          Predictor("friction_z", "test", out.fis).residual_quantiles)
    assert margin == v.safe_margin.margin_n and "safe margin" in why
