"""The validation gate: `fis check --data CSV --target COL` measures a model against data
(MAPE, max error, RMSE, friction levels right / too low / too high), `fis check` and the
box's roll-out refuse a model whose output leaves its training targets' span by more than
half, and evaluation away from the training domain is flagged extrapolated."""

from __future__ import annotations

import csv
import itertools
import json
from pathlib import Path

import numpy as np
import pytest
from fis_helpers import lathe_grid_model
from guidelube.cli import main
from guidelube.fis import FisModel, load_fis, save_fis
from guidelube.fis.gate import (
    SPAN_SCAN_POINTS,
    TrainingDomainIndex,
    check_output_span,
    scan_points,
)
from guidelube.rollout import check_fis_model
from guidelube.signing import EnvelopeRejected, Manifest

MODELS = Path(__file__).resolve().parents[1] / "firmware_py" / "guidelube" / "models"
GRID = list(itertools.product([250.0, 500.0, 750.0, 1000.0], [0.5, 1.0, 1.5],
                              [0.1, 0.25, 0.4, 0.5]))


def run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def _save(tmp_path: Path, data: dict, name: str = "m.json") -> Path:
    path = tmp_path / name
    save_fis(FisModel.model_validate(data), path)
    return path


def _csv(path: Path, rows: list[dict]) -> Path:
    with path.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    return path


# --- span ------------------------------------------------------------------------------


def test_shipped_faithful_friction_model_swings_out_of_its_target_span_and_is_refused(
    capsys,
) -> None:
    path = MODELS / "friction_faithful.json"
    span = check_output_span(load_fis(path))
    assert span is not None and not span.ok and span.output_min < 400
    code, out, err = run(capsys, "fis", "check", str(path))
    assert code == 1
    assert err.startswith(f"guidelube: {path}: output ")
    assert "leaves the training targets' span 510.27..570.95 by more than half that span" in err
    assert err.count("\n") == 1


@pytest.mark.parametrize("name", ["friction_default", "current_default", "current_faithful"])
def test_shipped_models_that_stay_near_their_targets_pass_the_span_check(capsys, name) -> None:
    code, out, err = run(capsys, "fis", "check", str(MODELS / f"{name}.json"), "--json")
    assert code == 0, err
    info = json.loads(out)
    assert info["ok"] and info["span"]["ok"] and info["span"]["points"] <= SPAN_SCAN_POINTS


def test_a_model_predicting_far_below_its_targets_is_refused_by_the_box_rollout() -> None:
    data = lathe_grid_model(role="current")
    data["output"] = {"name": "dry_current_a", "unit": "A", "range": [2.0, 2.5]}
    for c in data["rules"]["consequents"]:  # ~0.006 A everywhere, as the issue found
        c[:] = [0.0, 0.0, 0.0, 0.006]
    model = FisModel.model_validate(data)
    manifest = Manifest(model_id="m", version=1, role="current", axis="z",
                        machine_type="lathe", sha256="0" * 64,
                        created="2026-01-01T00:00:00Z", expires="2027-01-01T00:00:00Z")
    with pytest.raises(EnvelopeRejected, match=r"leaves the training targets' span 2\.\.2\.5") \
            as info:
        check_fis_model(json.dumps(model.content()).encode(), manifest)
    assert info.value.reason == "sanity"


def test_span_scan_cost_is_bounded_for_many_inputs() -> None:
    data = lathe_grid_model()
    model = FisModel.model_validate(data)
    assert len(scan_points(model)) <= SPAN_SCAN_POINTS
    many = {**data, "inputs": [
        {"name": f"x{k}", "unit": "", "range": [0.0, 1.0],
         "mfs": [{"name": "a", "type": "gaussmf", "params": [0.5, 0.5]}]} for k in range(8)],
        "order": 0, "rules": {"grid": True, "consequents": [[1.0]]}}
    # 8 inputs is guidelube.limits.MAX_INPUTS; a budget below 2**8 cannot hold a grid
    points = scan_points(FisModel.model_validate(many), budget=200)
    assert points.shape == (200, 8)


def test_model_without_a_target_span_or_a_training_domain_is_refused_as_not_plausible(
        capsys, tmp_path) -> None:
    # issue 21 finding 4: "no output.range" skipped the span check; now it is a refusal
    data = lathe_grid_model()
    del data["output"]["range"]
    assert data.get("training_domain") is None
    path = _save(tmp_path, data)
    code, out, err = run(capsys, "fis", "check", str(path), "--json")
    doc = json.loads(out)
    assert code == 1 and doc["span"] is None and not doc["ok"]
    assert "not plausible: no output.range" in doc["problems"][0]


