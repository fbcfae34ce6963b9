"""MATLAB .fis interoperability: files in MATLAB's layout convert to JSON and back byte for
byte, hand-edited files convert to the same model, converted models evaluate as the
original system defines, and broken .fis files are refused with a message naming the
file, the line and the section."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import skfuzzy
from fis_helpers import explicit_rules_from_grid, lathe_grid_model, reference_output
from guidelube.fis import (
    Evaluator,
    FisFileError,
    FisModel,
    GridRules,
    dump_fis_bytes,
    load_fis,
    parse_fis_bytes,
    save_fis,
)
from guidelube.fis.matlab import dump_matlab_fis, format_number, parse_matlab_fis

FIXTURES = Path(__file__).parent / "fixtures" / "fis"
CANONICAL = ["lathe_friction_434.fis", "two_input_explicit.fis"]


@pytest.mark.parametrize("name", CANONICAL)
def test_fis_in_matlab_layout_round_trips_through_json_byte_for_byte(
    name: str, tmp_path: Path
) -> None:
    original = (FIXTURES / name).read_text()
    model = load_fis(FIXTURES / name)
    json_path = tmp_path / "m.json"
    save_fis(model, json_path)
    back = tmp_path / "back.fis"
    save_fis(load_fis(json_path), back)
    assert back.read_text() == original


def test_genfis1_style_434_file_becomes_a_grid_with_genfis1_parameters() -> None:
    model = load_fis(FIXTURES / "lathe_friction_434.fis")
    assert isinstance(model.rules, GridRules) and model.n_rules == 48
    assert model.input_names == ["speed_rpm", "doc_mm", "feed_mm_rev"]
    assert [i.unit for i in model.inputs] == ["rpm", "mm", "mm/rev"]
    assert model.role == "friction" and model.order == 1
    # genfis1: bells of half-width (hi-lo)/(2(n-1)), slope 2, centres evenly spaced
    for inp, (lo, hi, n) in zip(
        model.inputs, [(250, 1000, 4), (0.5, 1.5, 3), (0.1, 0.5, 4)], strict=True
    ):
        step = (hi - lo) / (n - 1)
        for j, mf in enumerate(inp.mfs):
            np.testing.assert_allclose(mf.params, [step / 2, 2.0, lo + j * step], rtol=1e-14)


def _fixture_434_as_data() -> dict:
    """The 434 fixture's system rebuilt from its defining formulas (not from the file)."""
    data = lathe_grid_model()
    data["rules"]["consequents"] = [
        [0.0013 * (k % 5) - 0.002, 11.5 + k % 3 / 3, 30 - (k % 4) / 7, 480 + 1.5 * k]
        for k in range(48)
    ]
    return data


def test_converted_434_evaluates_as_the_system_it_describes() -> None:
    ev = Evaluator(load_fis(FIXTURES / "lathe_friction_434.fis"))
    data = _fixture_434_as_data()
    X = np.random.default_rng(5).uniform([250, 0.5, 0.1], [1000, 1.5, 0.5], size=(200, 3))
    want = np.array([reference_output(data, row.tolist()) for row in X])
    np.testing.assert_allclose(ev.evaluate_batch(X)[0], want, rtol=1e-12)


def _explicit_fixture_reference(level: float, rate: float) -> float:
    """two_input_explicit.fis evaluated by hand: min-AND, max-OR, weights, NOT, wtaver,
    with scikit-fuzzy computing the memberships (MATLAB parameter orders mapped by hand)."""
    x1, x2 = np.array([level]), np.array([rate])
    high = skfuzzy.trapmf(x1, [-1.5, -1, -0.3, 0])[0]
    okay = skfuzzy.gaussmf(x1, 0, 0.3)[0]
    low = skfuzzy.gauss2mf(x1, 0.1, 0.2, 0.6, 0.35)[0]
    neg = skfuzzy.sigmf(x2, -0.03, -60)[0]
    pos = skfuzzy.sigmf(x2, 0.03, 60)[0]
    rules = [
        (okay, 0.0),
        (high, -0.9),
        (0.75 * low, 0.9),
        (0.5 * min(okay, pos), -0.5),
        (min(1 - okay, neg), 0.3),
        (0.25 * max(high, pos), -0.9),
    ]
    return sum(w * z for w, z in rules) / sum(w for w, _ in rules)


