"""`fis convert` to .fis warns where GNU Octave's fuzzy-logic-toolkit (0.4.6) would refuse
the file: a gbellmf whose slope b is not an integer (MATLAB accepts it)."""

from __future__ import annotations

import json
from pathlib import Path

from guidelube.cli import main

MODELS = Path(__file__).resolve().parents[1] / "firmware_py" / "guidelube" / "models"


def test_convert_to_fis_warns_about_a_non_integral_bell_slope(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    out = tmp_path / "f.fis"
    assert main(["fis", "convert", str(MODELS / "friction_faithful.json"), str(out)]) == 0
    err = capsys.readouterr().err
    assert out.exists()
    assert err.startswith(f"guidelube: warning: {out}: GNU Octave's fuzzy-logic-toolkit (0.4.6) "
                          "refuses a gbellmf whose b is not an integer (MATLAB accepts it): "
                          "speed_rpm/mf1 (b = ")
    assert main(["fis", "convert", str(MODELS / "friction_faithful.json"),
                 str(tmp_path / "g.fis"), "--json"]) == 0
    captured = capsys.readouterr()
    assert "Octave" in json.loads(captured.out)["warnings"][0]


def test_convert_of_integral_bells_or_to_json_says_nothing(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    # the linear current default: one bell per input with b = 2 (the friction default's
    # power law has log inputs, which .fis cannot hold: tests/test_fis_transform.py)
    assert main(["fis", "convert", str(MODELS / "current_default.json"), str(tmp_path / "d.fis")]) == 0
    assert capsys.readouterr().err == ""
    assert main(["fis", "convert", str(tmp_path / "d.fis"), str(tmp_path / "d.json"),
                 "--role", "current"]) == 0
    assert capsys.readouterr().err == ""
