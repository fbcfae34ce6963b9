"""`guidelube train` end to end: files, report, errors on bad input, seeds, Ctrl-C."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from guidelube.cli import main
from guidelube.fis import Evaluator, load_fis

pytest.importorskip("skfuzzy")

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / "tools" / "guidelube_tools" / "sim" / "data"
FRICTION = DATA / "table_4_6_friction.csv"
INPUTS = "speed_rpm,doc_mm,feed_mm_rev"

# a small fixed set-up: these tests are about the command, not about model quality
QUICK = ["--mfs", "2,2,2", "--mf-type", "gbellmf", "--order", "1", "--ridge", "1e-4",
         "--epochs", "5", "--folds", "4", "--no-progress"]


def write_csv(path: Path, rows: list[list[object]],
              header: str = "speed_rpm,doc_mm,feed_mm_rev,FKZ_N") -> Path:
    path.write_text(header + "\n" + "".join(",".join(map(str, r)) + "\n" for r in rows))
    return path


def synthetic_csv(path: Path, n: int, seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    x = np.column_stack([rng.uniform(250, 1000, n), rng.uniform(0.5, 1.5, n),
                         rng.uniform(0.1, 0.5, n)])
    y = 500 + 0.02 * x[:, 0] + 30 * x[:, 1] ** 2 + 40 * np.sin(6 * x[:, 2]) * x[:, 1]
    return write_csv(path, [[*row, t] for row, t in zip(x.tolist(), y.tolist(), strict=True)])


def test_train_writes_a_loadable_model_and_the_full_report(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    out, rep = tmp_path / "m.json", tmp_path / "report"
    rc = main(["train", "--data", str(FRICTION), "--inputs", INPUTS, "--target", "FKZ_N",
               "--output", str(out), "--report", str(rep), "--json", *QUICK])
    assert rc == 0
    printed = json.loads(capsys.readouterr().out)
    fis = load_fis(out)
    assert printed["identity"] == fis.identity
    assert fis.role == "friction" and fis.output.name == "kinetic_friction_z_n"
    assert fis.n_rules == 8 and fis.order == 1
    for name in ["rmse_per_epoch.csv", "rmse_per_epoch.png", "mfs_speed_rpm.png",
                 "mfs_doc_mm.png", "mfs_feed_mm_rev.png", "surface_speed_feed.png",
                 "surface_doc_feed.png", "predicted_vs_actual.png", "metrics.json",
                 "metrics.md", "predictions.csv"]:
        assert (rep / name).stat().st_size > 0, name
    metrics = json.loads((rep / "metrics.json").read_text())["metrics"]
    assert metrics["cv_folds"] == 4 and metrics["cv_mape_pct"] > 0
    text = (rep / "metrics.md").read_text()
    assert "grouped CV (interior levels held out)" in text and "random k-fold CV" in text
    assert "## Baselines (same folds)" in text and "quadratic regression" in text
    history = (rep / "rmse_per_epoch.csv").read_text().splitlines()
    assert history[0] == "epoch,train_rmse,check_rmse,step_size" and len(history) == 6
    # the report's predictions are the firmware evaluator's, on the written file
    preds = [line.split(",") for line in (rep / "predictions.csv").read_text().splitlines()[1:]]
    x = np.array([[float(v) for v in p[1:4]] for p in preds])
    values, _ = Evaluator(fis).evaluate_batch(x)
    assert np.allclose(values, [float(p[5]) for p in preds], rtol=1e-12)


def test_checking_set_is_used_and_reported(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    check = synthetic_csv(tmp_path / "check.csv", 30)
    rc = main(["train", "--data", str(FRICTION), "--inputs", INPUTS, "--target", "FKZ_N",
               "--output", str(tmp_path / "m.json"), "--check", str(check), "--json", *QUICK])
    assert rc == 0
    m = json.loads(capsys.readouterr().out)["metrics"]
    assert m["check_rows"] == 30 and m["check_rmse"] > 0


@pytest.mark.parametrize(
    ("rows", "header", "expected"),
    [
        ([[250, 0.5, 0.1, 521.4], [500, "abc", 0.25, 530.0]], None,
         r"bad\.csv: line 3, column doc_mm: 'abc' is not a number$"),
        ([[250, 0.5, 0.1, 521.4], [500, 1.0, 0.25, "nan"]], None,
         r"bad\.csv: line 3, column FKZ_N: 'nan' is not a number$"),
        ([[250, 0.5, 0.1]], "speed_rpm,doc_mm,feed_mm_rev",
         r"bad\.csv: missing column FKZ_N \(the header has speed_rpm, doc_mm, feed_mm_rev\)$"),
        ([[250, 0.5, 0.1, 1], [500, 0.5, 0.2]], None,
         r"bad\.csv: line 3: 3 fields, the header has 4$"),
        ([], None, r"bad\.csv: no data rows after the header$"),
        ([[250, 0.5, 0.1, 1], [500, 0.5, 0.2, 2]], None,
         r"bad\.csv: column doc_mm: every row has the value 0\.5"),
    ],
    ids=["not-a-number", "nan", "missing-column", "short-row", "no-rows", "constant-input"],
)
def test_bad_csv_is_refused_in_one_line_and_writes_nothing(tmp_path: Path, capsys, rows, header, expected) -> None:  # type: ignore[no-untyped-def]
    import re

    bad = write_csv(tmp_path / "bad.csv", rows, header or "speed_rpm,doc_mm,feed_mm_rev,FKZ_N")
    out = tmp_path / "m.json"
    rc = main(["train", "--data", str(bad), "--inputs", INPUTS, "--target", "FKZ_N",
               "--output", str(out), *QUICK])
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert len(err.splitlines()) == 1 and err.startswith("guidelube: ")
    assert re.search(expected, err), err
    assert not out.exists()


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (["--mfs", "2,2"], "--mfs 2,2: 2 counts for 3 inputs"),
        (["--epochs", "0"], "--epochs 0: must be between 1 and 100000"),
        (["--target", "XYZ"], "missing column XYZ"),
        (["--faithful", "--inputs", "speed_rpm,doc_mm"],
         "--faithful is the source's [4 3 4] set-up for three inputs, got 2"),
    ],
)
def test_bad_options_are_refused_in_one_line(tmp_path: Path, capsys, args, expected) -> None:  # type: ignore[no-untyped-def]
    data = synthetic_csv(tmp_path / "d.csv", 20)
    base = ["train", "--data", str(data), "--inputs", INPUTS, "--target", "FKZ_N",
            "--output", str(tmp_path / "m.json"), "--no-progress"]
    # later options win in argparse, so the bad one is appended
    rc = main([*base, *args] if args[0] != "--target" else
              ["train", "--data", str(data), "--inputs", INPUTS, "--target", "XYZ", "--role",
               "friction", "--output", str(tmp_path / "m.json")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and expected in err and len(err.splitlines()) == 1


def test_missing_data_file_is_refused_naming_it(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    rc = main(["train", "--data", str(tmp_path / "nope.csv"), "--inputs", INPUTS,
               "--target", "FKZ_N", "--output", str(tmp_path / "m.json")])
    err = capsys.readouterr().err
    assert rc == 2 and "nope.csv: cannot read" in err


def test_missing_tools_extra_says_how_to_install_it(tmp_path: Path, capsys, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    monkeypatch.setitem(sys.modules, "skfuzzy", None)  # what a broken tools install sees
    rc = main(["train", "--data", "x.csv", "--inputs", INPUTS, "--target", "FKZ_N",
               "--output", str(tmp_path / "m.json")])
    err = capsys.readouterr().err
    assert rc == 1  # docs/install.md
    assert "needs the workstation tools (skfuzzy is missing): from a guidelube checkout" in err
    assert f"{sys.executable} -m pip install ./tools" in err
    assert "pip install guidelube-tools" not in err  # no index has it


def test_same_seed_gives_a_byte_identical_file_and_another_seed_may_differ(tmp_path: Path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1765584000")
    data = synthetic_csv(tmp_path / "d.csv", 120, seed=7)
    outs = []
    for k, seed in enumerate(["3", "3", "4"]):
        out = tmp_path / f"m{k}.json"
        # FCM init and the folds both depend on the seed
        assert main(["train", "--data", str(data), "--inputs", INPUTS, "--target", "FKZ_N",
                     "--output", str(out), "--init", "fcm", "--clusters", "4", "--epochs", "5",
                     "--folds", "3", "--seed", seed, "--no-progress"]) == 0
        outs.append(out.read_bytes())
    fcm = load_fis(tmp_path / "m0.json")  # an explicit rule list, one rule per cluster
    assert isinstance(fcm.rules, list) and len(fcm.rules) == 4
    assert outs[0] == outs[1]
    assert outs[0] != outs[2]
    assert b'"created": "2025-12-13T00:00:00Z"' in outs[0]


def test_ctrl_c_stops_training_and_writes_the_best_model_so_far(tmp_path: Path) -> None:
    data = synthetic_csv(tmp_path / "d.csv", 3000)
    out, rep = tmp_path / "m.json", tmp_path / "rep"
    cmd = [sys.executable, "-m", "guidelube.cli", "train", "--data", str(data), "--inputs",
           INPUTS, "--target", "FKZ_N", "--output", str(out), "--report", str(rep),
           "--mfs", "3,3,3", "--mf-type", "gbellmf", "--order", "1", "--ridge", "1e-4",
           "--epochs", "100000", "--folds", "2", "--cv-epochs", "1", "--json",
           # MATLAB's step rule never converges to a stop: the run is still going at SIGINT
           "--optimiser", "matlab"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        assert proc.stderr is not None
        # wait until the first epoch is done: the stage line comes after the SIGINT
        # handler is installed, the "1/N" line after that epoch's parameters are kept
        training = False
        for line in proc.stderr:
            if line.startswith("guidelube: training"):
                training = True
            elif training and line.startswith("guidelube:   1/100000"):
                break
        else:
            pytest.fail("the trainer never reached the training stage")
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=90)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, stderr
    result = json.loads(stdout)
    assert result["interrupted"] is True
    assert 1 <= result["metrics"]["epochs_run"] < 100000
    assert any("interrupted after" in n for n in result["notes"])
    fis = load_fis(out)
    assert fis.provenance.metrics["interrupted"] is True
    assert json.loads((rep / "metrics.json").read_text())["metrics"]["interrupted"] is True


def test_default_train_loads_no_scipy_skfuzzy_matplotlib_rich_or_other_commands_and_runs_blas_single_threaded(tmp_path: Path) -> None:
    # presence is checked without importing (their imports were half of a default run's
    # CPU time); rich only for a live bar (a terminal); no other command's module; the
    # BLAS thread count defaults to 1 before numpy loads, a caller's own wins
    probe = ("import os, sys\n"
             "from guidelube.cli import main\n"
             "rc = main(sys.argv[1:])\n"
             "heavy = sorted({m.split('.')[0] for m in sys.modules} & {'scipy', 'skfuzzy', 'matplotlib', 'rich'})\n"
             "edge = sorted(m for m in sys.modules if m.startswith(('guidelube.commands.', 'guidelube_tools.commands.')) and m != 'guidelube_tools.commands.train')\n"
             "print(rc, heavy, edge, os.environ.get('OPENBLAS_NUM_THREADS'), os.environ.get('OMP_NUM_THREADS'))\n")
    args = [sys.executable, "-c", probe, "train", "--data", str(FRICTION), "--inputs", INPUTS,
            "--target", "FKZ_N", "--output", str(tmp_path / "m.json"), "--no-progress"]
    env = {k: v for k, v in os.environ.items() if not k.endswith("_NUM_THREADS")}
    out = subprocess.run(args, env={**env, "OMP_NUM_THREADS": "2"}, capture_output=True,
                         text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    # nor the box's command modules nor the other tools' (`train` builds only its own)
    assert out.stdout.split("\n")[-2] == "0 [] [] 1 2"
    assert load_fis(tmp_path / "m.json").validation is not None


def test_train_at_a_terminal_shows_rich_progress_and_writes_the_model(tmp_path: Path) -> None:
    # stderr a terminal (a pty): the live bar (rich, imported for it alone) draws, the model
    # is written as without it
    import pty
    import select as sel

    out = tmp_path / "m.json"
    master, slave = pty.openpty()
    proc = subprocess.Popen([sys.executable, "-m", "guidelube.cli", "train", "--data", str(FRICTION),
                             "--inputs", INPUTS, "--target", "FKZ_N", "--output", str(out),
                             *[a for a in QUICK if a != "--no-progress"]],
                            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=slave)
    os.close(slave)
    seen = b""
    while True:
        ready, _, _ = sel.select([master], [], [], 120)
        if not ready:
            proc.kill()
            break
        try:
            chunk = os.read(master, 65536)
        except OSError:  # the child closed its end
            break
        if not chunk:
            break
        seen += chunk
    stdout, _ = proc.communicate(timeout=120)
    os.close(master)
    assert proc.returncode == 0, seen[-2000:]
    assert b"cross-validating" in seen and b"\x1b[" in seen  # rich's bar: text and escapes
    assert b"guidelube:   " not in seen  # not the plain per-stage lines of a pipe
    assert stdout.decode().startswith(f"wrote {out}")
    assert load_fis(out).validation is not None


def _quick_use_commands() -> list[list[str]]:
    """The `guidelube train` examples of docs/trainer.md's "Quick use", as argv lists."""
    import shlex

    text = (Path(__file__).resolve().parents[1] / "docs" / "trainer.md").read_text()
    section = text.split("## Quick use", 1)[1].split("\n## ", 1)[0]
    commands, current = [], ""
    for line in section.splitlines():
        if line.startswith("    "):
            current += line.strip().rstrip("\\") + " "
            if not line.rstrip().endswith("\\"):
                commands.append(shlex.split(current))
                current = ""
    return [c for c in commands if c[:2] == ["guidelube", "train"]]


