"""The decision as a value: `Decider.decide` over a `SignalView` and a `DecisionContext`,
with no loop, no bus and no clock, and without changing the supervisors it consults."""

from __future__ import annotations

from dataclasses import replace

import pytest
from controller_support import LEVELS, base_config
from guidelube.controller.decider import Decider, DecisionContext, conditions_key
from guidelube.controller.models import ModelSet
from guidelube.controller.supervisors import build_supervisors
from guidelube.signals import Quality, Reading, SignalView


@pytest.fixture
def parts(tmp_path):
    cfg = base_config(tmp_path)
    sup = build_supervisors(cfg, x_axis=False)
    return cfg, sup, Decider(cfg, sup.trust, sup.plausibility), ModelSet.load(cfg.models)


def view(z_quality: Quality = Quality.good, *, now: float = 100.0) -> SignalView:
    z = (Reading("z_current", 2.47, "A", Quality.good, now) if z_quality is Quality.good
         else Reading("z_current", None, "A", z_quality, now, "no reply"))
    return SignalView.judge({"z_current": z}, now=now, mono=now, stale_after_s=5.0)


def context(cond: tuple[float, float, float], im_a: float | None = None,
            **kw: object) -> DecisionContext:
    c = dict(zip(("speed_rpm", "doc_mm", "feed_mm_rev"), cond, strict=True))
    im = {"z": (im_a, conditions_key(c))} if im_a is not None else {}
    base = DecisionContext(mode="smart", mono=100.0, lubricate=True, lubricate_why="",
                           motion_unknown=False, moving_since=None, conditions=c,
                           last_conditions=None, im=im, over_temperature=None,
                           storage_error=None)
    return replace(base, **kw)  # type: ignore[arg-type]


def test_each_level_decides_with_its_inputs_sources_and_reasons(parts):
    _cfg, _sup, decider, models = parts
    levels = set()
    for cond in LEVELS:
        rec = decider.decide(view(), models, context(cond))
        assert rec.decision is not None and rec.decision.mode == "smart"
        levels.add(rec.decision.level)
        # no IM measured under these conditions: R = 1, the level's base PRI, and it says so
        assert rec.decision.pri_s == pytest.approx(rec.decision.base_pri_s)
        assert "z: IM not measured under these conditions yet: R = 1" in rec.reasons
        assert rec.inputs["conditions"]["speed_rpm"] == cond[0]
        assert rec.inputs["im_z_a"] == pytest.approx(rec.inputs["i_dry_z_a"])
        assert rec.sources == {"conditions": "job command", "im_z": "I_dry"}
        assert ("untrusted_inputs", None) in rec.alarms
    assert len(levels) >= 4  # the five conditions do not all fall in one level
    measured = decider.decide(view(), models, context(LEVELS[2], im_a=2.0))
    assert measured.sources["im_z"] == "last cut" and measured.inputs["im_z_a"] == 2.0
    assert measured.decision is not None
    # R = IM / I_dry, cut to two decimals
    r = 2.0 / measured.inputs["i_dry_z_a"]
    assert r - 0.01 < measured.decision.ratio <= r


def test_deciding_changes_no_supervisor_state_until_the_controller_commits_it(parts):
    _cfg, sup, decider, models = parts
    bad = decider.decide(view(Quality.timeout), models, context(LEVELS[0]))
    assert bad.decision is not None and bad.decision.mode == "ordinary"
    assert bad.trust is not None and "z_current timeout" in (bad.trust.result or "")
    assert ("untrusted_inputs", bad.trust.result) in bad.alarms
    assert sup.trust.fallback_reason is None  # judged, not committed
    again = decider.decide(view(Quality.timeout), models, context(LEVELS[0]))
    assert again == bad  # the same inputs, the same record
    sup.trust.commit(bad.trust)
    healthy = decider.decide(view(), models, context(LEVELS[0]))
    assert healthy.trust is not None and healthy.trust.result == "recovering (1/2 healthy)"
    assert healthy.decision is not None and healthy.decision.mode == "ordinary"


def test_an_idle_machine_and_late_conditions_skip_with_their_reason(parts):
    _cfg, _sup, decider, models = parts
    idle = decider.decide(view(), models, context(LEVELS[0], lubricate=False,
                                                  lubricate_why="machine idle"))
    assert idle.decision is None and idle.skip_reason == "machine idle"
    late = decider.decide(view(), models, context(LEVELS[0], moving_since=95.0,
                                                  conditions={"speed_rpm": None,
                                                              "doc_mm": None,
                                                              "feed_mm_rev": None}))
    assert late.decision is None and late.skip_reason == "waiting for the cutting conditions"


def test_an_implausible_im_is_an_alarm_and_the_makers_timer(parts):
    _cfg, _sup, decider, models = parts
    rec = decider.decide(view(), models, context(LEVELS[0], im_a=0.2))
    assert rec.decision is not None and rec.decision.mode == "ordinary"
    assert rec.sources["im_z"] == "last cut"
    [(code, message)] = [a for a in rec.alarms if a[0] == "implausible_current"]
    assert message is not None and "z: IM 0.20 A" in message


def test_shadow_mode_pumps_the_timer_and_records_the_smart_decision(parts):
    _cfg, _sup, decider, models = parts
    smart = decider.decide(view(), models, context(LEVELS[1], im_a=2.2))
    rec = decider.decide(view(), models, context(LEVELS[1], im_a=2.2, mode="shadow"))
    assert rec.decision is not None and rec.decision.mode == "ordinary"
    assert smart.decision is not None and rec.shadow == smart.decision.to_dict()
