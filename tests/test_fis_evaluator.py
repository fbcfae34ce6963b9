"""The edge evaluator: membership values equal scikit-fuzzy's (the oracle, tests only), the
single-sample and batch paths agree with each other and with a rule-by-rule reference,
out-of-range inputs are clamped and flagged, no-rule-fires is an error, and importing
guidelube.fis pulls in no workstation library."""

from __future__ import annotations

import copy
import math
import subprocess
import sys

import numpy as np
import pytest
import skfuzzy
from fis_helpers import explicit_rules_from_grid, lathe_grid_model, reference_output
from guidelube.fis import Evaluator, FisEvaluationError, FisModel
from guidelube.fis.membership import membership, membership_scalar
from hypothesis import given, settings
from hypothesis import strategies as st

X = np.concatenate(
    [np.linspace(-12.0, 12.0, 2001), [-3.0, -1.0, 0.0, 0.5, 1.0, 2.0, 2.5, 3.0, 4.0, 6.0]]
)

# (type, MATLAB-order params, scikit-fuzzy call with those params)
ORACLE_CASES = [
    ("gbellmf", [2.0, 3.0, 1.0], lambda x, p: skfuzzy.gbellmf(x, p[0], p[1], p[2])),
    ("gbellmf", [-1.5, 0.7, -2.0], lambda x, p: skfuzzy.gbellmf(x, p[0], p[1], p[2])),
    ("gbellmf", [125.0, 2.0, 250.0], lambda x, p: skfuzzy.gbellmf(x * 100, p[0], p[1], p[2])),
    ("gaussmf", [1.3, 0.5], lambda x, p: skfuzzy.gaussmf(x, p[1], p[0])),
    ("gauss2mf", [0.8, -1.0, 2.0, 3.0], lambda x, p: skfuzzy.gauss2mf(x, p[1], p[0], p[3], p[2])),
    ("gauss2mf", [0.8, 2.0, 2.0, 2.0], lambda x, p: skfuzzy.gauss2mf(x, p[1], p[0], p[3], p[2])),
    ("trimf", [-1.0, 2.0, 3.0], lambda x, p: skfuzzy.trimf(x, p)),
    ("trimf", [-1.0, -1.0, 3.0], lambda x, p: skfuzzy.trimf(x, p)),
    ("trimf", [-1.0, 3.0, 3.0], lambda x, p: skfuzzy.trimf(x, p)),
    ("trapmf", [-3.0, 0.0, 2.5, 6.0], lambda x, p: skfuzzy.trapmf(x, p)),
    ("trapmf", [-3.0, -3.0, 1.0, 1.0], lambda x, p: skfuzzy.trapmf(x, p)),
    ("trapmf", [0.0, 2.0, 2.0, 4.0], lambda x, p: skfuzzy.trapmf(x, p)),
    ("sigmf", [2.0, 1.0], lambda x, p: skfuzzy.sigmf(x, p[1], p[0])),
    ("sigmf", [-0.5, -4.0], lambda x, p: skfuzzy.sigmf(x, p[1], p[0])),
    ("sigmf", [300.0, 0.0], lambda x, p: skfuzzy.sigmf(x, p[1], p[0])),
]


@pytest.mark.parametrize(
    "mf_type,params,oracle", ORACLE_CASES, ids=[f"{c[0]}{c[1]}" for c in ORACLE_CASES]
)
def test_membership_equals_scikit_fuzzy_to_1e12_in_both_paths(mf_type, params, oracle) -> None:
    x = X * 100 if params == [125.0, 2.0, 250.0] else X
    with np.errstate(over="ignore", divide="ignore"):
        want = np.asarray(oracle(X, params), dtype=float)
    got_array = membership(mf_type, params, x)
    got_scalar = np.array([membership_scalar(mf_type, params, float(v)) for v in x])
    np.testing.assert_allclose(got_array, want, rtol=0, atol=1e-12)
    np.testing.assert_allclose(got_scalar, want, rtol=0, atol=1e-12)