def test_converted_explicit_rules_evaluate_as_matlab_defines_them() -> None:
    ev = Evaluator(load_fis(FIXTURES / "two_input_explicit.fis"))
    for level, rate in np.random.default_rng(9).uniform([-1, -0.1], [1, 0.1], size=(100, 2)):
        want = _explicit_fixture_reference(float(level), float(rate))
        assert ev.evaluate([level, rate]).value == pytest.approx(want, rel=1e-12)


def test_hand_edited_fis_converts_to_the_same_model_as_its_tidy_form(tmp_path: Path) -> None:
    model = load_fis(FIXTURES / "hand_written_spacing.fis")
    tidy = dump_matlab_fis(model)
    assert "Range=[250 1000]" in tidy and "MF1='slow':'gbellmf',[375 2 250]" in tidy
    again = parse_matlab_fis(tidy.encode(), "tidy.fis", provenance=model.provenance.model_dump())
    assert again.model_dump() == model.model_dump()
    assert again.role == "current" and again.output.unit == "A"


@pytest.mark.parametrize(
    "data",
    [
        lathe_grid_model(order=1),
        lathe_grid_model(order=0),
        explicit_rules_from_grid(lathe_grid_model()),
    ],
    ids=["grid-order1", "grid-order0", "explicit"],
)
def test_json_to_fis_and_back_keeps_parameters_and_evaluation(data: dict, tmp_path: Path) -> None:
    model = FisModel.model_validate(data)
    path = tmp_path / "m.fis"
    save_fis(model, path)
    back = load_fis(path)
    assert [i.model_dump() for i in back.inputs] == [i.model_dump() for i in model.inputs]
    assert type(back.rules) is type(model.rules) or isinstance(model.rules, list)
    X = np.random.default_rng(2).uniform([250, 0.5, 0.1], [1000, 1.5, 0.5], size=(100, 3))
    np.testing.assert_array_equal(
        Evaluator(back).evaluate_batch(X)[0], Evaluator(model).evaluate_batch(X)[0]
    )


def test_numbers_are_written_shortest_and_read_back_identical() -> None:
    for x in [250.0, -0.5, 0.1 + 0.2, 1 / 3, 1e-300, 6.02e23, -1234567.0]:
        text = format_number(x)
        assert float(text) == x
    assert (
        format_number(250.0) == "250"
        and format_number(0.30000000000000004) == "0.30000000000000004"
    )


GOOD = (FIXTURES / "lathe_friction_434.fis").read_text()
EXPLICIT = (FIXTURES / "two_input_explicit.fis").read_text()

