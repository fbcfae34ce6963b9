"""The plant's loop: cutting windows recorded by the box -> `guidelube export cuts` ->
`guidelube train` -> `guidelube fis check`. Rows without cutting conditions are skipped
and counted, exported currents are labelled as measured with lubrication, and the trainer
refuses them as a dry-current target unless told."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest
from guidelube.state import StateStore

pytest.importorskip("guidelube_tools.anfis.trainer")

FILM = 0.92  # lubricated / dry current ratio of the simulated guideways


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "guidelube.cli", *args],
                          capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def box_db(tmp_path_factory, source_data_dir) -> tuple[Path, int, int]:
    """A box database with one cutting window per condition of the source's grid (IM the
    dry current x FILM, as measured with oil) and three windows without conditions."""
    db = tmp_path_factory.mktemp("box") / "state.db"
    store = StateStore(db, machine="lathe-1")
    t = 1_800_000_000.0
    with open(source_data_dir / "table_5_1_current.csv") as fh:
        rows = list(csv.DictReader(fh))
    for k, row in enumerate(rows):
        store.record_cut({
            "started_at": t + 600 * k, "ended_at": t + 600 * k + 40,
            "speed_rpm": float(row["speed_rpm"]), "doc_mm": float(row["doc_mm"]),
            "feed_mm_rev": float(row["feed_mm_rev"]),
            "im_a": round(float(row["IZ_A"]) * FILM, 3),
            "x_current_a": round(float(row["IX_A"]) * FILM, 3), "spindle_current_a": 8.0,
            "temperatures": {"temp_ta": 24.0}, "mode": "smart", "since_lube_s": 120.0,
        })
        if k % 16 == 5:  # the PLC did not say what was cut
            store.record_cut({
                "started_at": t + 600 * k + 300, "ended_at": t + 600 * k + 330,
                "speed_rpm": None, "doc_mm": None, "feed_mm_rev": None, "im_a": 2.0,
                "x_current_a": None, "spindle_current_a": None, "temperatures": {},
                "mode": "smart", "since_lube_s": 40.0,
            })
    store.close()
    return db, len(rows), 3


@pytest.fixture(scope="module")
def source_data_dir() -> Path:
    return Path(__file__).resolve().parents[1] / "tools" / "guidelube_tools" / "sim" / "data"


@pytest.fixture(scope="module")
def exported(box_db, tmp_path_factory) -> tuple[Path, subprocess.CompletedProcess[str]]:
    db, _, _ = box_db
    out = tmp_path_factory.mktemp("export") / "cuts.csv"
    return out, _cli("export", "cuts", "--db", str(db), str(out))


def test_export_skips_windows_without_conditions_and_says_how_many(box_db, exported):
    _, n_good, n_blank = box_db
    out, r = exported
    assert r.returncode == 0, r.stderr
    rows = list(csv.DictReader(out.open()))
    assert len(rows) == n_good
    assert all(r["speed_rpm"] and r["doc_mm"] and r["feed_mm_rev"] for r in rows)
    assert r.stderr.strip() == (f"{n_good} cutting windows written to {out}; {n_blank} skipped "
                                "(no cutting conditions)")


def test_exported_currents_are_labelled_as_measured_with_lubrication(exported):
    out, _ = exported
    header = out.read_text().splitlines()[0].split(",")
    assert "IZ_lubricated_A" in header and "IX_lubricated_A" in header
    assert "IZ_A" not in header and "IX_A" not in header


def test_export_dry_labels_a_dry_running_campaign_as_the_dry_current(box_db, tmp_path):
    db, n_good, _ = box_db
    r = _cli("export", "cuts", "--db", str(db), "--dry", "-")
    assert r.returncode == 0, r.stderr
    header = r.stdout.splitlines()[0].split(",")
    assert "IZ_A" in header and "IX_A" in header and "IZ_lubricated_A" not in header
    assert len(r.stdout.strip().splitlines()) == n_good + 1
    assert r.stderr.strip() == f"{n_good} cutting windows written; 3 skipped (no cutting conditions)"


def test_train_refuses_a_lubricated_current_as_dry_target(exported, tmp_path):
    out, _ = exported
    model = tmp_path / "current.json"
    r = _cli("train", "--data", str(out), "--inputs", "speed_rpm,doc_mm,feed_mm_rev",
             "--target", "IZ_lubricated_A", "--output", str(model), "--no-progress")
    assert r.returncode == 2 and not model.exists()
    assert r.stderr.strip() == (
        "guidelube: --target IZ_lubricated_A: this current was measured with lubrication; the "
        "current model predicts the dry current (I_dry) that R = IM / I_dry compares it with. "
        "Record a dry-running campaign (docs/trainer.md), or give --allow-lubricated")


def test_export_train_check_loop_end_to_end_with_allow_lubricated(box_db, exported, tmp_path):
    out, _ = exported
    _, n_good, _ = box_db
    model = tmp_path / "current.json"
    r = _cli("train", "--data", str(out), "--inputs", "speed_rpm,doc_mm,feed_mm_rev",
             "--target", "IZ_lubricated_A", "--allow-lubricated", "--output", str(model),
             # a fixed set-up keeps the loop cheap: the selection is tested elsewhere
             "--mfs", "2,2,2", "--mf-type", "gaussmf", "--order", "0", "--ridge", "1e-4",
             "--epochs", "3", "--folds", "2", "--no-progress", "--json")
    assert r.returncode == 0, r.stderr
    result = json.loads(r.stdout)
    assert any("lubricated" in n for n in result["notes"])
    from guidelube.fis import load_fis

    fis = load_fis(model)
    assert fis.role == "current" and fis.provenance.options["lubricated_target"] is True
    check = _cli("fis", "check", str(model), "--data", str(out), "--target", "IZ_lubricated_A",
                 "--json")
    assert check.returncode == 0, check.stderr
    report = json.loads(check.stdout)
    assert report["span"]["ok"] is True
    # grouped CV picks a linear regression for these currents (issue 11): 6.3 % on its rows
    assert report["rows"] == n_good and report["mape_pct"] < 8


def test_fis_check_refuses_a_dry_current_model_against_lubricated_currents(exported, tmp_path):
    """`fis check` on a dry-current model (the shipped one) with --target IZ_lubricated_A
    passed with a 30 % MAPE and no word; it refuses as `train` does, and with
    --allow-lubricated measures with a warning."""
    from guidelube.fis import load_fis

    out, _ = exported
    dry = Path(__file__).resolve().parents[1] / "firmware_py/guidelube/models/current_default.json"
    assert load_fis(dry).role == "current"
    refused = _cli("fis", "check", str(dry), "--data", str(out), "--target", "IZ_lubricated_A")
    assert refused.returncode == 2 and refused.stdout == ""
    assert refused.stderr.count("\n") == 1 and "measured with lubrication" in refused.stderr
    assert "--allow-lubricated" in refused.stderr
    allowed = _cli("fis", "check", str(dry), "--data", str(out), "--target", "IZ_lubricated_A",
                   "--allow-lubricated", "--json")
    assert allowed.returncode == 0, allowed.stderr
    assert "warning" in allowed.stderr and "different quantities" in allowed.stderr
    assert json.loads(allowed.stdout)["rows"] > 0