@pytest.mark.timeout(300)
def test_trainer_docs_first_example_works_from_a_clone(tmp_path: Path) -> None:
    """docs/trainer.md's first example, run from the root of the checkout as written (only
    its output and report go to a temporary folder): the data path must exist there."""
    import subprocess

    repo = Path(__file__).resolve().parents[1]
    first = _quick_use_commands()[0]
    data = first[first.index("--data") + 1]
    assert (repo / data).is_file(), f"{data}: not in a clone"
    argv = list(first[1:])
    argv[argv.index("--output") + 1] = str(tmp_path / "friction.json")
    argv[argv.index("--report") + 1] = str(tmp_path / "report")
    r = subprocess.run([sys.executable, "-m", "guidelube.cli", *argv], cwd=repo,
                       capture_output=True, text=True, timeout=280)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "friction.json").stat().st_size > 1000
    for cmd in _quick_use_commands():  # every example's data, not only the first
        assert (repo / cmd[cmd.index("--data") + 1]).is_file()


def test_search_full_searches_the_fuzzy_setups_the_gate_leaves_out(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    base = ["train", "--data", str(DATA / "table_5_1_current.csv"), "--inputs", INPUTS,
            "--target", "IZ_A", "--json", "--no-progress"]
    assert main([*base, "--output", str(tmp_path / "auto.json")]) == 0
    auto = json.loads(capsys.readouterr().out)
    assert main([*base, "--output", str(tmp_path / "full.json"), "--search", "full"]) == 0
    full = json.loads(capsys.readouterr().out)
    assert auto["metrics"]["setups_gated"] == 39 and auto["metrics"]["setups"] == 7
    assert any("--search full" in n for n in auto["notes"])
    assert full["metrics"]["setups_gated"] == 0 and full["metrics"]["setups"] == 43
    assert auto["metrics"]["setup"] == full["metrics"]["setup"] == "linear regression"
    a, f = load_fis(tmp_path / "auto.json"), load_fis(tmp_path / "full.json")
    assert a.provenance.options["search"] == "auto" and f.provenance.options["search"] == "full"
    assert a.rules == f.rules