MODELS = {
    "grid-order1-prod": lathe_grid_model(order=1),
    "grid-order0-prod": lathe_grid_model(order=0),
    "grid-order1-min": {**lathe_grid_model(order=1), "and_method": "min"},
}

samples = st.tuples(st.floats(100.0, 1200.0), st.floats(0.2, 2.0), st.floats(0.0, 0.7)).map(list)


@pytest.mark.parametrize("name", list(MODELS))
@settings(max_examples=60, deadline=None)
@given(xs=samples)
def test_single_and_batch_paths_equal_the_rule_by_rule_reference(
    name: str, xs: list[float]
) -> None:
    data = MODELS[name]
    ev = Evaluator(FisModel.model_validate(data))
    want = reference_output(data, xs)
    single = ev.evaluate(xs).value
    batch = ev.evaluate_batch(np.array([xs]))[0][0]
    numpy_one = ev.evaluate_numpy(xs).value
    assert single == pytest.approx(want, rel=1e-12)
    assert batch == pytest.approx(want, rel=1e-12)
    assert numpy_one == pytest.approx(want, rel=1e-12)


def test_explicit_rule_list_evaluates_as_the_same_grid() -> None:
    grid = Evaluator(FisModel.model_validate(lathe_grid_model()))
    explicit = Evaluator(FisModel.model_validate(explicit_rules_from_grid(lathe_grid_model())))
    X = np.random.default_rng(7).uniform([250, 0.5, 0.1], [1000, 1.5, 0.5], size=(300, 3))
    np.testing.assert_allclose(explicit.evaluate_batch(X)[0], grid.evaluate_batch(X)[0], rtol=1e-12)
    for row in X[:50]:
        assert explicit.evaluate(row.tolist()).value == pytest.approx(
            grid.evaluate(row.tolist()).value, rel=1e-12
        )


def test_batch_of_ten_thousand_matches_single_evaluation_row_by_row() -> None:
    ev = Evaluator(FisModel.model_validate(lathe_grid_model()))
    X = np.random.default_rng(3).uniform([200, 0.3, 0.05], [1100, 1.7, 0.6], size=(10_000, 3))
    values, extrapolated = ev.evaluate_batch(X)  # crosses the 4096-row chunk boundary
    picks = [0, 1, 4095, 4096, 4097, 8191, 8192, 9999]
    for k in picks:
        r = ev.evaluate(X[k].tolist())
        assert values[k] == pytest.approx(r.value, rel=1e-12)
        assert extrapolated[k] == r.extrapolated
    inside = ((X >= [250, 0.5, 0.1]) & (X <= [1000, 1.5, 0.5])).all(axis=1)
    assert (extrapolated == ~inside).all()


def test_out_of_range_input_is_clamped_and_flagged() -> None:
    ev = Evaluator(FisModel.model_validate(lathe_grid_model()))
    inside = ev.evaluate({"speed_rpm": 1000.0, "doc_mm": 1.0, "feed_mm_rev": 0.5})
    outside = ev.evaluate({"speed_rpm": 1400.0, "doc_mm": 1.0, "feed_mm_rev": 0.9})
    assert not inside.extrapolated and inside.clamped == {}
    assert outside.extrapolated
    assert outside.clamped == {"speed_rpm": 1400.0, "feed_mm_rev": 0.9}
    assert outside.value == inside.value  # evaluated at the nearest trained point


def test_inputs_by_name_and_by_position_agree_and_bad_inputs_are_refused() -> None:
    ev = Evaluator(FisModel.model_validate(lathe_grid_model()))
    by_name = ev.evaluate({"feed_mm_rev": 0.3, "speed_rpm": 500.0, "doc_mm": 1.2})
    assert by_name.value == ev.evaluate([500.0, 1.2, 0.3]).value
    with pytest.raises(FisEvaluationError, match=r"missing input\(s\) doc_mm"):
        ev.evaluate({"speed_rpm": 500.0, "feed_mm_rev": 0.3})
    with pytest.raises(FisEvaluationError, match=r"unknown input\(s\) current_a"):
        ev.evaluate({"speed_rpm": 500.0, "doc_mm": 1.0, "feed_mm_rev": 0.3, "current_a": 2.0})
    with pytest.raises(FisEvaluationError, match=r"expected 3 inputs .*got 2"):
        ev.evaluate([500.0, 1.0])
    with pytest.raises(FisEvaluationError, match=r"input doc_mm = nan: must be finite"):
        ev.evaluate([500.0, float("nan"), 0.3])
    with pytest.raises(FisEvaluationError, match=r"row 2: input feed_mm_rev = inf: must be finite"):
        ev.evaluate_batch(np.array([[500, 1, 0.3], [500, 1, 0.3], [500, 1, np.inf]]))