# --- data ------------------------------------------------------------------------------


def test_check_with_data_reports_accuracy_and_levels_of_the_default_friction_model(
    capsys, source_data
) -> None:
    path = MODELS / "friction_default.json"
    code, out, err = run(capsys, "fis", "check", str(path), "--data",
                         str(source_data / "table_4_6_friction.csv"), "--target", "FKZ_N",
                         "--json")
    assert code == 0, err
    info = json.loads(out)
    data = info
    assert data["rows"] == 48 and data["data"].endswith("table_4_6_friction.csv")
    assert 0 < data["mape_pct"] < 2 and data["mape_pct"] <= data["max_ape_pct"]
    assert data["rmse"] > 0
    levels = data["levels"]
    assert levels["right"] + levels["too_low"] + levels["too_high"] == 48
    # the default is the linear regression that grouped CV picks (issue 11): it does not
    # interpolate its own grid, 37 of its 48 training rows land on the measured level
    assert levels["right"] >= 36
    assert levels["friction_levels_n"] == [515.0, 530.0, 545.0, 560.0]
    code, out, _ = run(capsys, "fis", "check", str(path), "--data",
                       str(source_data / "table_4_6_friction.csv"), "--target", "FKZ_N")
    assert "data       48 rows" in out and "MAPE" in out and "levels     " in out