BAD_FIS = [
    (
        "max-aggregation",
        GOOD.replace("AggMethod='sum'", "AggMethod='max'"),
        r"^b\.fis: line 11: \[System\] AggMethod: 'max' is not supported for a Sugeno system: "
        r"the output would depend on the tool",
    ),
    (
        "name-with-comma",
        EXPLICIT.replace("Name='level_mm'", "Name='level,mm'"),
        r"^b\.fis: \[Input1\] Name: must be a name without quotes, commas, control characters or surrounding spaces, got 'level,mm'$",
    ),
    (
        "duplicate-mf-name",
        EXPLICIT.replace("MF2='okay'", "MF2='high'"),
        r"^b\.fis: \[Input1\] MF2: duplicate MF name 'high'$",
    ),
    (
        "mamdani",
        GOOD.replace("Type='sugeno'", "Type='mamdani'"),
        r"^b\.fis: line 1: \[System\] Type: 'mamdani': only Sugeno systems can be converted$",
    ),
    (
        "nummfs-mismatch",
        GOOD.replace("NumMFs=3", "NumMFs=4", 1),
        r"^b\.fis: line \d+: \[Input2\] NumMFs: says 4, the section has MF1, MF2, MF3$",
    ),
    (
        "unsupported-mf",
        GOOD.replace("'in2mf2':'gbellmf'", "'in2mf2':'zmf'"),
        r"^b\.fis: line 28: \[Input2\] MF2: membership type 'zmf' is not supported",
    ),
    (
        "param-count",
        GOOD.replace("[0.25 2 1]", "[0.25 2]"),
        r"^b\.fis: \[Input2\] MF2: gbellmf expects 3 parameters \[a, b, c\], got 2$",
    ),
    (
        "nan-param",
        GOOD.replace("[0.25 2 1]", "[0.25 NaN 1]"),
        r"^b\.fis: line 28: \[Input2\] MF2: NaN is not a finite number$",
    ),
    (
        "bad-rule-line",
        GOOD.replace("1 1 2, 2 (1) : 1", "1 1 2 -> 2"),
        r"^b\.fis: line \d+: \[Rules\] rule 2: expected 'a1 .. an, out \(weight\) : connection', got '1 1 2 -> 2'$",
    ),
    (
        "rule-output-missing",
        GOOD.replace("4 3 4, 48 (1) : 1", "4 3 4, 49 (1) : 1"),
        r"^b\.fis: line \d+: \[Rules\] rule 48: output MF 49 does not exist \(\[Output1\] has 48 MFs\)$",
    ),
    (
        "rule-mf-missing",
        GOOD.replace("4 3 4, 48 (1) : 1", "4 5 4, 48 (1) : 1"),
        r"^b\.fis: \[Rules\] rule 48 antecedent\[1\]: MF 5 does not exist, input 'doc_mm' has 3 MFs",
    ),
    (
        "numrules-mismatch",
        GOOD.replace("NumRules=48", "NumRules=47"),
        r"^b\.fis: \[System\] NumRules: says 47, \[Rules\] has 48$",
    ),
    (
        "linear-length",
        GOOD.replace(
            "MF7='out1mf7':'linear',[-0.0007 11.5 29.7142857142857 489]",
            "MF7='out1mf7':'linear',[-0.0007 11.5 489]",
        ),
        r"^b\.fis: line \d+: \[Output1\] MF7: linear expects 4 parameters, got 3$",
    ),
    (
        "mixed-output-kinds",
        GOOD.replace(
            "'out1mf3':'linear',[0.0006 12.1666666666667 29.7142857142857 483]",
            "'out1mf3':'constant',[483]",
        ),
        r"^b\.fis: \[Output1\]: mixes linear and constant output MFs",
    ),
    ("no-output", GOOD.split("[Output1]")[0], r"^b\.fis: no \[Output1\] section$"),
    ("not-fis", "hello\n", r"^b\.fis: line 1: text before the first \[section\]$"),
    (
        "or-connection-3",
        EXPLICIT.replace("1 3, 1 (0.25) : 2", "1 3, 1 (0.25) : 3"),
        r"^b\.fis: line \d+: \[Rules\] rule 6: connection 3: must be 1 \(AND\) or 2 \(OR\)$",
    ),
    (
        "weight-above-one",
        EXPLICIT.replace("(0.75)", "(1.5)"),
        r"^b\.fis: \[Rules\] rule 3 weight: Input should be less than or equal to 1$",
    ),
    (
        "range-reversed",
        GOOD.replace("Range=[250 1000]", "Range=[1000 250]"),
        r"^b\.fis: \[Input1\] Range: must have lo < hi, got \[1000, 250\]$",
    ),
    (
        "wtsum",
        GOOD.replace("DefuzzMethod='wtaver'", "DefuzzMethod='wtsum'"),
        r"^b\.fis: line 12: \[System\] DefuzzMethod: 'wtsum' is not supported \(use wtaver\)$",
    ),
]


@pytest.mark.parametrize("name,text,pattern", BAD_FIS, ids=[c[0] for c in BAD_FIS])
def test_broken_fis_is_refused_with_its_message(name: str, text: str, pattern: str) -> None:
    assert text != GOOD and text != EXPLICIT, f"{name}: the mutation did not apply"
    with pytest.raises(FisFileError, match=pattern) as info:
        parse_matlab_fis(text.encode(), "b.fis")
    assert "\n" not in str(info.value)


