"""scripts/build-models: runs from a clone with nothing beside it and rebuilds the shipped
models and summaries as a user on another CPU can rely on: the same structure,
provenance and identity rules, every parameter within 1e-4 of its own, the predictions on
the source's data within a thousandth of the models' error, the summaries equal
to their printed digits, and the files in place kept byte for byte (an unchanged checkout
stays clean in git). Built twice, at once: with this process's BLAS kernel and with
another one (OpenBLAS's Nehalem kernel, or the detected one when the caller already chose
Nehalem), so an assertion that holds only on the CPU that built the files fails here."""

from __future__ import annotations

import csv
import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("skfuzzy")

from guidelube.fis import Evaluator, FisModel  # noqa: E402
from guidelube_tools.anfis import rebuild  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
MODELS = REPO / "firmware_py" / "guidelube" / "models"
DOCS = REPO / "docs" / "models"
DATA = REPO / "tools" / "guidelube_tools" / "sim" / "data"
NAMES = ["current_faithful", "friction_faithful", "current_default", "friction_default"]
SOURCE = {"current": ("table_5_1_current.csv", "IZ_A"), "friction": ("table_4_6_friction.csv", "FKZ_N")}
INPUTS = ["speed_rpm", "doc_mm", "feed_mm_rev"]
# the tolerances docs/trainer.md states
PARAM_REL_TOL = 1e-4
PREDICTION_OF_ERROR = 1e-3
OTHER_EPOCH = 1_700_000_000  # the other build's SOURCE_DATE_EPOCH: 2023-11-14T22:13:20Z
KINDS = ["this-kernel", "other-kernel"]


def _kernel_env(kind: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items()
           if not k.startswith("GUIDELUBE_DATA") and k != "SOURCE_DATE_EPOCH"}
    env["GUIDELUBE_PYTHON"] = sys.executable
    if kind == "other-kernel":
        if env.get("OPENBLAS_CORETYPE", "").lower() == "nehalem":
            del env["OPENBLAS_CORETYPE"]  # the detected kernel is the other one then
        else:
            env["OPENBLAS_CORETYPE"] = "Nehalem"
        env["SOURCE_DATE_EPOCH"] = str(OTHER_EPOCH)
    return env


@pytest.fixture(scope="module")
def builds(tmp_path_factory: pytest.TempPathFactory) -> dict[str, dict[str, Any]]:
    """Both rebuilds, run at the same time, each into a directory holding copies of the
    shipped models and summaries (as the checkout holds them)."""
    procs = {}
    for kind in KINDS:
        root = tmp_path_factory.mktemp(kind)
        out = root / "out"
        out.mkdir()
        for name in NAMES:
            shutil.copyfile(MODELS / f"{name}.json", out / f"{name}.json")
            shutil.copyfile(DOCS / f"metrics-{name}.md", out / f"metrics-{name}.md")
        stderr = (root / "stderr.txt").open("w+")
        proc = subprocess.Popen([str(REPO / "scripts" / "build-models"), "--output-dir", str(out),
                                 "--report-dir", str(root / "reports")],
                                env=_kernel_env(kind), stdout=subprocess.DEVNULL, stderr=stderr)
        procs[kind] = (proc, root, out, stderr)
    done = {}
    try:
        for kind, (proc, root, out, stderr) in procs.items():
            rc = proc.wait(timeout=900)
            stderr.seek(0)
            done[kind] = {"rc": rc, "stderr": stderr.read(), "out": out, "reports": root / "reports"}
    finally:
        for proc, _, _, stderr in procs.values():
            if proc.poll() is None:
                proc.kill()
                proc.wait(10)
            stderr.close()
    return done


def _built(builds: dict[str, dict[str, Any]], kind: str) -> dict[str, Any]:
    b = builds[kind]
    assert b["rc"] == 0, b["stderr"][-2000:]
    return b


def _rebuilt(b: dict[str, Any], name: str) -> dict[str, Any]:
    return json.loads((b["reports"] / name / f"{name}.json").read_text())


def _shipped(name: str) -> dict[str, Any]:
    return json.loads((MODELS / f"{name}.json").read_text())


def _leaves(data: Any, path: str = "") -> list[tuple[str, Any]]:
    if isinstance(data, dict):
        return [leaf for k in data for leaf in _leaves(data[k], f"{path}.{k}")]
    if isinstance(data, list):
        return [(f"{path}[#]", len(data))] + [
            leaf for i, v in enumerate(data) for leaf in _leaves(v, f"{path}[{i}]")]
    return [(path, data)]


def _is_float(v: Any) -> bool:
    return isinstance(v, float)


# four trainings each, two builds at once: about a minute of CPU, more on a busy machine
pytestmark = pytest.mark.timeout(1200)


