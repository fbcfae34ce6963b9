"""`guidelube fis check|eval|convert`: outputs, --json, the CSV mode, exit codes and one-line
errors, through the real argument parser (and once through the installed console script)."""

from __future__ import annotations

import csv
import io
import itertools
import json
import subprocess
import sys
from pathlib import Path

import pytest
from fis_helpers import lathe_grid_model
from guidelube.cli import main
from guidelube.fis import Evaluator, FisModel, load_fis, save_fis

FIXTURES = Path(__file__).parent / "fixtures" / "fis"
SHIPPED = sorted(
    (Path(__file__).resolve().parents[1] / "firmware_py" / "guidelube" / "models").glob("*.json")
)
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def model_file(tmp_path: Path) -> Path:
    path = tmp_path / "friction.json"
    save_fis(FisModel.model_validate(lathe_grid_model()), path)
    return path


def run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_check_prints_summary_and_json(capsys, model_file: Path) -> None:
    code, out, _ = run(capsys, "fis", "check", str(model_file))
    assert code == 0
    assert f"{model_file}: ok" in out and "48 (grid 4 x 3 x 4), order 1" in out
    code, out, _ = run(capsys, "fis", "check", str(model_file), "--json")
    info = json.loads(out)
    model = load_fis(model_file)
    assert code == 0 and info["ok"] is True and info["identity"] == model.identity
    assert [i["name"] for i in info["inputs"]] == ["speed_rpm", "doc_mm", "feed_mm_rev"]
    assert info["rules"] == 48 and info["rules_form"] == "grid"
    assert info["scan"]["output_min"] <= info["scan"]["output_max"]


def test_check_refuses_a_bad_file_with_one_line_and_exit_2(capsys, tmp_path: Path) -> None:
    data = lathe_grid_model()
    data["rules"]["consequents"].pop()
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(data))
    code, out, err = run(capsys, "fis", "check", str(path))
    assert code == 2 and out == ""
    assert err == f"guidelube: {path}: rules.consequents: the 4 x 3 x 4 grid has 48 rules, got 47\n"


def test_check_refuses_a_model_with_a_dead_spot_in_its_range(capsys, tmp_path: Path) -> None:
    data = lathe_grid_model(order=0)
    data["inputs"] = [
        {
            "name": "speed_rpm",
            "range": [0, 10],
            "mfs": [
                {"name": "low", "type": "trimf", "params": [0, 2, 4]},
                {"name": "high", "type": "trimf", "params": [6, 8, 10]},
            ],
        }
    ]
    data["rules"] = {"grid": True, "consequents": [[1.0], [2.0]]}
    path = tmp_path / "gap.json"
    path.write_text(json.dumps(data))
    code, _, err = run(capsys, "fis", "check", str(path))
    assert code == 2
    assert err.startswith("guidelube: test-friction-434: coverage scan: row ")
    assert "no rule fires at speed_rpm=" in err and err.count("\n") == 1


def test_eval_one_point_text_and_json(capsys, model_file: Path) -> None:
    want = Evaluator(load_fis(model_file)).evaluate([600.0, 1.1, 0.33]).value
    code, out, _ = run(capsys, "fis", "eval", str(model_file), "600", "1.1", "0.33")
    assert code == 0 and out == f"kinetic_friction_z_n = {want:.6g} N\n"
    code, out, _ = run(capsys, "fis", "eval", str(model_file), "1400", "1.1", "0.33", "--json")
    result = json.loads(out)
    assert result["extrapolated"] is True and result["clamped"] == {"speed_rpm": 1400.0}
    assert result["value"] == Evaluator(load_fis(model_file)).evaluate([1000, 1.1, 0.33]).value


def test_eval_wrong_number_of_values_is_refused(capsys, model_file: Path) -> None:
    code, _, err = run(capsys, "fis", "eval", str(model_file), "600", "1.1")
    assert code == 2
    assert (
        err
        == "guidelube: fis eval: test-friction-434 needs 3 values (speed_rpm doc_mm feed_mm_rev), got 2\n"
    )
    code, _, err = run(capsys, "fis", "eval", str(model_file), "600", "x", "0.3")
    assert err == "guidelube: fis eval: doc_mm = 'x': not a number\n"


