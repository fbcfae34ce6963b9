"""GNU Octave's fuzzy-logic-toolkit as an outside oracle for the .fis side: Octave reads the
.fis files we read and write and evaluates them to the same numbers as our evaluator, and
the .fis files Octave writes read back into the same models. Skipped (with the reason)
where Octave or its toolkit is not installed (Debian: octave-fuzzy-logic-toolkit).
Shipped models whose bells have a non-integral slope b are left out: Octave's toolkit
refuses those (MATLAB does not)."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from fis_helpers import lathe_grid_model
from guidelube.fis import Evaluator, FisFileError, FisModel, load_fis, save_fis
from test_fis_file import good_models

FIXTURES = Path(__file__).parent / "fixtures" / "fis"
MODELS_DIR = Path(__file__).resolve().parents[1] / "firmware_py" / "guidelube" / "models"


def _octave_can_read(path: Path) -> bool:
    # Octave's toolkit (0.4.6) accepts only an integral slope b in gbellmf; MATLAB does not
    # ask that, and trained models have b = 1.996... So trained bell models cannot go there.
    # An input transform (ln x, the friction default's power law) has no .fis form at all.
    model = load_fis(path)
    return all(inp.transform is None for inp in model.inputs) and all(
        mf.type != "gbellmf" or float(mf.params[1]).is_integer()
        for inp in model.inputs
        for mf in inp.mfs
    )


SHIPPED = [p for p in sorted(MODELS_DIR.glob("*.json")) if _octave_can_read(p)]

# The single-output Sugeno examples that ship with Octave's toolkit: third-party .fis files
# (hyphenated names, comments, indented rules), read where the package installed them and
# never copied into this repository (they are GPL).
OCTAVE_EXAMPLES = sorted(Path("/usr/share/octave/packages").glob("fuzzy-logic-toolkit-*"))
OCTAVE_EXAMPLE_NAMES = ["cubic_approximator", "heart_disease_risk", "linear_tip_calculator"]


def _octave() -> str:
    exe = shutil.which("octave")
    if exe is None:
        pytest.skip("GNU Octave is not installed (apt-get install octave-fuzzy-logic-toolkit)")
    probe = subprocess.run(
        [exe, "--no-gui", "--quiet", "--eval", "pkg load fuzzy-logic-toolkit"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    if probe.returncode != 0:
        pytest.skip(f"Octave's fuzzy-logic-toolkit is not installed: {probe.stderr.strip()[:200]}")
    return exe


@pytest.fixture(scope="module")
def octave_run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, dict[str, object]]:
    """Write every case as .fis (ours), run Octave once over all of them: evalfis at random
    points inside the ranges, and writefis of what it read. Returns per case the points,
    Octave's outputs, and the path of Octave's own .fis."""
    exe = _octave()
    work = tmp_path_factory.mktemp("octave")
    cases: dict[str, Path] = {
        "fixture-434": FIXTURES / "lathe_friction_434.fis",
        "fixture-explicit": FIXTURES / "two_input_explicit.fis",
    }
    if not OCTAVE_EXAMPLES:
        pytest.fail("Octave's toolkit loads but its example files are not where expected")
    for name in OCTAVE_EXAMPLE_NAMES:
        # The examples say AggMethod='max', which we refuse (see the test below); with
        # 'sum' both tools compute the plain weighted average.
        text = (OCTAVE_EXAMPLES[-1] / f"{name}.fis").read_text()
        text = re.sub(r"AggMethod\s*=\s*'max'", "AggMethod='sum'", text)
        cases[f"octave-{name}"] = work / f"{name}.sum.fis"
        cases[f"octave-{name}"].write_text(text)
    models = {
        "grid-order1": lathe_grid_model(order=1),
        "grid-order0-min": {**lathe_grid_model(order=0), "and_method": "min"},
        "all-mf-types": good_models()["all-mf-types-one-input"],
        **{f"shipped-{p.stem}": None for p in SHIPPED},
    }
    for name, data in models.items():
        model = (
            load_fis(next(p for p in SHIPPED if f"shipped-{p.stem}" == name))
            if data is None
            else FisModel.model_validate(data)
        )
        cases[name] = work / f"{name}.fis"
        save_fis(model, cases[name])
    rng = np.random.default_rng(42)
    script = ["pkg load fuzzy-logic-toolkit"]
    out: dict[str, dict[str, object]] = {}
    for name, path in cases.items():
        model = load_fis(path)
        lo = np.array([i.range[0] for i in model.inputs])
        hi = np.array([i.range[1] for i in model.inputs])
        X = rng.uniform(lo, hi, size=(30, len(lo)))  # Octave's evalfis is slow: keep it short
        np.savetxt(work / f"{name}.in", X, fmt="%.17g")
        script += [
            f"fis = readfis('{path}');",
            f"y = evalfis(load('{work / (name + '.in')}'), fis);",
            f"fid = fopen('{work / (name + '.out')}', 'w'); fprintf(fid, '%.17g\\n', y); fclose(fid);",
            f"writefis(fis, '{work / (name + '.octave.fis')}');",
        ]
        out[name] = {
            "path": path,
            "X": X,
            "octave_fis": work / f"{name}.octave.fis",
            "out": work / f"{name}.out",
        }
    (work / "run.m").write_text("\n".join(script) + "\n")
    res = subprocess.run(
        [exe, "--no-gui", "--quiet", str(work / "run.m")],
        capture_output=True,
        text=True,
        timeout=300,
    )
    for name, case in out.items():
        if not Path(str(case["out"])).exists():
            pytest.fail(f"Octave produced no output for {name}: {res.stderr[-500:]}")
        case["y"] = np.loadtxt(str(case["out"]), ndmin=1)
    return out


CASES = [
    "fixture-434",
    "fixture-explicit",
    *(f"octave-{n}" for n in OCTAVE_EXAMPLE_NAMES),
    "grid-order1",
    "grid-order0-min",
    "all-mf-types",
] + [f"shipped-{p.stem}" for p in SHIPPED]


@pytest.mark.parametrize("name", CASES)
def test_octave_evaluates_the_fis_as_our_evaluator_does(octave_run, name: str) -> None:
    case = octave_run[name]
    ev = Evaluator(load_fis(case["path"]))
    ours = ev.evaluate_batch(case["X"])[0]
    np.testing.assert_allclose(ours, case["y"], rtol=1e-12, atol=1e-12)


def _same(a: object, b: object, where: str = "", abs_tol: float = 1e-300) -> None:
    """Equal structure and text; numbers equal to 1e-14 relative, because Octave's
    writefis prints 15 significant digits (a double needs up to 17)."""
    if isinstance(a, dict) and isinstance(b, dict):
        assert a.keys() == b.keys(), where
        for k in a:
            _same(a[k], b[k], f"{where}.{k}", abs_tol)
    elif isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        assert len(a) == len(b), where
        for k, (x, y) in enumerate(zip(a, b, strict=True)):
            _same(x, y, f"{where}[{k}]", abs_tol)
    elif isinstance(a, float) and isinstance(b, float):
        assert b == pytest.approx(a, rel=1e-14, abs=abs_tol), where
    else:
        assert a == b, where


@pytest.mark.parametrize("name", CASES)
def test_fis_written_by_octave_reads_back_as_the_same_model(octave_run, name: str) -> None:
    ours = load_fis(octave_run[name]["path"])
    theirs = load_fis(octave_run[name]["octave_fis"])
    skip = {"provenance", "identity", "rules"}  # the source file name differs, so the identity
    _same(ours.model_dump(exclude=skip), theirs.model_dump(exclude=skip))
    # Octave prints 'constant' output MFs with 4 decimals (seen: 1.209538140759454 written
    # as [1.2095]), 'linear' ones with 15 significant digits.
    _same(
        ours.model_dump()["rules"],
        theirs.model_dump()["rules"],
        "rules",
        abs_tol=5.000001e-5 if ours.order == 0 else 1e-300,
    )


@pytest.mark.parametrize("name", OCTAVE_EXAMPLE_NAMES)
def test_octave_example_with_max_aggregation_is_refused_as_ambiguous(name: str) -> None:
    if not OCTAVE_EXAMPLES:
        pytest.skip("Octave's fuzzy-logic-toolkit examples are not installed")
    path = OCTAVE_EXAMPLES[-1] / f"{name}.fis"
    with pytest.raises(
        FisFileError, match=r"\[System\] AggMethod: 'max' is not supported for a Sugeno"
    ):
        load_fis(path)