@pytest.mark.parametrize("kind", KINDS)
def test_build_models_keeps_the_shipped_models_and_summaries_byte_for_byte(builds, kind) -> None:
    b = _built(builds, kind)
    for name in NAMES:
        assert (b["out"] / f"{name}.json").read_bytes() == (MODELS / f"{name}.json").read_bytes(), name
        assert (b["out"] / f"metrics-{name}.md").read_bytes() == (DOCS / f"metrics-{name}.md").read_bytes(), name
        assert f"kept {b['out'] / (name + '.json')} (the rebuild is the same model" in b["stderr"]
    assert f"wrote {b['out']}" not in b["stderr"]


@pytest.mark.parametrize("kind", KINDS)
def test_rebuilt_models_have_the_shipped_structure_and_provenance(builds, kind) -> None:
    """Every key, list length, string, integer, boolean and null as shipped: names, units,
    MF types and counts, rules, set-up, options, data hash, trainer version."""
    b = _built(builds, kind)
    for name in NAMES:
        new = _rebuilt(b, name)
        old = _shipped(name)
        for d in (new, old):
            d.pop("identity")
            d["provenance"].pop("created")
        new_leaves, old_leaves = _leaves(new), _leaves(old)
        assert [p for p, _ in new_leaves] == [p for p, _ in old_leaves], name
        for (path, v), (_, w) in zip(new_leaves, old_leaves, strict=True):
            if not (_is_float(v) and _is_float(w)):
                assert (type(v), v) == (type(w), w), (name, path)
        assert new["provenance"]["data_sha256"] == hashlib.sha256(
            (DATA / SOURCE[new["role"]][0]).read_bytes()).hexdigest()


@pytest.mark.parametrize("kind", KINDS)
def test_rebuilt_models_carry_their_content_hash_and_created_time(builds, kind) -> None:
    """The identity is the canonical content's sha256 (a file claiming another is refused);
    `created` is SOURCE_DATE_EPOCH, or without it the checkout's last commit, not now."""
    b = _built(builds, kind)
    if kind == "other-kernel":
        want = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(OTHER_EPOCH))
    else:
        head = subprocess.run(["git", "-C", str(REPO), "log", "-1", "--format=%ct"],
                              capture_output=True, text=True)
        if head.returncode != 0 or not head.stdout.strip():
            pytest.skip("not a git checkout: created is then the data files' modification time")
        want = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(int(head.stdout)))
    for name in NAMES:
        data = _rebuilt(b, name)
        model = FisModel.model_validate(data)  # refuses a wrong identity
        assert data["identity"] == "sha256:" + hashlib.sha256(model.canonical_bytes()).hexdigest()
        assert data["provenance"]["created"] == want, name
        wrong = {**data, "identity": "sha256:" + "0" * 64}
        with pytest.raises(ValueError, match="identity: file says"):
            FisModel.model_validate(wrong)


@pytest.mark.parametrize("kind", KINDS)
def test_rebuilt_parameters_are_within_1e4_of_the_shipped(builds, kind) -> None:
    """Each number within 1e-4 of its own magnitude; one under a millionth of the largest
    in its list within 1e-4 of that millionth (measured: 1.45e-6 at most, Nehalem against
    Haswell kernels, in the faithful models' consequents)."""
    b = _built(builds, kind)
    for name in NAMES:
        new, old = _rebuilt(b, name), _shipped(name)
        checked = 0

        def walk(a: Any, c: Any, path: str, floor: float = 0.0) -> None:
            nonlocal checked
            if isinstance(a, dict):
                for k in a:
                    if k not in ("identity", "created"):
                        walk(a[k], c[k], f"{path}.{k}")
            elif isinstance(a, list):
                nums = [abs(v) for v in a + c if isinstance(v, float | int) and not isinstance(v, bool)]
                low = 1e-6 * max(nums, default=0.0)
                for i, (u, v) in enumerate(zip(a, c, strict=True)):
                    walk(u, v, f"{path}[{i}]", low)
            elif _is_float(a):
                checked += 1
                scale = max(abs(a), abs(c), floor)
                assert abs(a - c) <= PARAM_REL_TOL * scale, (path, a, c)

        walk(new, old, name)
        assert checked > 150, (name, checked)  # the parameters were all compared


def _source_rows(role: str) -> tuple[np.ndarray, np.ndarray]:
    csv_name, target = SOURCE[role]
    with (DATA / csv_name).open() as f:
        rows = list(csv.DictReader(f))
    x = np.array([[float(r[k]) for k in INPUTS] for r in rows])
    return x, np.array([float(r[target]) for r in rows])


