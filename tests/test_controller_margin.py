"""The controller's decision with `[control] friction_margin` and a model's training domain:
the margin (numeric, or "auto" from the friction model's held-out residuals) raises a level
when F_dry is within it below a boundary, and the cycle record, its reasons and the lube
event say so; conditions outside a model's training domain are flagged extrapolated."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from controller_support import LEVELS, ScriptedMachine, base_config, write_models
from guidelube.clock import SimulatedClock
from guidelube.controller.loop import Controller
from guidelube.controller.models import ModelSet
from guidelube.fis import FisModel, load_fis, save_fis
from guidelube.mqtt.payloads import LubeEvent
from guidelube.state import StateStore

SMART_IM_A = [1.51, 1.78, 2.47, 2.58, 2.78]
QUANTILES = {"p50": 2.0, "p90": 6.0, "p95": 8.0, "max": 12.0}


def _friction_with(tmp_path: Path, *, validation: bool = True,
                   domain: list[tuple[float, float, float]] | None = None) -> Path:
    f, _ = write_models(tmp_path / "base")
    data = load_fis(f).content()
    if validation:
        data["validation"] = {"method": "grouped-cv", "folds": 6, "rows": 48, "mape_pct": 0.5,
                              "max_ape_pct": 2.0, "rmse": 3.0, "residual_quantiles": QUANTILES}
    if domain is not None:
        data["training_domain"] = {"inputs": ["speed_rpm", "doc_mm", "feed_mm_rev"],
                                   "points": [list(p) for p in domain]}
    out = tmp_path / "friction_v.json"
    save_fis(FisModel.model_validate(data), out)
    return out


class Rig:
    def __init__(self, tmp_path: Path, friction: Path, **sections):
        sections.setdefault("models", {})["friction_z"] = str(friction)
        self.cfg = base_config(tmp_path, **sections)
        self.clock = SimulatedClock(1_800_000_000.0)
        self.io = ScriptedMachine(self.clock)
        self.store = StateStore(self.cfg.state.db_path, machine="m1")
        self.ctl = Controller(self.cfg, self.io, self.clock, self.store,
                              ModelSet.load(self.cfg.models), mode="smart")
        self.ctl.start()

    def job(self, level: int) -> None:
        s, d, f = LEVELS[level - 1]
        assert self.ctl.handle_command("job", {"speed_rpm": s, "doc_mm": d,
                                               "feed_mm_rev": f})["ok"]
        self.io.im_a = SMART_IM_A[level - 1]

    def run_for(self, seconds: float) -> None:
        end = self.clock.time() + seconds
        while self.clock.time() < end:
            self.ctl.step()
            self.clock.advance(self.cfg.controller.poll_period_s)

    def completed(self) -> list[dict]:
        return [c for c in reversed(self.store.cycles(limit=1000)) if c["status"] == "completed"]

    def lube_events(self) -> list[dict]:
        return [json.loads(p) for (p,) in self.store.conn.execute(
            "SELECT payload FROM outbox WHERE kind = 'lube' ORDER BY row_id")]

    def close(self) -> None:
        self.ctl.close()


@pytest.fixture
def rig(tmp_path):
    made = []

    def make(friction: Path, **sections) -> Rig:
        r = Rig(tmp_path, friction, **sections)
        made.append(r)
        return r

    yield make
    for r in made:
        r.close()


def test_auto_margin_raises_level_2_to_3_and_the_record_and_event_say_so(rig, tmp_path):
    # level 2 of the source: F_dry 526.2 N, within p90 = 6 N of the 530 N boundary
    r = rig(_friction_with(tmp_path), control={"friction_margin": "auto",
                                               "friction_margin_quantile": "p90"})
    r.job(2)
    r.run_for(3 * 340)
    last = r.completed()[-1]
    assert last["level"] == 3 and last["pri_s"] == 20.0  # IM 1.78 >= I_dry 1.55: R = 1
    record = r.store.cycle(last["cycle_no"])
    assert record["inputs"]["unmargined_level"] == 2
    assert record["inputs"]["margin_raised"] is True
    assert record["inputs"]["friction_margin_n"] == 6.0
    assert any("friction margin 6 N (auto: p90 of the model's held-out residuals): level 3 "
               "instead of 2" in why for why in record["reasons"])
    event = r.lube_events()[-1]
    assert (event["level"], event["unmargined_level"], event["margin_raised"]) == (3, 2, True)
    assert event["friction_margin_n"] == 6.0
    LubeEvent.model_validate(event)


def test_margin_leaves_a_level_far_from_its_boundaries_alone(rig, tmp_path):
    # level 3: F_dry 541.8 N, 3.2 N below 545: a 2 N margin does not reach the boundary
    r = rig(_friction_with(tmp_path), control={"friction_margin": 2.0})
    r.job(3)
    r.run_for(3 * 340)
    event = r.lube_events()[-1]
    assert event["level"] == 3 and event["margin_raised"] is False
    assert not any("friction margin" in why for why in event["reasons"])


def test_auto_margin_with_a_model_without_validation_says_there_is_no_margin(rig, tmp_path):
    r = rig(_friction_with(tmp_path, validation=False), control={"friction_margin": "auto"})
    r.job(2)
    r.run_for(3 * 340)
    last = r.completed()[-1]
    assert last["level"] == 2
    record = r.store.cycle(last["cycle_no"])
    assert any("friction_z carries no validation residuals: no margin" in why
               for why in record["reasons"])


def test_conditions_outside_the_training_domain_are_flagged_extrapolated(rig, tmp_path):
    trained = [LEVELS[0], LEVELS[1], LEVELS[3], LEVELS[4]]  # not level 3's conditions
    r = rig(_friction_with(tmp_path, domain=trained))
    r.job(3)
    r.run_for(3 * 340)
    last = r.completed()[-1]
    assert last["mode"] == "smart" and last["level"] == 3  # flagged, still decided
    record = r.store.cycle(last["cycle_no"])
    assert record["inputs"]["extrapolated"] == ["friction_z"]
    assert any("friction_z: outside the model's training domain (extrapolated)" in why
               for why in record["reasons"])
    event = r.lube_events()[-1]
    assert event["extrapolated"] == ["friction_z"]
    LubeEvent.model_validate(event)
    r.job(2)  # trained conditions: no flag
    r.run_for(3 * 340)
    event = r.lube_events()[-1]
    assert event.get("extrapolated", []) == []


def test_a_job_outside_the_training_domain_is_warned_about_as_such(rig, tmp_path):
    trained = [LEVELS[0], LEVELS[1], LEVELS[3], LEVELS[4]]
    r = rig(_friction_with(tmp_path, domain=trained))
    s, d, f = LEVELS[2]
    reply = r.ctl.handle_command("job", {"speed_rpm": s, "doc_mm": d, "feed_mm_rev": f})
    assert reply["ok"]
    assert reply["warnings"] == [
        "friction_z: outside the model's training domain: the prediction is extrapolated"]
    s, d, f = LEVELS[1]
    reply = r.ctl.handle_command("job", {"speed_rpm": s, "doc_mm": d, "feed_mm_rev": f})
    assert reply["warnings"] == []


def test_a_sustained_run_of_r_pinned_at_one_raises_model_drift_and_export_marks_it(rig, tmp_path):
    # level 2 of the source: IM 1.78 A at I_dry 1.55 A, R pinned at 1, cut after cut
    r = rig(_friction_with(tmp_path), control={"friction_margin": 2.0},
            supervision={"model_drift_cuts": 5})
    r.job(2)
    r.run_for(12 * 340)
    cuts = r.store.cuts()
    assert len(cuts) >= 5
    active = {a["code"]: a for a in r.store.active_alarms()}
    assert "model_drift" in active
    details = active["model_drift"]["details"]
    assert details["ratio_pinned"] >= 5 and details["outside_domain"] == 0
    assert details["run_started_at"] == cuts[0]["started_at"]
    assert details["conditions"]["speed_rpm"] == [LEVELS[1][0], LEVELS[1][0]]
    assert "with IM >= I_dry (R pinned at 1)" in active["model_drift"]["message"]
    # the oil is still the control law's: the warning changes no decision
    assert r.completed()[-1]["level"] == 2


def test_cuts_with_oil_on_the_guideway_raise_no_model_drift(rig, tmp_path):
    # level 4: IM 2.58 A at I_dry 2.62 A (R 0.98), inside the model's grid
    r = rig(_friction_with(tmp_path), control={"friction_margin": 2.0},
            supervision={"model_drift_cuts": 5})
    r.job(4)
    r.run_for(12 * 340)
    assert len(r.store.cuts()) >= 5
    assert "model_drift" not in {a["code"] for a in r.store.active_alarms()}


def test_model_drift_is_not_watched_by_default(rig, tmp_path):
    r = rig(_friction_with(tmp_path), control={"friction_margin": 2.0})
    r.job(2)
    r.run_for(12 * 340)
    assert len(r.store.cuts()) >= 5
    assert "model_drift" not in {a["code"] for a in r.store.active_alarms()}
