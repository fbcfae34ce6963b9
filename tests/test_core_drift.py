"""The pure model-drift detector (guidelube.core.drift): a sustained run of cuts outside the
friction model's domain, or with R pinned at 1, raises once with the conditions seen; a
single odd cut does not; ordinary cuts clear it; unknown currents never count as a pin."""

from __future__ import annotations

import math

import pytest
from guidelube.core.drift import CutSeen, DriftDetector, DriftLimits


def cut(speed: float = 500.0, *, im: float = 2.0, i_dry: float = 2.5,
        in_domain: bool = True, at: float | None = None) -> CutSeen:
    return CutSeen({"speed_rpm": speed, "doc_mm": 1.0}, im, i_dry, in_domain, at)


def test_five_cuts_outside_the_domain_raise_once_with_the_conditions_seen() -> None:
    det = DriftDetector()
    verdicts = [det.observe(cut(1100.0 + 50 * k, in_domain=False, at=1000.0 + 60 * k))
                for k in range(7)]
    assert [v.action for v in verdicts] == ["none"] * 4 + ["raise", "active", "active"]
    assert all(v.marked for v in verdicts)
    raised = verdicts[4]
    assert raised.cuts == 5 and raised.outside_domain == 5 and raised.ratio_pinned == 0
    assert raised.conditions["speed_rpm"] == (1100.0, 1300.0)
    assert raised.run_started_at == 1000.0
    assert raised.details() == {"cuts": 5, "outside_domain": 5, "ratio_pinned": 0,
                                "run_started_at": 1000.0,
                                "conditions": {"speed_rpm": [1100.0, 1300.0],
                                               "doc_mm": [1.0, 1.0]}}
    assert raised.reason == ("5 cuts in a row the model does not cover: 5 outside the friction "
                             "model's domain; conditions seen: speed_rpm 1100..1300, doc_mm 1..1")


def test_a_run_of_r_pinned_at_one_raises_and_says_so() -> None:
    det = DriftDetector(DriftLimits(sustained_cuts=3))
    out = [det.observe(cut(im=2.6 + 0.1 * k, i_dry=2.5)) for k in range(3)]
    assert out[-1].action == "raise" and out[-1].ratio_pinned == 3
    assert "3 with IM >= I_dry (R pinned at 1)" in out[-1].reason
    # IM exactly I_dry is pinned too (R = 1)
    assert cut(im=2.5, i_dry=2.5).ratio_pinned


def test_an_ordinary_cut_breaks_a_run_before_it_is_sustained() -> None:
    det = DriftDetector()
    seq = [False, False, False, False, True, False, False, False, False]
    actions = [det.observe(cut(in_domain=ok)).action for ok in seq]
    assert "raise" not in actions and not det.active


def test_ordinary_cuts_clear_the_warning_after_clear_cuts_in_a_row() -> None:
    det = DriftDetector(DriftLimits(sustained_cuts=2, clear_cuts=3))
    for _ in range(2):
        det.observe(cut(in_domain=False))
    assert det.active
    actions = [det.observe(cut()).action for _ in range(2)]
    assert actions == ["active", "active"] and det.active
    # a drifting cut while calming down restarts the count
    assert det.observe(cut(in_domain=False)).action == "active"
    actions = [det.observe(cut()).action for _ in range(3)]
    assert actions == ["active", "active", "clear"] and not det.active
    # and a new run has to be sustained again
    assert det.observe(cut(in_domain=False)).action == "none"


@pytest.mark.parametrize("im,i_dry", [(math.nan, 2.5), (2.6, math.nan), (math.inf, math.inf)])
def test_unknown_currents_never_count_as_r_pinned(im: float, i_dry: float) -> None:
    assert not cut(im=im, i_dry=i_dry).ratio_pinned


def test_limits_below_one_are_refused() -> None:
    with pytest.raises(ValueError, match="must be >= 1"):
        DriftLimits(sustained_cuts=0)