def test_json_with_fis_extension_is_not_mistaken_for_json(tmp_path: Path) -> None:
    path = tmp_path / "model.fis"
    path.write_bytes(dump_fis_bytes(FisModel.model_validate(lathe_grid_model())))
    with pytest.raises(
        FisFileError, match=r"model\.fis: line 1: text before the first \[section\]"
    ):
        load_fis(path)
    assert parse_fis_bytes(path.read_bytes(), "x").n_rules == 48


# --- property: any valid model survives JSON and .fis round trips --------------------------

from guidelube.fis import FisEvaluationError  # noqa: E402
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

_unit = st.floats(0.0, 1.0, allow_nan=False)


@st.composite
def _mf(draw: st.DrawFn, lo: float, hi: float, name: str) -> dict:
    span = hi - lo
    kind = draw(st.sampled_from(["gbellmf", "gaussmf", "gauss2mf", "trimf", "trapmf", "sigmf"]))
    at = lambda u: lo + span * u  # noqa: E731
    if kind == "gbellmf":
        params = [span * draw(st.floats(0.05, 1.0)), draw(st.floats(0.5, 4.0)), at(draw(_unit))]
    elif kind == "gaussmf":
        params = [span * draw(st.floats(0.05, 1.0)), at(draw(_unit))]
    elif kind == "gauss2mf":
        c1, c2 = sorted([at(draw(_unit)), at(draw(_unit))])
        params = [span * draw(st.floats(0.05, 1.0)), c1, span * draw(st.floats(0.05, 1.0)), c2]
    elif kind == "trimf":
        b = at(draw(st.floats(0.05, 0.95)))
        params = [b - span * draw(st.floats(0.05, 1.0)), b, b + span * draw(st.floats(0.05, 1.0))]
    elif kind == "trapmf":
        b, c = sorted([at(draw(st.floats(0.05, 0.95))), at(draw(st.floats(0.05, 0.95)))])
        params = [b - span * draw(st.floats(0.0, 1.0)), b, c, c + span * draw(st.floats(0.0, 1.0))]
    else:
        slope = draw(st.floats(0.5, 20.0)) / span * draw(st.sampled_from([-1.0, 1.0]))
        params = [slope, at(draw(_unit))]
    return {"name": name, "type": kind, "params": params}


@st.composite
def random_models(draw: st.DrawFn) -> dict:
    n_in = draw(st.integers(1, 4))
    names = ["speed_rpm", "doc_mm", "feed_mm_rev", "current_a"][:n_in]
    inputs = []
    for i, name in enumerate(names):
        lo = draw(st.floats(-1000.0, 1000.0))
        hi = lo + draw(st.floats(0.01, 2000.0))
        n_mf = draw(st.integers(1, 3))
        inputs.append(
            {
                "name": name,
                "unit": "",
                "range": [lo, hi],
                "mfs": [draw(_mf(lo, hi, f"in{i + 1}mf{j + 1}")) for j in range(n_mf)],
            }
        )
    order = draw(st.sampled_from([0, 1]))
    width = n_in + 1 if order == 1 else 1
    coef = st.lists(st.floats(-1e3, 1e3), min_size=width, max_size=width)
    n_grid = 1
    for inp in inputs:
        n_grid *= len(inp["mfs"])
    if draw(st.booleans()):
        rules: object = {
            "grid": True,
            "consequents": draw(st.lists(coef, min_size=n_grid, max_size=n_grid)),
        }
    else:
        rule = st.fixed_dictionaries(
            {
                "antecedent": st.tuples(
                    *(st.integers(-len(inp["mfs"]), len(inp["mfs"])) for inp in inputs)
                )
                .map(list)
                .filter(lambda a: any(a)),
                "consequent": coef,
                "weight": st.sampled_from([1.0, 0.5, 0.25]),
                "connection": st.sampled_from(["and", "or"]),
            }
        )
        rules = draw(st.lists(rule, min_size=1, max_size=8))
    return {
        "format": "guidelube-fis",
        "format_version": 1,
        "name": "random",
        "role": "friction",
        "axis": "z",
        "inputs": inputs,
        "output": {"name": "kinetic_friction_z_n", "unit": "", "range": [0.0, 1.0]},
        "order": order,
        "and_method": draw(st.sampled_from(["prod", "min"])),
        "or_method": draw(st.sampled_from(["max", "probor"])),
        "defuzz": "wtaver",
        "rules": rules,
        "provenance": {"trainer": "matlab-fis-import", "options": {"source": "r.fis"}},
    }


