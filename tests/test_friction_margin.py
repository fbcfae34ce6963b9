"""`[control] friction_margin`: a prediction within the margin below a level boundary gets
the level above (more oil), the decision says so, "auto" takes the margin from the model's
held-out residuals, and `guidelube decide` shows it."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from fis_helpers import lathe_grid_model
from guidelube.config import load_config
from guidelube.config.control import ControlConfig
from guidelube.core.control_law import Decision, decide, resolve_friction_margin
from guidelube.errors import ConfigError, InputError
from guidelube.fis import FisModel, save_fis

QUANTILES = {"p50": 4.0, "p90": 11.0, "p95": 14.0, "max": 23.0}


def guidelube(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "guidelube.cli", *args],
                          capture_output=True, text=True)


def test_without_a_margin_the_level_is_the_predictions():
    d = decide(528.0, 2.0, 2.0)
    assert (d.level, d.unmargined_level, d.friction_margin_n, d.margin_raised) == (2, 2, 0.0, False)


def test_prediction_within_the_margin_below_a_boundary_gets_the_level_above():
    control = ControlConfig(friction_margin=5.0)
    d = decide(528.0, 2.0, 2.0, control)  # 528 + 5 > 530
    assert (d.level, d.unmargined_level, d.margin_raised) == (3, 2, True)
    assert d.base_pri_s == 20.0 and d.pri_s == 20.0 and d.oil_ml == pytest.approx(36.0)


def test_prediction_farther_than_the_margin_keeps_its_level():
    control = ControlConfig(friction_margin=5.0)
    d = decide(524.0, 2.0, 2.0, control)  # 524 + 5 <= 530: boundary is not within reach
    assert (d.level, d.margin_raised) == (2, False)
    d = decide(525.0, 2.0, 2.0, control)  # exactly on: 530 is still level 2 (half-open)
    assert (d.level, d.margin_raised) == (2, False)


def test_margin_never_lowers_a_level_and_the_top_level_stays_top():
    control = ControlConfig(friction_margin=50.0)
    for f in (400.0, 515.0, 530.5, 559.0, 600.0):
        plain = decide(f, 2.0, 2.0)
        d = decide(f, 2.0, 2.0, control)
        assert d.level >= plain.level
        assert d.level <= 5
    assert decide(600.0, 2.0, 2.0, control).margin_raised is False


def test_an_explicit_margin_argument_overrides_the_config():
    d = decide(528.0, 2.0, 2.0, ControlConfig(friction_margin=0.0), friction_margin_n=3.0)
    assert (d.level, d.friction_margin_n, d.margin_raised) == (3, 3.0, True)


def test_auto_margin_without_a_resolved_value_is_refused():
    with pytest.raises(InputError, match=r'friction_margin = "auto" needs the friction '
                       r"model's validation residuals"):
        decide(528.0, 2.0, 2.0, ControlConfig(friction_margin="auto"))


def test_auto_margin_is_the_models_safe_margin_by_default_else_p95():
    control = ControlConfig(friction_margin="auto")
    margin, why = resolve_friction_margin(control, {**QUANTILES, "safe": 9.5})
    assert margin == 9.5 and why.startswith("auto: the model's safe margin (at most 1 in 20")
    margin, why = resolve_friction_margin(control, QUANTILES)  # a file without one
    assert margin == 14.0 and why == ("auto: p95 of the model's held-out residuals (the file "
                                      "has no safe margin)")


def test_auto_margin_is_the_models_residual_quantile():
    control = ControlConfig(friction_margin="auto", friction_margin_quantile="p90")
    assert resolve_friction_margin(control, QUANTILES) == (11.0, "auto: p90 of the model's "
                                                           "held-out residuals")
    control = ControlConfig(friction_margin="auto", friction_margin_quantile="max")
    assert resolve_friction_margin(control, QUANTILES)[0] == 23.0
    margin, why = resolve_friction_margin(control, None)
    assert margin == 0.0 and "carries no validation" in why
    assert resolve_friction_margin(ControlConfig(friction_margin=7.5), QUANTILES)[0] == 7.5


def test_old_decision_records_without_margin_fields_still_load():
    old = {"level": 2, "base_pri_s": 15.0, "ratio": 1.0, "pri_s": 15.0, "oil_ml": 27.0,
           "mode": "smart", "pause_s": 300.0}
    d = Decision.from_dict(old)
    assert d.margin_raised is False and d.friction_margin_n == 0.0


@pytest.mark.parametrize("text,message", [
    ("friction_margin = -1.0", r"\[control\] friction_margin = -1\.0: must be >= 0"),
    ('friction_margin = "big"', r'\[control\] friction_margin = "big": must be a number of '
                                r'newtons or "auto"'),
    ("friction_margin = 5000.0", r"\[control\] friction_margin = 5000\.0: must be <= 1000"),
])
def test_bad_margin_in_a_config_is_a_one_line_error(tmp_path: Path, text: str, message: str):
    p = tmp_path / "config.toml"
    p.write_text(f"[control]\n{text}\n")
    with pytest.raises(ConfigError, match=message) as info:
        load_config(p)
    assert "\n" not in str(info.value)


def test_decide_cli_says_when_the_margin_changed_the_level(tmp_path: Path):
    p = tmp_path / "config.toml"
    p.write_text("[control]\nfriction_margin = 5.0\n")
    res = guidelube("decide", "--friction", "528", "--current", "2", "--dry-current", "2",
                    "--config", str(p), "--json")
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    assert (out["level"], out["unmargined_level"], out["margin_raised"]) == (3, 2, True)
    assert out["friction_margin_n"] == 5.0
    res = guidelube("decide", "--friction", "528", "--current", "2", "--dry-current", "2",
                    "--config", str(p))
    assert "level       3 (2 without the 5 N friction margin)" in res.stdout


def test_decide_cli_auto_margin_reads_the_friction_model(tmp_path: Path):
    data = lathe_grid_model()
    data["validation"] = {"method": "grouped-cv", "folds": 6, "rows": 48, "mape_pct": 1.0,
                          "max_ape_pct": 4.0, "rmse": 6.0, "residual_quantiles": QUANTILES}
    model = tmp_path / "friction.json"
    save_fis(FisModel.model_validate(data), model)
    p = tmp_path / "config.toml"
    p.write_text('[control]\nfriction_margin = "auto"\n')
    args = ("decide", "--friction", "520", "--current", "2", "--dry-current", "2",
            "--config", str(p))
    res = guidelube(*args, "--json")
    assert res.returncode == 2
    assert 'friction_margin = "auto" needs --friction-model' in res.stderr
    res = guidelube(*args, "--friction-model", str(model), "--json")
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    # the default quantile is "safe"; this file has no safe margin: p95 of its residuals
    assert (out["level"], out["friction_margin_n"], out["margin_raised"]) == (3, 14.0, True)
    res = guidelube("decide", "--friction", "520", "--current", "2", "--dry-current", "2",
                    "--margin", "0", "--json")
    assert json.loads(res.stdout)["level"] == 2