def _grid_csv(path: Path) -> Path:
    """The source's 48-experiment grid as a CSV with extra columns around the inputs."""
    lines = ["exp,speed_rpm,doc_mm,feed_mm_rev,FKZ_N"]
    grid = itertools.product([250, 500, 750, 1000], [0.5, 1, 1.5], [0.1, 0.25, 0.35, 0.5])
    for k, (s, d, f) in enumerate(grid, 1):
        lines.append(f"E{k},{s},{d},{f},{500 + k}")
    path.write_text("\n".join(lines) + "\n")
    return path


def test_eval_csv_adds_prediction_column_equal_to_the_evaluator(
    capsys, tmp_path, model_file
) -> None:
    data = _grid_csv(tmp_path / "grid.csv")
    code, out, _ = run(
        capsys,
        "fis",
        "eval",
        str(model_file),
        "--data",
        str(data),
        "--inputs",
        "speed_rpm,doc_mm,feed_mm_rev",
    )
    assert code == 0
    rows = list(csv.DictReader(io.StringIO(out)))
    source = list(csv.DictReader(data.open()))
    assert len(rows) == len(source) == 48
    assert list(rows[0]) == ["exp", "speed_rpm", "doc_mm", "feed_mm_rev", "FKZ_N", "prediction"]
    assert [r["exp"] for r in rows] == [r["exp"] for r in source]
    ev = Evaluator(load_fis(model_file))
    for row in rows:
        xs = [float(row["speed_rpm"]), float(row["doc_mm"]), float(row["feed_mm_rev"])]
        assert float(row["prediction"]) == ev.evaluate_batch([xs])[0][0]
        assert float(row["prediction"]) == pytest.approx(ev.evaluate(xs).value, rel=1e-12)


# The faithful friction model swings between grid points (205 N where it was trained on
# 510-571 N): the span check refuses it (tests/test_fis_gate.py); it stays for replaying
# the source, never for a plant.
PASSING = [p for p in SHIPPED if p.name != "friction_faithful.json"]


@pytest.mark.parametrize("path", PASSING, ids=[p.name for p in PASSING])
def test_every_shipped_model_but_the_faithful_friction_passes_fis_check(
    capsys, path: Path
) -> None:
    code, out, err = run(capsys, "fis", "check", str(path), "--json")
    assert code == 0, err
    info = json.loads(out)
    assert info["ok"] and info["role"] in ("friction", "current")
    assert [i["name"] for i in info["inputs"]][:3] == ["speed_rpm", "doc_mm", "feed_mm_rev"]


def test_eval_csv_replaces_an_existing_prediction_column_and_maps_columns(
    capsys, tmp_path, model_file
) -> None:
    path = tmp_path / "in.csv"
    path.write_text("S,doc,f,prediction\n600,1.1,0.33,old\n1400,1,0.3,old\n")
    code, out, err = run(
        capsys,
        "fis",
        "eval",
        str(model_file),
        "--data",
        str(path),
        "--inputs",
        "S,doc,f",
        "--extrapolated-column",
    )
    rows = list(csv.DictReader(io.StringIO(out)))
    assert code == 0 and [list(r) for r in rows][0] == [
        "S",
        "doc",
        "f",
        "prediction",
        "extrapolated",
    ]
    assert [r["extrapolated"] for r in rows] == ["0", "1"] and "old" not in out
    assert "1 of 2 rows" in err


@pytest.mark.parametrize(
    "text,pattern",
    [
        (
            "S,doc,f\n600,1.1,0.33\n700,abc,0.3\n",
            r"in\.csv: line 3, column doc: 'abc' is not a number$",
        ),
        ("S,doc,f\n600,1.1,0.33\n700,1,0.3,9\n", r"in\.csv: line 3: 4 fields, the header has 3$"),
        ("S,doc,f\n600,,0.33\n", r"in\.csv: line 2, column doc: '' is not a number$"),
        ("S,doc,f\n600,nan,0.33\n", r"in\.csv: line 2, column doc: 'nan' is not a number$"),
        ("S,depth,f\n600,1,0.33\n", r"in\.csv: missing column doc \(the header has S, depth, f\)$"),
        ("", r"in\.csv: empty file, expected a header with S, doc, f$"),
        ("S,doc,f\n", r"in\.csv: no data rows after the header$"),
    ],
    ids=[
        "not-a-number",
        "extra-field",
        "empty-cell",
        "nan",
        "missing-column",
        "empty",
        "header-only",
    ],
)
def test_eval_bad_csv_is_one_line_naming_file_and_row(
    capsys, tmp_path, model_file, text, pattern
) -> None:
    path = tmp_path / "in.csv"
    path.write_text(text)
    code, out, err = run(
        capsys, "fis", "eval", str(model_file), "--data", str(path), "--inputs", "S,doc,f"
    )
    assert code == 2 and out == ""
    assert err.count("\n") == 1
    assert __import__("re").search(pattern, err.strip()), err


