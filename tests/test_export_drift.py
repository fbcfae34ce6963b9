"""`guidelube export cuts` marks the windows of a model_drift warning's run (from its first
drifting cut to its clearing; an active warning open-ended) in a `model_drift` column, so
the process engineer can retrain on exactly those conditions."""

from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

from guidelube.state import StateStore

T0 = 1_800_000_000.0


def _cut(store: StateStore, k: int, speed: float) -> None:
    store.record_cut({
        "started_at": T0 + 600 * k, "ended_at": T0 + 600 * k + 40, "speed_rpm": speed,
        "doc_mm": 1.0, "feed_mm_rev": 0.25, "im_a": 2.0, "x_current_a": None,
        "spindle_current_a": None, "temperatures": {}, "mode": "smart", "since_lube_s": 60.0,
    })


def _export(db: Path, out: Path) -> list[dict[str, str]]:
    r = subprocess.run([sys.executable, "-m", "guidelube.cli", "export", "cuts", "--db", str(db),
                        str(out)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    return list(csv.DictReader(out.open()))


def test_export_marks_the_windows_of_a_cleared_and_of_an_active_drift_run(tmp_path: Path) -> None:
    db = tmp_path / "state.db"
    store = StateStore(db, machine="lathe-1")
    for k in range(12):
        # cuts 2-6 ran beyond the model's speeds; the warning rose at the 5th (cut 6)
        _cut(store, k, 1300.0 if 2 <= k <= 6 else 500.0)
    store.raise_alarm("model_drift", "5 cuts in a row the model does not cover", T0 + 600 * 6 + 40,
                      details={"run_started_at": T0 + 600 * 2, "cuts": 5})
    store.clear_alarm("model_drift", T0 + 600 * 8 + 40)  # cleared after cut 8
    # a second run, still active: open-ended
    store.raise_alarm("model_drift", "again", T0 + 600 * 10 + 40,
                      details={"run_started_at": T0 + 600 * 10})
    store.close()
    rows = _export(db, tmp_path / "cuts.csv")
    marked = [k for k, r in enumerate(rows) if r["model_drift"] == "1"]
    assert marked == [2, 3, 4, 5, 6, 7, 8, 10, 11]
    assert all(r["model_drift"] in ("0", "1") for r in rows)


def test_export_without_any_drift_marks_nothing(tmp_path: Path) -> None:
    db = tmp_path / "state.db"
    store = StateStore(db, machine="lathe-1")
    for k in range(3):
        _cut(store, k, 500.0)
    store.close()
    rows = _export(db, tmp_path / "cuts.csv")
    assert [r["model_drift"] for r in rows] == ["0", "0", "0"]
