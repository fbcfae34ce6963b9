"""Every packaged profile against its manual's table, transcribed independently
(guidelube_tools/sim/manuals.py: addresses as the manuals print them, 40001 / 0x1000, never
computed from a profile). A profile that moves a block, miscounts its channels or flips a
word order the manual states fails here, naming the block and the manual's row."""

from __future__ import annotations

import copy

import pytest
from guidelube.io.profiles import available_profiles, load_profile

pytest.importorskip("guidelube_tools.sim.manuals")
from guidelube_tools.sim.manuals import (  # noqa: E402
    PROFILE_ROWS,
    disagreements,
    manual_for,
    pdu_address,
)


def test_every_packaged_profile_has_its_manual_table() -> None:
    for pid in available_profiles():
        profile = load_profile(pid)
        assert manual_for(profile.vendor, profile.model) is not None, pid
        assert pid in PROFILE_ROWS, pid


@pytest.mark.parametrize("pid", sorted(PROFILE_ROWS))
def test_the_profile_agrees_with_its_manuals_table(pid: str) -> None:
    profile = load_profile(pid)
    manual = manual_for(profile.vendor, profile.model)
    assert manual is not None
    assert disagreements(profile, manual, PROFILE_ROWS[pid]) == []


def test_printed_references_read_as_the_modicon_convention() -> None:
    assert pdu_address(40001) == ("holding_register", 0)
    assert pdu_address(30061) == ("input_register", 60)
    assert pdu_address(10001) == ("discrete_input", 0)
    assert pdu_address(121) == ("coil", 120)
    assert pdu_address("0x1003") == ("holding_register", 4099)


def _edited(pid: str, edit: object) -> object:
    data = copy.deepcopy(load_profile(pid).model_dump())
    edit(data)  # type: ignore[operator]
    from guidelube.io.profiles import DeviceProfile

    return DeviceProfile.model_validate(data)


@pytest.mark.parametrize(("pid", "edit", "says"), [
    ("adam-6018", lambda d: d["groups"]["tc"].update(address=1),
     "adam-6018 group tc: holding_register 1, but the manual's 40001 (AI Value) is "
     "holding_register 0"),
    ("moxa-e1240", lambda d: d["groups"]["ai"].update(word_order="CDAB"),
     "moxa-e1240 group ai: word order CDAB, the manual says ABCD"),
    ("moxa-e1240", lambda d: d["groups"]["ai"]["status"].update(address=61),
     "moxa-e1240 group ai status: input_register 61, but the manual's 30061"),
    ("wago-750-352-lube", lambda d: d["watchdog"].update(trigger_address=4103),
     "wago-750-352-lube watchdog trigger: holding_register 4103, but the manual's 0x1003 "
     "(Watchdog-Trigger, WD_TRIGGER) is holding_register 4099"),
    ("adam-6060", lambda d: d["groups"]["relay"].update(count=5),
     "adam-6060 group relay: 5 channels, the manual has 6"),
])
def test_a_profile_that_disagrees_with_its_manual_fails_naming_the_block_and_row(
    pid: str, edit: object, says: str
) -> None:
    profile = _edited(pid, edit)
    manual = manual_for(profile.vendor, profile.model)  # type: ignore[attr-defined]
    assert manual is not None
    found = disagreements(profile, manual, PROFILE_ROWS[pid])
    assert any(says in f for f in found), found