def _sparse_triangle_model() -> dict:
    """Two triangles with a gap between them on [0, 10]: no rule fires inside the gap."""
    data = lathe_grid_model(order=0)
    data["inputs"] = [
        {
            "name": "speed_rpm",
            "unit": "rpm",
            "range": [0.0, 10.0],
            "mfs": [
                {"name": "low", "type": "trimf", "params": [0.0, 2.0, 4.0]},
                {"name": "high", "type": "trimf", "params": [6.0, 8.0, 10.0]},
            ],
        }
    ]
    data["rules"] = {"grid": True, "consequents": [[1.0], [3.0]]}
    return data


def test_no_rule_firing_is_an_evaluation_error_not_nan() -> None:
    ev = Evaluator(FisModel.model_validate(_sparse_triangle_model()))
    assert ev.evaluate([2.0]).value == 1.0
    with pytest.raises(
        FisEvaluationError,
        match=r"no rule fires at speed_rpm=5 \(every rule's firing strength is 0",
    ):
        ev.evaluate([5.0])
    with pytest.raises(FisEvaluationError, match=r"^row 1: model .*no rule fires at speed_rpm=5"):
        ev.evaluate_batch(np.array([[2.0], [5.0]]))


def test_negated_antecedent_weight_and_or_connection_follow_matlab_semantics() -> None:
    data = _sparse_triangle_model()
    data["rules"] = [
        {"antecedent": [-1], "consequent": [10.0], "weight": 0.5},  # NOT low, half weight
        {"antecedent": [2], "consequent": [20.0], "connection": "or"},
    ]
    ev = Evaluator(FisModel.model_validate(data))
    x = 7.0
    w1 = 0.5 * (1.0 - 0.0)  # low(7) = 0
    w2 = 0.5  # high(7) = (7-6)/2
    want = (w1 * 10.0 + w2 * 20.0) / (w1 + w2)
    assert ev.evaluate([x]).value == pytest.approx(want, rel=1e-15)
    assert ev.evaluate_batch(np.array([[x]]))[0][0] == pytest.approx(want, rel=1e-15)


def test_two_input_or_rules_with_max_and_probor() -> None:
    base = lathe_grid_model(order=0)
    base["inputs"] = base["inputs"][:2]
    for or_method in ("max", "probor"):
        data = copy.deepcopy(base)
        data["or_method"] = or_method
        data["rules"] = [
            {"antecedent": [1, 0], "consequent": [1.0]},
            {"antecedent": [2, 3], "consequent": [5.0], "connection": "or"},
            {"antecedent": [4, -1], "consequent": [9.0]},
        ]
        ev = Evaluator(FisModel.model_validate(data))
        X = np.random.default_rng(11).uniform([250, 0.5], [1000, 1.5], size=(200, 2))
        batch = ev.evaluate_batch(X)[0]
        for row, b in zip(X, batch, strict=True):
            mu = [
                [membership_scalar(m["type"], m["params"], v) for m in i["mfs"]]
                for v, i in zip(row, data["inputs"], strict=True)
            ]
            a, c = mu[0][1], mu[1][2]
            w = [
                mu[0][0],
                max(a, c) if or_method == "max" else a + c - a * c,
                mu[0][3] * (1 - mu[1][0]),
            ]
            want = (w[0] * 1 + w[1] * 5 + w[2] * 9) / sum(w)
            assert b == pytest.approx(want, rel=1e-12)
            assert ev.evaluate(row.tolist()).value == pytest.approx(want, rel=1e-12)