def test_levels_follow_the_config_file(capsys, tmp_path) -> None:
    data = lathe_grid_model()
    model = FisModel.model_validate(data)
    from guidelube.fis import Evaluator

    ev = Evaluator(model)
    rows = []
    for s, d, f in GRID:
        y = ev.evaluate([s, d, f]).value
        rows.append({"speed_rpm": s, "doc_mm": d, "feed_mm_rev": f, "FKZ_N": y + 3.0})
    csv_path = _csv(tmp_path / "d.csv", rows)
    path = _save(tmp_path, data)
    # one level boundary at the median target: the model is 3 N low on every row
    ys = sorted(r["FKZ_N"] for r in rows)
    boundary = ys[len(ys) // 2] - 1.5
    cfg = tmp_path / "config.toml"
    cfg.write_text(f"[control]\nfriction_levels_n = [{boundary!r}]\nbase_pri_s = [10.0, 30.0]\n")
    code, out, err = run(capsys, "fis", "check", str(path), "--data", str(csv_path),
                         "--target", "FKZ_N", "--config", str(cfg), "--json")
    assert code == 0, err
    levels = json.loads(out)["levels"]
    want_low = sum(1 for r in rows if r["FKZ_N"] - 3.0 <= boundary < r["FKZ_N"])
    assert want_low >= 1
    assert (levels["too_low"], levels["too_high"]) == (want_low, 0)
    assert json.loads(out)["mape_pct"] == pytest.approx(
        np.mean([3.0 / r["FKZ_N"] * 100 for r in rows]))
    # with a margin of 3 N in the config, no row is too low any more
    cfg.write_text(f"[control]\nfriction_levels_n = [{boundary!r}]\nbase_pri_s = [10.0, 30.0]\n"
                   "friction_margin = 3.0\n")
    code, out, _ = run(capsys, "fis", "check", str(path), "--data", str(csv_path),
                       "--target", "FKZ_N", "--config", str(cfg), "--json")
    levels = json.loads(out)["levels"]
    assert levels["too_low"] == 0 and levels["friction_margin_n"] == 3.0


def test_max_mape_gate_refuses_with_exit_1(capsys, source_data) -> None:
    path = MODELS / "friction_default.json"
    code, out, err = run(capsys, "fis", "check", str(path), "--data",
                         str(source_data / "table_4_6_friction.csv"), "--target", "FKZ_N",
                         "--max-mape", "0.001")
    assert code == 1
    assert err.startswith(f"guidelube: {path}: MAPE ") and "above --max-mape 0.001 %" in err


def test_current_model_has_no_levels(capsys, source_data) -> None:
    code, out, err = run(capsys, "fis", "check", str(MODELS / "current_default.json"),
                         "--data", str(source_data / "table_5_1_current.csv"),
                         "--target", "IZ_A", "--json")
    assert code == 0, err
    data = json.loads(out)
    assert data["rows"] == 48 and data["levels"] is None


@pytest.mark.parametrize("content,message", [
    ("speed_rpm,doc_mm,feed_mm_rev\n250,0.5,0.1\n", r"missing column FKZ_N"),
    ("speed_rpm,doc_mm,feed_mm_rev,FKZ_N\n250,0.5,0.1,x\n",
     r"line 2, column FKZ_N: 'x' is not a number"),
    ("speed_rpm,doc_mm,feed_mm_rev,FKZ_N\n250,0.5,0.1,0\n",
     r"line 2, column FKZ_N: target 0 leaves the percentage error undefined"),
    ("speed_rpm,doc_mm,feed_mm_rev,FKZ_N\n", r"no data rows after the header"),
])
def test_bad_data_file_is_a_one_line_error(capsys, tmp_path, content, message) -> None:
    p = tmp_path / "d.csv"
    p.write_text(content)
    code, out, err = run(capsys, "fis", "check", str(MODELS / "friction_default.json"),
                         "--data", str(p), "--target", "FKZ_N")
    assert code == 2 and out == ""
    assert err.count("\n") == 1 and str(p) in err
    import re
    assert re.search(message, err), err


def test_target_without_data_is_refused(capsys) -> None:
    code, _, err = run(capsys, "fis", "check", str(MODELS / "friction_default.json"),
                       "--target", "FKZ_N")
    assert code == 2 and "--target, --config, --max-mape and --inputs go with --data" in err


# --- training domain --------------------------------------------------------------------


def _domain_model(points: list[tuple[float, float, float]]) -> dict:
    data = lathe_grid_model()
    data["training_domain"] = {"inputs": ["speed_rpm", "doc_mm", "feed_mm_rev"],
                               "points": [list(p) for p in points]}
    return data


def test_between_the_points_of_a_factorial_grid_is_inside_the_training_domain() -> None:
    index = TrainingDomainIndex(FisModel.model_validate(_domain_model(GRID)))
    between = [(375.0, 0.75, 0.175), (875.0, 1.25, 0.45), (625.0, 1.0, 0.325)]
    assert not index.outside(np.array(GRID)).any()
    assert not index.outside(np.array(between)).any()
    assert index.outside(np.array([(1100.0, 1.0, 0.3), (500.0, 0.2, 0.3)])).all()


def test_far_from_a_few_trained_conditions_is_outside_the_training_domain() -> None:
    few = [(250.0, 0.5, 0.1), (500.0, 1.0, 0.25), (750.0, 1.5, 0.4), (1000.0, 0.5, 0.5)]
    index = TrainingDomainIndex(FisModel.model_validate(_domain_model(few)))
    assert not index.outside(np.array(few)).any()
    # inside every declared range, but nowhere near a condition the training saw
    assert index.outside_one([250.0, 1.5, 0.5])
    assert index.outside_one([1000.0, 1.5, 0.1])


def test_the_controllers_one_condition_test_agrees_with_the_batch_test() -> None:
    few = [(250.0, 0.5, 0.1), (500.0, 1.0, 0.25), (750.0, 1.5, 0.4), (1000.0, 0.5, 0.5)]
    rng = np.random.default_rng(5)
    for points in (GRID, few):
        index = TrainingDomainIndex(FisModel.model_validate(_domain_model(points)))
        X = rng.uniform([200.0, 0.4, 0.05], [1050.0, 1.6, 0.55], size=(400, 3))
        X = np.vstack([X, np.array(points), np.array(points) + 1e-3])
        batch = index.outside(X)
        assert batch.any() and not batch.all()
        assert [index.outside_one(list(x)) for x in X] == batch.tolist()


def test_fis_eval_flags_a_point_outside_the_training_domain(capsys, tmp_path) -> None:
    few = [(250.0, 0.5, 0.1), (500.0, 1.0, 0.25), (750.0, 1.5, 0.4), (1000.0, 0.5, 0.5)]
    path = _save(tmp_path, _domain_model(few))
    code, out, _ = run(capsys, "fis", "eval", str(path), "500", "1.0", "0.25", "--json")
    info = json.loads(out)
    assert code == 0 and info["extrapolated"] is False and info["outside_training_domain"] is False
    code, out, _ = run(capsys, "fis", "eval", str(path), "250", "1.5", "0.5", "--json")
    info = json.loads(out)
    assert info["extrapolated"] is True and info["outside_training_domain"] is True
    assert info["clamped"] == {}
    code, out, _ = run(capsys, "fis", "eval", str(path), "250", "1.5", "0.5")
    assert "extrapolated: outside the training domain" in out
    rows = [{"speed_rpm": 500, "doc_mm": 1.0, "feed_mm_rev": 0.25},
            {"speed_rpm": 250, "doc_mm": 1.5, "feed_mm_rev": 0.5}]
    csv_path = _csv(tmp_path / "in.csv", rows)
    code, out, err = run(capsys, "fis", "eval", str(path), "--data", str(csv_path),
                         "--extrapolated-column")
    got = list(csv.DictReader(out.splitlines()))
    assert [r["extrapolated"] for r in got] == ["0", "1"]
    assert "1 of 2 rows" in err and "outside the model's training domain" in err


def test_check_with_data_counts_rows_outside_the_training_domain(capsys, tmp_path) -> None:
    few = [(250.0, 0.5, 0.1), (500.0, 1.0, 0.25)]
    path = _save(tmp_path, _domain_model(few))
    rows = [{"speed_rpm": 250, "doc_mm": 0.5, "feed_mm_rev": 0.1, "FKZ_N": 520.0},
            {"speed_rpm": 1000, "doc_mm": 1.5, "feed_mm_rev": 0.5, "FKZ_N": 560.0}]
    code, out, err = run(capsys, "fis", "check", str(path), "--data",
                         str(_csv(tmp_path / "d.csv", rows)), "--target", "FKZ_N", "--json")
    assert code == 0, err
    assert json.loads(out)["extrapolated_rows"] == 1


def test_convert_to_fis_says_it_drops_validation_and_training_domain(capsys, tmp_path) -> None:
    data = _domain_model(GRID)
    data["validation"] = {"method": "grouped-cv", "folds": 5, "rows": 48, "mape_pct": 1.0,
                          "max_ape_pct": 3.0, "rmse": 5.0,
                          "residual_quantiles": {"p50": 2.0, "p90": 6.0, "p95": 8.0, "max": 9.0}}
    path = _save(tmp_path, data)
    code, out, _ = run(capsys, "fis", "convert", str(path), str(tmp_path / "m.fis"), "--json")
    assert code == 0
    assert json.loads(out)["dropped"][-2:] == ["validation", "training_domain"]
    code, out, _ = run(capsys, "fis", "convert", str(path), str(tmp_path / "n.fis"))
    assert "provenance, validation or training_domain" in out


def test_check_data_maps_csv_columns_with_inputs(capsys, tmp_path, source_data) -> None:
    rows = list(csv.DictReader((source_data / "table_4_6_friction.csv").open()))
    renamed = [{"S": r["speed_rpm"], "DOC": r["doc_mm"], "F": r["feed_mm_rev"],
                "FKZ_N": r["FKZ_N"]} for r in rows]
    p = _csv(tmp_path / "r.csv", renamed)
    model = str(MODELS / "friction_default.json")
    code, out, err = run(capsys, "fis", "check", model, "--data", str(p), "--target", "FKZ_N",
                         "--inputs", "S,DOC,F", "--json")
    assert code == 0, err
    assert json.loads(out)["rows"] == 48
    code, _, err = run(capsys, "fis", "check", model, "--data", str(p), "--target", "FKZ_N")
    assert code == 2 and "missing column speed_rpm, doc_mm, feed_mm_rev" in err


def test_a_dense_scatter_of_trained_conditions_covers_the_space_between_them() -> None:
    # production-like data: many distinct values per input, not a grid
    rng = np.random.default_rng(1)
    lo, hi = np.array([250.0, 0.5, 0.1]), np.array([1000.0, 1.5, 0.5])
    dense = lo + rng.random((1000, 3)) * (hi - lo)
    index = TrainingDomainIndex(FisModel.model_validate(_domain_model(
        [tuple(p) for p in dense])))
    fresh = lo + rng.random((200, 3)) * (hi - lo) * 0.9 + (hi - lo) * 0.05
    assert index.outside(fresh).mean() < 0.02
    # a few scattered conditions in one corner leave the opposite corner uncovered
    corner = lo + rng.random((30, 3)) * (hi - lo) * 0.4
    index = TrainingDomainIndex(FisModel.model_validate(_domain_model(
        [tuple(p) for p in corner] + [tuple(hi)])))
    assert index.outside_one([1000.0, 0.5, 0.5])  # far from the cluster and from hi
