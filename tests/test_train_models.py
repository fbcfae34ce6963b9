"""The faithful set-up reproduces the source's grid, and the shipped models are what
scripts/build-models makes from the source's data (provenance matches the data)."""

from __future__ import annotations

import csv
import hashlib
from pathlib import Path

import numpy as np
import pytest
from guidelube.fis import Evaluator, load_fis

pytest.importorskip("skfuzzy")

from guidelube_tools.anfis.data import read_dataset  # noqa: E402
from guidelube_tools.anfis.select import Candidate  # noqa: E402
from guidelube_tools.anfis.trainer import TrainOptions, cv_of, run_training  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / "tools" / "guidelube_tools" / "sim" / "data"
MODELS = REPO / "firmware_py" / "guidelube" / "models"
INPUTS = ["speed_rpm", "doc_mm", "feed_mm_rev"]
TARGETS = {"current": ("table_5_1_current.csv", "IZ_A", "I_dry_A"),
           "friction": ("table_4_6_friction.csv", "FKZ_N", "F_dry_N")}



def levels() -> list[dict[str, str]]:
    with (DATA / "table_6_levels.csv").open() as fh:
        return list(csv.DictReader(fh))


@pytest.mark.parametrize("role", ["current", "friction"])
def test_faithful_setup_reproduces_all_48_training_points_within_half_a_percent(role: str) -> None:
    csv_name, target, _ = TARGETS[role]
    # 2 folds of 10 epochs: enough to show the CV error is reported and large, cheap
    out = run_training(TrainOptions(data=str(DATA / csv_name), inputs=INPUTS, target=target,
                                    faithful=True, folds=2, cv_epochs=10))
    ds = out.dataset
    assert ds.x.shape == (48, 3)
    pred, _ = Evaluator(out.fis).evaluate_batch(ds.x)
    ape = np.abs(pred - ds.y) / np.abs(ds.y) * 100
    assert ape.max() < 0.5, f"worst point {ape.max():.3f} %"
    assert out.metrics["setup"].startswith("[4 3 4] gbellmf order 1")
    assert out.fis.n_rules == 48 and out.metrics["epochs"] == 50
    # the price of interpolating: its CV error is reported, and it is large
    assert out.metrics["cv_mape_pct"] > 10


@pytest.mark.parametrize("kind", ["faithful", "default"])
@pytest.mark.parametrize("role", ["current", "friction"])
def test_shipped_model_provenance_names_the_source_data_it_was_built_from(role: str, kind: str) -> None:
    path = MODELS / f"{role}_{kind}.json"
    fis = load_fis(path)
    csv_name, target, _ = TARGETS[role]
    digest = hashlib.sha256((DATA / csv_name).read_bytes()).hexdigest()
    prov = fis.provenance
    assert prov.data_sha256 == digest
    assert prov.trainer == "guidelube train"
    assert prov.options["target"] == target and prov.options["data_file"] == csv_name
    assert prov.options["mode"] == ("faithful" if kind == "faithful" else "cv-selected")
    assert prov.metrics["cv_mape_pct"] > 0 and prov.created
    assert fis.role == role and fis.input_names == INPUTS
    assert fis.output.name == ("dry_current_a" if role == "current" else "kinetic_friction_z_n")


@pytest.mark.parametrize("role", ["current", "friction"])
def test_shipped_faithful_models_give_the_source_validation_levels(role: str) -> None:
    ev = Evaluator(load_fis(MODELS / f"{role}_faithful.json"))
    column = TARGETS[role][2]
    for row in levels():
        x = [float(row[k]) for k in INPUTS]
        value = ev.evaluate(x).value
        assert value == pytest.approx(float(row[column]), rel=0.005), row["level"]


def test_shipped_default_models_beat_the_faithful_ones_on_cv_error() -> None:
    for role in ("current", "friction"):
        default = load_fis(MODELS / f"{role}_default.json").provenance.metrics["cv_mape_pct"]
        faithful = load_fis(MODELS / f"{role}_faithful.json").provenance.metrics["cv_mape_pct"]
        assert default < faithful / 5, role


def test_rebuilding_the_shipped_friction_faithful_model_gives_the_same_parameters() -> None:
    shipped = load_fis(MODELS / "friction_faithful.json")
    out = run_training(TrainOptions(data=str(DATA / "table_4_6_friction.csv"), inputs=INPUTS,
                                    target="FKZ_N", faithful=True, name=shipped.name,
                                    folds=2, cv_epochs=1))
    # BLAS may sum in another order with another thread count: equal to rounding, not bits
    fresh = [mf.params for inp in out.fis.inputs for mf in inp.mfs]
    ship = [mf.params for inp in shipped.inputs for mf in inp.mfs]
    assert np.allclose(np.concatenate(fresh), np.concatenate(ship), rtol=1e-5, atol=0)
    assert out.fis.provenance.metrics["best_epoch"] == shipped.provenance.metrics["best_epoch"]
    ds = out.dataset
    fresh_pred, _ = Evaluator(out.fis).evaluate_batch(ds.x)
    ship_pred, _ = Evaluator(shipped).evaluate_batch(ds.x)
    assert np.allclose(fresh_pred, ship_pred, rtol=1e-7)


def test_default_selection_picks_a_setup_that_generalises_better_than_the_source_grid() -> None:
    # a cheap search (4 random folds, 3 LM iterations up to 5) over the full default space
    out = run_training(TrainOptions(data=str(DATA / "table_4_6_friction.csv"), inputs=INPUTS,
                                    target="FKZ_N", folds=4, cv_epochs=3, epochs=5))
    ranking = out.scores
    # 43 set-ups: 30 fuzzy, 9 fuzzy on log inputs (the --epochs given fixes their
    # iterations; none with more consequents than the 48 rows), 4 baselines
    assert len(ranking) == 43 and out.metrics["setups_searched"] == len(ranking)
    assert [s.rmse for s in ranking] == sorted(s.rmse for s in ranking)
    chosen = ranking[0]
    # the source's grid, scored on the same folds, loses
    source_grid = cv_of(Candidate(init="grid", mf_type="gbellmf", order=1, ridge=1e-9,
                                  mf_counts=(4, 3, 4)).with_iterations(3),
                        read_dataset(DATA / "table_4_6_friction.csv", INPUTS, "FKZ_N"), 4, 3, 0)
    assert source_grid and all(chosen.rmse < s.rmse for s in source_grid)
    assert out.metrics["grouped_cv_mape_pct"] == pytest.approx(chosen.grouped.mape_pct)
    assert out.metrics["cv_mape_pct"] == pytest.approx(chosen.random.mape_pct)
    assert out.fis.provenance.options["mode"] == "cv-selected"
