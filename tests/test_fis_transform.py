"""An input's `"transform": "log"` in the FIS file: the edge evaluator clamps x to the
range (engineering units) and then evaluates the MFs and consequents on ln x, on both of
its paths; a file without the field keeps its identity; hostile or inconsistent values
are refused with one line; the MATLAB .fis conversion refuses what it cannot hold."""

from __future__ import annotations

import copy
import math
from typing import Any

import jsonschema
import pytest
from fis_helpers import lathe_grid_model
from guidelube.fis import Evaluator, FisFileError, FisModel
from guidelube.fis.io import model_from_data
from guidelube.fis.matlab import dump_matlab_fis
from guidelube.fis.schema import fis_json_schema

# y = 400 + 10 ln S + 5 ln DOC + 20 ln f as a one-rule model on the logs of the inputs
COEF = (10.0, 5.0, 20.0, 400.0)
RANGES = ((250.0, 1000.0), (0.5, 1.5), (0.1, 0.5))


def power_law_model() -> dict[str, Any]:
    inputs = []
    for name, (lo, hi) in zip(("speed_rpm", "doc_mm", "feed_mm_rev"), RANGES, strict=True):
        a, b = math.log(lo), math.log(hi)
        inputs.append({"name": name, "range": [lo, hi], "transform": "log",
                       "mfs": [{"name": "all", "type": "gbellmf",
                                "params": [b - a, 2.0, (a + b) / 2]}]})
    return {"format": "guidelube-fis", "format_version": 1, "name": "power", "role": "friction",
            "inputs": inputs, "output": {"name": "kinetic_friction_z_n"}, "order": 1,
            "rules": {"grid": True, "consequents": [list(COEF)]},
            "provenance": {"trainer": "test"}}


def power_value(s: float, d: float, f: float) -> float:
    return COEF[3] + COEF[0] * math.log(s) + COEF[1] * math.log(d) + COEF[2] * math.log(f)


def test_log_input_model_evaluates_on_ln_x_on_both_paths() -> None:
    ev = Evaluator(FisModel.model_validate(power_law_model()))
    for point in ((250.0, 0.5, 0.1), (600.0, 1.2, 0.33), (1000.0, 1.5, 0.5)):
        want = power_value(*point)
        assert ev.evaluate(list(point)).value == pytest.approx(want, rel=1e-12)
        assert ev.evaluate_numpy(list(point)).value == pytest.approx(want, rel=1e-12)
        values, extrapolated = ev.evaluate_batch([list(point)])
        assert values[0] == pytest.approx(want, rel=1e-12) and not extrapolated[0]


def test_log_input_outside_its_range_is_clamped_in_x_then_logged_and_flagged() -> None:
    ev = Evaluator(FisModel.model_validate(power_law_model()))
    # 0 rpm and a negative feed have no logarithm: clamped to the range first
    result = ev.evaluate([0.0, 0.5, -0.2])
    assert result.extrapolated and result.clamped == {"speed_rpm": 0.0, "feed_mm_rev": -0.2}
    assert result.value == pytest.approx(power_value(250.0, 0.5, 0.1), rel=1e-12)
    values, flags = ev.evaluate_batch([[0.0, 0.5, -0.2], [2000.0, 3.0, 0.9]])
    assert values[0] == pytest.approx(power_value(250.0, 0.5, 0.1), rel=1e-12)
    assert values[1] == pytest.approx(power_value(1000.0, 1.5, 0.5), rel=1e-12)
    assert flags.all()


def test_grid_model_with_log_inputs_agrees_between_scalar_and_batch_paths() -> None:
    data = lathe_grid_model()
    for inp in data["inputs"]:
        lo, hi = inp["range"]
        a, b = math.log(lo), math.log(hi)
        n = len(inp["mfs"])
        step = (b - a) / (n - 1)
        inp["transform"] = "log"
        inp["mfs"] = [{"name": f"m{k}", "type": "gbellmf", "params": [step / 2, 2.0, a + k * step]}
                      for k in range(n)]
    ev = Evaluator(FisModel.model_validate(data))
    for point in ((300.0, 0.7, 0.15), (900.0, 1.4, 0.45), (250.0, 1.0, 0.3)):
        scalar = ev.evaluate(list(point)).value
        assert ev.evaluate_numpy(list(point)).value == pytest.approx(scalar, rel=1e-12)
        assert ev.evaluate_batch([list(point)])[0][0] == pytest.approx(scalar, rel=1e-12)