def test_convert_both_directions_keeps_evaluation(capsys, tmp_path: Path) -> None:
    src = FIXTURES / "two_input_explicit.fis"
    json_path, fis_path = tmp_path / "m.json", tmp_path / "m.fis"
    code, out, _ = run(
        capsys, "fis", "convert", str(src), str(json_path), "--role", "valve", "--axis", "x"
    )
    assert code == 0 and out.startswith(f"wrote {json_path} from {src}")
    model = load_fis(json_path)
    assert model.role == "valve" and model.axis == "x"
    code, out, _ = run(capsys, "fis", "convert", str(json_path), str(fis_path), "--json")
    assert code == 0 and json.loads(out)["dropped"] == [
        "units",
        "role",
        "axis",
        "description",
        "provenance",
    ]
    assert fis_path.read_text() == src.read_text()


def test_convert_refuses_unknown_extension_and_same_file(capsys, tmp_path: Path) -> None:
    code, _, err = run(
        capsys, "fis", "convert", str(FIXTURES / "two_input_explicit.fis"), str(tmp_path / "m.txt")
    )
    assert (
        code == 2
        and err
        == f"guidelube: {tmp_path / 'm.txt'}: unknown model file type '.txt' (use .json or .fis)\n"
    )
    code, _, err = run(
        capsys,
        "fis",
        "convert",
        str(FIXTURES / "two_input_explicit.fis"),
        str(FIXTURES / "two_input_explicit.fis"),
    )
    assert code == 2 and "IN and OUT are the same file" in err


def test_console_script_runs_fis_check_with_exit_codes(tmp_path: Path, model_file: Path) -> None:
    exe = str(Path(sys.executable).parent / "guidelube")  # the venv's console script
    ok = subprocess.run([exe, "fis", "check", str(model_file)], capture_output=True, text=True)
    assert ok.returncode == 0 and "ok" in ok.stdout
    bad = tmp_path / "bad.json"
    bad.write_text('{"format": "guidelube-fis", "format_version": 9}')
    res = subprocess.run([exe, "fis", "check", str(bad)], capture_output=True, text=True)
    assert res.returncode == 2 and res.stdout == ""
    assert (
        res.stderr
        == f"guidelube: {bad}: format_version: unknown format_version 9 (this guidelube reads 1)\n"
    )


def test_eval_csv_in_chunks_equals_one_batch_and_a_late_bad_row_leaves_nothing(
    capsys, tmp_path: Path, model_file: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import guidelube.commands.fis as fis_cmd

    monkeypatch.setattr(fis_cmd, "CSV_CHUNK_ROWS", 7)  # 48 rows -> 7 chunks, last one short
    data = _grid_csv(tmp_path / "grid.csv")
    out_file = tmp_path / "pred.csv"
    code, out, _ = run(
        capsys, "fis", "eval", str(model_file), "--data", str(data), "--output", str(out_file)
    )
    assert code == 0 and out == ""
    rows = list(csv.DictReader(out_file.open()))
    X = [[float(r["speed_rpm"]), float(r["doc_mm"]), float(r["feed_mm_rev"])] for r in rows]
    want = Evaluator(load_fis(model_file)).evaluate_batch(X)[0]
    assert [float(r["prediction"]) for r in rows] == want.tolist()

    lines = data.read_text().splitlines()
    lines[40] = "E40,250,half,0.1,540"  # line 41 of the file, in the 6th chunk
    data.write_text("\n".join(lines) + "\n")
    before = out_file.read_text()
    code, out, err = run(
        capsys, "fis", "eval", str(model_file), "--data", str(data), "--output", str(out_file)
    )
    assert code == 2 and "line 41, column doc_mm: 'half' is not a number" in err
    assert out_file.read_text() == before  # the earlier output is untouched
    code, out, err = run(capsys, "fis", "eval", str(model_file), "--data", str(data))
    assert code == 2 and out == ""  # no half table on stdout either
    assert sorted(p.name for p in tmp_path.iterdir()) == ["friction.json", "grid.csv", "pred.csv"]