@pytest.mark.parametrize("kind", KINDS)
def test_rebuilt_models_predict_the_source_data_as_the_shipped_within_a_thousandth_of_their_error(
    builds, kind
) -> None:
    """On the 48 rows they were trained on, the rebuilt and the shipped model predict within
    a thousandth of the shipped model's smaller error, training or grouped-CV RMSE (the
    faithful models interpolate those rows: 5e-8 A, 1e-5 N). Measured: 1e-13 N at most."""
    b = _built(builds, kind)
    for name in NAMES:
        old = FisModel.model_validate(_shipped(name))
        new = FisModel.model_validate(_rebuilt(b, name))
        x, y = _source_rows(old.role)
        p_old = Evaluator(old).evaluate_batch(x)[0]
        p_new = Evaluator(new).evaluate_batch(x)[0]
        train_rmse = float(np.sqrt(np.mean((p_old - y) ** 2)))
        assert old.validation is not None, name
        error = min(train_rmse, old.validation.rmse)
        assert error > 0, name
        assert np.max(np.abs(p_new - p_old)) <= PREDICTION_OF_ERROR * error, name


@pytest.mark.parametrize("kind", KINDS)
def test_rebuilt_summaries_equal_the_shipped_to_their_printed_digits(builds, kind) -> None:
    b = _built(builds, kind)
    for name in NAMES:
        new = (b["reports"] / name / "metrics.md").read_text()
        old = (DOCS / f"metrics-{name}.md").read_text()
        assert rebuild.summary_differences(new, old) == [], name


# -- the keep-or-write rule itself, on hand-made differences (no training) --------------


def _perturbed(path: tuple[Any, ...], factor: float) -> dict[str, Any]:
    data = _shipped("friction_faithful")
    node = data
    for p in path[:-1]:
        node = node[p]
    node[path[-1]] *= factor
    return data


def test_a_rebuild_within_the_tolerance_keeps_the_file_and_its_identity(tmp_path: Path) -> None:
    target = tmp_path / "m.json"
    shutil.copyfile(MODELS / "friction_faithful.json", target)
    before = target.read_bytes()
    new = _perturbed(("rules", "consequents", 3, 0), 1 + 2e-5)
    new["provenance"]["created"] = "2030-01-01T00:00:00Z"
    new["identity"] = FisModel.model_validate({k: v for k, v in new.items() if k != "identity"}).identity
    staged = tmp_path / "staged.json"
    staged.write_text(json.dumps(new))
    line = rebuild.keep_or_write("model", staged, target)
    assert line.startswith(f"kept {target} (the rebuild is the same model: largest relative difference 2e-05")
    assert target.read_bytes() == before


@pytest.mark.parametrize("change,why", [
    ((("rules", "consequents", 3, 0), 1 + 2e-3), r"rules\.consequents\[3\]\[0\]: .* \(0\.002 relative, over 0\.0001\)"),
    ((("inputs", 0, "mfs", 1, "params", 2), 1.01), r"inputs\[0\]\.mfs\[1\]\.params\[2\]"),
    ((("provenance", "options", "epochs"), 2), r"provenance\.options\.epochs: 100, was 50"),
])
def test_a_rebuild_beyond_the_tolerance_or_of_another_structure_is_written(
    tmp_path: Path, change: tuple[Any, float], why: str
) -> None:
    target = tmp_path / "m.json"
    shutil.copyfile(MODELS / "friction_faithful.json", target)
    new = _perturbed(*change)
    staged = tmp_path / "staged.json"
    staged.write_text(json.dumps(new))
    line = rebuild.keep_or_write("model", staged, target)
    assert line.startswith(f"wrote {target} (differs: ")
    assert re.search(why, line), line
    assert target.read_bytes() == staged.read_bytes()


def test_a_summary_is_kept_within_its_last_digit_and_written_when_its_text_differs(
    tmp_path: Path,
) -> None:
    old = (DOCS / "metrics-current_faithful.md").read_text()
    assert "| 1.861 | 83.8 |" in old
    n = next(k for k, line in enumerate(old.splitlines(), 1) if "| 1.861 | 83.8 |" in line)
    target = tmp_path / "s.md"
    target.write_text(old)
    staged = tmp_path / "new.md"
    staged.write_text(old.replace("| 1.861 | 83.8 |", "| 1.862 | 83.81 |", 1))
    assert rebuild.keep_or_write("summary", staged, target).startswith("kept ")
    assert target.read_text() == old
    staged.write_text(old.replace("| 1.861 | 83.8 |", "| 1.87 | 83.8 |", 1))
    assert rebuild.keep_or_write("summary", staged, target) == (
        f"wrote {target} (differs: line {n}: 1.87, was 1.861)")
    staged.write_text(old.replace("| grouped CV", "| grouped cross-validation"))
    assert f"(differs: line {n}: '| grouped cross-validation" in rebuild.keep_or_write(
        "summary", staged, target)


def test_build_models_refuses_a_missing_data_directory_in_one_line(tmp_path: Path) -> None:
    proc = subprocess.run([str(REPO / "scripts" / "build-models"), "--data-dir", str(tmp_path),
                           "--output-dir", str(tmp_path / "out")],
                          env={**os.environ, "GUIDELUBE_PYTHON": sys.executable},
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert proc.stderr.strip() == (f"build-models: {tmp_path}/table_5_1_current.csv not found "
                                   "(give --data-dir)")