def test_a_file_without_transform_keeps_its_identity_and_a_transform_changes_it() -> None:
    plain = FisModel.model_validate(lathe_grid_model())
    assert "transform" not in str(plain.content())
    logged = FisModel.model_validate(power_law_model())
    assert [i["transform"] for i in logged.content()["inputs"]] == ["log"] * 3
    moved = power_law_model()
    moved["inputs"][0]["range"] = [260.0, 1000.0]
    assert FisModel.model_validate(moved).identity != logged.identity
    jsonschema.Draft202012Validator(fis_json_schema()).validate(power_law_model())


def _with(mutate: Any) -> dict[str, Any]:
    data = power_law_model()
    mutate(data)
    return data


BAD = [
    ("unknown-transform", lambda d: d["inputs"][0].update(transform="sqrt"),
     r"^p\.json: inputs\[0\]\.transform: Input should be 'log', got 'sqrt'$", True),
    ("transform-not-a-string", lambda d: d["inputs"][1].update(transform=1),
     r"^p\.json: inputs\[1\]\.transform: Input should be 'log', got 1$", True),
    ("log-of-a-range-through-zero", lambda d: d["inputs"][2].update(range=[0.0, 0.5]),
     r"^p\.json: inputs\[2\]\.transform: log needs a range above 0, got \[0, 0\.5\]$", False),
    ("log-of-a-negative-range", lambda d: d["inputs"][0].update(range=[-10.0, 1000.0]),
     r"^p\.json: inputs\[0\]\.transform: log needs a range above 0, got \[-10, 1000\]$", False),
    # the MFs sit in ln units: a MF written in x units is dead on ln of the range
    ("mf-in-x-units", lambda d: d["inputs"][0]["mfs"][0].update(params=[5.0, 2.0, 625.0]),
     r"^p\.json: inputs\[0\]\.mfs\[0\]: gbellmf 'all' is zero everywhere on the range "
     r"\[5\.52146, 6\.90776\] \(ln of the range\)", False),
]


@pytest.mark.parametrize("name,mutate,pattern,structural", BAD, ids=[b[0] for b in BAD])
def test_bad_transform_is_refused_with_one_line(name: str, mutate: Any, pattern: str,
                                                structural: bool) -> None:
    data = _with(mutate)
    with pytest.raises(FisFileError, match=pattern) as info:
        model_from_data(copy.deepcopy(data), "p.json")
    assert "\n" not in str(info.value)
    if structural:
        errors = list(jsonschema.Draft202012Validator(fis_json_schema()).iter_errors(data))
        assert errors, f"{name}: the JSON Schema accepts what the pydantic model refuses"


def test_matlab_conversion_refuses_a_log_input_model_with_one_line() -> None:
    model = FisModel.model_validate(power_law_model())
    with pytest.raises(FisFileError, match=r"^power: inputs\[0\] 'speed_rpm' has transform "
                       r"'log', which a MATLAB \.fis file cannot hold") as info:
        dump_matlab_fis(model)
    assert "\n" not in str(info.value)


def test_fis_convert_of_a_log_input_model_fails_with_one_line_and_writes_nothing(tmp_path):
    import subprocess
    import sys

    from guidelube.fis.io import save_fis

    src = tmp_path / "power.json"
    save_fis(FisModel.model_validate(power_law_model()), src)
    out = tmp_path / "power.fis"
    res = subprocess.run([sys.executable, "-m", "guidelube.cli", "fis", "convert", str(src), str(out)],
                         capture_output=True, text=True)
    assert res.returncode != 0
    assert "cannot hold" in res.stderr and len(res.stderr.strip().splitlines()) == 1
    assert not out.exists()