def _outputs(model: FisModel, X: np.ndarray) -> list[object]:
    ev = Evaluator(model)
    out: list[object] = []
    for row in X:
        try:
            out.append(ev.evaluate(row.tolist()).value)
        except FisEvaluationError:
            out.append("no rule fires")
    return out


def _rounding_bound(model: FisModel, X: np.ndarray) -> np.ndarray:
    """Per row, how far two correct evaluations of the model may differ by rounding alone:
    a few ulps (4 per term summed) of the largest rule output's terms |c0| + sum |c_j x_j|
    at the row clamped to the ranges. The output is a weighted average of the rule
    outputs; summed in another order (a grid against a rule list) it differs by that."""
    lo = np.array([i.range[0] for i in model.inputs])
    hi = np.array([i.range[1] for i in model.inputs])
    xs = np.abs(np.clip(X, lo, hi))
    coefs = np.abs(np.array(
        model.rules.consequents if isinstance(model.rules, GridRules)
        else [r.consequent for r in model.rules]))
    if model.order == 1:
        scale = (xs @ coefs[:, :-1].T + coefs[:, -1]).max(axis=1)
    else:
        scale = np.full(len(X), coefs.max())
    terms = 4 * (model.n_rules + len(model.inputs) + 4)
    return terms * np.finfo(float).eps * scale


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=random_models(), seed=st.integers(0, 2**16))
def test_any_valid_model_round_trips_through_json_and_fis(data: dict, seed: int) -> None:
    model = FisModel.model_validate(data)
    # JSON: identical model and identity
    again = parse_fis_bytes(dump_fis_bytes(model), "r.json")
    assert again == model and again.identity == model.identity
    # .fis: the text is a fixed point, and the model evaluates the same everywhere
    text = dump_matlab_fis(model)
    from_fis = parse_matlab_fis(text.encode(), "r.fis")
    assert dump_matlab_fis(from_fis) == text
    assert [i.model_dump(exclude={"unit"}) for i in from_fis.inputs] == [
        i.model_dump(exclude={"unit"}) for i in model.inputs
    ]
    lo = np.array([i.range[0] for i in model.inputs])
    hi = np.array([i.range[1] for i in model.inputs])
    X = np.random.default_rng(seed).uniform(
        lo - 0.1 * (hi - lo), hi + 0.1 * (hi - lo), size=(40, len(lo))
    )
    # The .fis text carries every number exactly (shortest round-trip repr, checked equal
    # above), but not the evaluator's order of summation: a rule list in genfis1's order
    # reads back as a grid, which sums the same products another way. So the outputs
    # agree to a few ulps of their terms, not bit for bit; where no rule fires, both say so.
    got, want = _outputs(from_fis, X), _outputs(model, X)
    bound = _rounding_bound(model, X)
    for k, (a, b) in enumerate(zip(got, want, strict=True)):
        if isinstance(a, str) or isinstance(b, str):
            assert a == b, (k, X[k], a, b)
        else:
            assert abs(a - b) <= bound[k], (k, X[k], a, b, bound[k])


def test_matlab_style_names_with_hyphens_and_spaces_convert_and_round_trip() -> None:
    text = EXPLICIT.replace("Name='level_mm'", "Name='Tank-Level mm'").replace(
        "MF1='high'", "MF1='Too High'"
    )
    model = parse_matlab_fis(text.encode(), "t.fis")
    assert model.input_names[0] == "Tank-Level mm" and model.inputs[0].mfs[0].name == "Too High"
    assert dump_matlab_fis(model) == text


def test_a_name_with_a_quote_cannot_be_written_as_fis() -> None:
    data = lathe_grid_model()
    data["inputs"][0]["mfs"][0]["name"] = "operator's"
    with pytest.raises(
        FisFileError,
        match=r"inputs\[0\]\.mfs\[0\]\.name = \"operator's\": a \.fis file cannot hold a quote",
    ):
        dump_matlab_fis(FisModel.model_validate(data))