def test_importing_guidelube_fis_imports_no_workstation_library() -> None:
    code = (
        "import sys, guidelube.fis, guidelube.fis.matlab, guidelube.commands.fis\n"
        "bad = [m for m in ('scipy', 'skfuzzy', 'matplotlib', 'rich') if m in sys.modules]\n"
        "print(','.join(bad))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""


def test_steep_bell_that_overflows_math_pow_gives_the_same_value_in_both_paths() -> None:
    # |x - c| / a = 9 with 2b = 800 overflows a Python float power (OverflowError) where
    # numpy gives inf and membership 0: the single-sample path must agree, not crash.
    data = lathe_grid_model(order=0)
    data["inputs"] = [
        {
            "name": "speed_rpm",
            "range": [0.0, 10.0],
            "mfs": [
                {"name": "spike", "type": "gbellmf", "params": [1.0, 400.0, 1.0]},
                {"name": "wide", "type": "gbellmf", "params": [20.0, 1.0, 5.0]},
            ],
        }
    ]
    data["rules"] = {"grid": True, "consequents": [[100.0], [3.0]]}
    ev = Evaluator(FisModel.model_validate(data))
    for x in [0.0, 1.0, 1.5, 10.0]:
        single = ev.evaluate([x]).value
        batch = ev.evaluate_batch(np.array([[x]]))[0][0]
        assert single == pytest.approx(batch, rel=1e-15)
    assert ev.evaluate([10.0]).value == pytest.approx(3.0, rel=1e-15)  # the spike adds nothing
    assert ev.evaluate([1.0]).value > 50.0


def test_non_finite_input_in_a_later_chunk_names_its_row_in_the_whole_batch() -> None:
    ev = Evaluator(FisModel.model_validate(lathe_grid_model()))
    X = np.tile([600.0, 1.0, 0.3], (5000, 1))
    X[4500, 1] = np.nan  # past the first 4096-row chunk
    with pytest.raises(FisEvaluationError, match=r"^row 4500: input doc_mm = nan: must be finite$"):
        ev.evaluate_batch(X)


@pytest.mark.parametrize(
    "name", ["friction_default", "current_default", "friction_faithful", "current_faithful"]
)
def test_every_shipped_model_gives_the_same_value_on_the_fast_single_path_and_the_batch(
        name: str) -> None:
    from importlib import resources

    from guidelube.fis import load_fis

    model = load_fis(str(resources.files("guidelube") / "models" / f"{name}.json"))
    ev = Evaluator(model)
    lo = np.array([i.range[0] for i in model.inputs])
    hi = np.array([i.range[1] for i in model.inputs])
    width = hi - lo
    # inside the ranges and up to a fifth beyond them (clamped)
    X = np.random.default_rng(3).uniform(lo - width / 5, hi + width / 5, size=(300, len(lo)))
    values, extrapolated = ev.evaluate_batch(X)
    for row, v, e in zip(X.tolist(), values, extrapolated, strict=True):
        r = ev.evaluate(row)
        assert math.isclose(r.value, v, rel_tol=1e-12), (name, row)
        assert r.extrapolated == bool(e) and r.firing_total > 0.0


def test_building_an_evaluator_and_evaluating_imports_no_numpy() -> None:
    code = (
        "import sys; from importlib import resources; from guidelube.fis import Evaluator, load_fis\n"
        "for n in ('friction_default', 'current_default', 'friction_faithful'):\n"
        "    m = load_fis(str(resources.files('guidelube') / 'models' / (n + '.json')))\n"
        "    Evaluator(m).evaluate([500.0, 1.0, 0.3])\n"
        "print('numpy' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


# --- issue 29: evaluate's fast path gives what evaluate gave before it -----------------------

from fis_evaluator_before import EvaluatorBefore  # noqa: E402
from hypothesis import HealthCheck  # noqa: E402
from test_fis_matlab import _mf, random_models  # noqa: E402


@st.composite
def _models_some_inputs_on_logs(draw: st.DrawFn) -> dict:
    """random_models(), some inputs replaced by "log" inputs (range above 0, MFs drawn on
    the ln of the range), and one in three made a one-rule grid of bells (the shape the
    default set-up ships, which has a path of its own)."""
    data = draw(random_models())
    one_rule = draw(st.integers(0, 2)) == 0
    for i, inp in enumerate(data["inputs"]):
        lo, hi = inp["range"]
        if draw(st.booleans()):
            lo = draw(st.floats(-3.0, 3.0))
            hi = lo + draw(st.floats(0.1, 4.0))
            inp["range"] = [math.exp(lo), math.exp(hi)]
            inp["transform"] = "log"
            inp["mfs"] = [draw(_mf(lo, hi, f"in{i + 1}mf{j + 1}")) for j in range(len(inp["mfs"]))]
        if one_rule:
            span = hi - lo
            inp["mfs"] = [{"name": "mf1", "type": "gbellmf", "params": [
                span * draw(st.floats(0.05, 1.0)), draw(st.floats(0.5, 4.0)),
                lo + span * draw(st.floats(0.0, 1.0))]}]
    if one_rule:
        width = len(data["inputs"]) + 1 if data["order"] == 1 else 1
        data["and_method"] = "prod"
        data["rules"] = {"grid": True, "consequents": [
            draw(st.lists(st.floats(-1e3, 1e3), min_size=width, max_size=width))]}
    return data


def _one_value(rng: np.random.Generator, lo: float, hi: float) -> object:
    kind = rng.integers(0, 14)
    if kind < 2:
        return float(rng.uniform(lo, hi))
    return [lo, hi, lo - (hi - lo) * rng.uniform(0.0, 2.0), hi + (hi - lo) * rng.uniform(0.0, 2.0),
            math.nan, -math.inf, str(float(rng.uniform(lo, hi))), "speed", None, True,
            10**400, np.float64(rng.uniform(lo, hi))][kind - 2]


def _outcome(ev: object, values: object) -> object:
    try:
        return ev.evaluate(values)  # type: ignore[attr-defined]
    except Exception as exc:  # what it raises is part of the behaviour compared
        return (type(exc), str(exc))


def _assert_evaluates_as_before(model: FisModel, rng: np.random.Generator, rows: int) -> None:
    """Samples in range, out of range, on the bounds, not finite, not numbers, as lists,
    tuples, mappings and of the wrong length: the same result or the same error."""
    new, old = Evaluator(model), EvaluatorBefore(model)
    names = list(model.input_names)
    for _ in range(rows):
        row = [_one_value(rng, *i.range) if rng.random() < 0.3 else float(rng.uniform(*i.range))
               for i in model.inputs]
        shape = rng.integers(0, 6)
        if shape == 0:
            values: object = tuple(row)
        elif shape == 1:
            values = dict(zip(names, row, strict=True))
        elif shape == 2:
            values = row[:-1] if rng.random() < 0.5 else [*row, 1.0]
        else:
            values = row
        got, want = _outcome(new, values), _outcome(old, values)
        if isinstance(want, tuple) and len(want) == 2:  # raised: the same error, same words
            assert got == want, values
            continue
        assert len(got) == 4, (values, got)  # a result (the reference's own FisResult class)
        assert math.isclose(got.value, want.value, rel_tol=1e-15, abs_tol=0.0), values
        assert math.isclose(got.firing_total, want.firing_total, rel_tol=1e-15), values
        assert (got.extrapolated, got.clamped) == (want.extrapolated, want.clamped), values


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=_models_some_inputs_on_logs(), seed=st.integers(0, 2**16))
def test_evaluate_returns_and_raises_what_it_did_before_its_fast_path(data: dict,
                                                                       seed: int) -> None:
    _assert_evaluates_as_before(FisModel.model_validate(data), np.random.default_rng(seed), 40)


@pytest.mark.parametrize("name", ["friction_default", "current_default", "friction_faithful",
                                  "current_faithful"])
def test_every_shipped_model_evaluates_as_before_its_fast_path(name: str) -> None:
    from importlib import resources

    from guidelube.fis import load_fis

    model = load_fis(str(resources.files("guidelube") / "models" / f"{name}.json"))
    _assert_evaluates_as_before(model, np.random.default_rng(5), 500)
