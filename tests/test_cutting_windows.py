"""The cutting tracker's windows (controller/cutting.py): an IM is measured under one set
of cutting conditions. A cut that spans a job change (a late poll missed the pause between
two jobs' passes, or the job changed in the middle of a pass) is two windows, each with the
conditions it was cut under and its own IM."""

from __future__ import annotations

import pytest
from guidelube.controller.cutting import CuttingTracker

LIGHT = {"speed_rpm": 750.0, "doc_mm": 0.5, "feed_mm_rev": 0.25}
HEAVY = {"speed_rpm": 500.0, "doc_mm": 1.0, "feed_mm_rev": 0.25}


def _tracker() -> CuttingTracker:
    return CuttingTracker(detect_current_a=0.5, detect_min_s=2.0, spike_max_s=0.0)


def test_a_job_change_in_the_middle_of_a_cut_ends_the_window_under_the_old_conditions():
    t = _tracker()
    windows = []
    for i in range(10):  # 10 s of the light job at 2.0 A
        windows.append(t.update(float(i), 2.0, conditions=LIGHT))
    for i in range(10, 20):  # the heavy job, no pause seen: 3.5 A
        windows.append(t.update(float(i), 3.5, conditions=HEAVY))
    windows.append(t.update(20.0, 0.0, conditions=HEAVY))  # the cut ends
    got = [w for w in windows if w is not None]
    assert len(got) == 2
    assert got[0].conditions == LIGHT and got[0].im_a == pytest.approx(2.0)
    assert got[1].conditions == HEAVY and got[1].im_a == pytest.approx(3.5)
    assert got[0].ended_at < got[1].started_at


def test_an_unknown_condition_in_the_middle_of_a_cut_does_not_split_it():
    t = _tracker()
    unknown = dict(LIGHT, speed_rpm=None)
    out = [t.update(float(i), 2.0, conditions=LIGHT if i % 3 else unknown) for i in range(10)]
    out.append(t.update(10.0, 0.0, conditions=LIGHT))
    got = [w for w in out if w is not None]
    assert len(got) == 1 and got[0].conditions == LIGHT
    assert got[0].ended_at - got[0].started_at == pytest.approx(9.0)


def test_a_window_without_conditions_still_closes_as_before():
    t = _tracker()
    out = [t.update(float(i), 2.0) for i in range(5)] + [t.update(5.0, 0.1)]
    got = [w for w in out if w is not None]
    assert len(got) == 1 and got[0].conditions is None and got[0].im_a == pytest.approx(2.0)


def test_a_measured_speed_that_wanders_a_few_rpm_does_not_split_the_window():
    t = _tracker()
    out = [t.update(float(i), 2.0, conditions=dict(LIGHT, speed_rpm=750.0 + (i % 3) * 2.5))
           for i in range(10)]
    out.append(t.update(10.0, 0.0, conditions=LIGHT))
    got = [w for w in out if w is not None]
    assert len(got) == 1 and got[0].ended_at - got[0].started_at == pytest.approx(9.0)
