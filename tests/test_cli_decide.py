"""`guidelube decide` and `config check` through the console script."""

from __future__ import annotations

import csv
import json
import subprocess
import sys

import pytest


def guidelube(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "guidelube.cli", *args],
                          capture_output=True, text=True)


def test_decide_json_for_each_source_level(source_data):
    with open(source_data / "table_6_levels.csv") as fh:
        for row in csv.DictReader(fh):
            res = guidelube("decide", "--friction", row["F_dry_N"], "--current",
                            row["smart_IM_A"], "--dry-current", row["I_dry_A"], "--json")
            assert res.returncode == 0, res.stderr
            out = json.loads(res.stdout)
            assert {"level", "base_pri_s", "ratio", "pri_s", "oil_ml"} <= out.keys()
            assert out["pri_s"] == float(row["smart_pri_s"])
            assert out["oil_ml"] == pytest.approx(float(row["smart_oil_ml"]))
            assert out["ratio"] == float(row["ratio_R"])


def test_decide_ordinary_prints_30s_54ml():
    out = json.loads(guidelube("decide", "--ordinary", "--json").stdout)
    assert (out["pri_s"], out["oil_ml"], out["level"]) == (30.0, 54.0, None)


def test_decide_bad_value_is_one_line_nonzero():
    res = guidelube("decide", "--friction", "500", "--current", "2", "--dry-current", "0")
    assert res.returncode == 2 and res.stdout == ""
    assert res.stderr.strip() == "guidelube: dry_current_a = 0.0: must be > 0"


def test_decide_missing_option_names_it():
    res = guidelube("decide", "--friction", "500")
    assert res.returncode == 2
    assert "--current, --dry-current" in res.stderr


def test_config_check_names_file_section_key_value_and_bound(tmp_path):
    p = tmp_path / "config.toml"
    p.write_text("[control]\npause_s = 90000\n")
    res = guidelube("config", "check", str(p))
    assert res.returncode == 2
    assert res.stderr.strip() == "guidelube: config.toml [control] pause_s = 90000: must be <= 86400"


def test_config_check_unknown_key_and_bad_toml(tmp_path):
    p = tmp_path / "config.toml"
    p.write_text("[control]\npause_secs = 300\n")
    res = guidelube("config", "check", str(p))
    assert res.stderr.strip() == "guidelube: config.toml [control] pause_secs: unknown key"
    p.write_text("[control\n")
    res = guidelube("config", "check", str(p))
    assert res.returncode == 2 and "config.toml: not valid TOML" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1


def test_config_check_accepts_defaults(tmp_path):
    p = tmp_path / "config.toml"
    p.write_text("[control]\npause_s = 300\n")
    res = guidelube("config", "check", str(p))
    assert res.returncode == 0 and "ok" in res.stdout


def test_every_command_has_help():
    from guidelube.cli import build_parser, command_names

    names = command_names(build_parser())
    assert {"decide", "friction", "config"} <= set(names)
    for name in names:
        res = guidelube(name, "--help")
        assert res.returncode == 0, (name, res.stderr)
        assert "usage:" in res.stdout


def test_a_misspelt_option_shows_the_commands_own_usage_not_the_top_level():
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "guidelube.cli", "decide", "--frction", "520"],
                       capture_output=True, text=True)
    assert r.returncode == 2
    assert "usage: guidelube decide" in r.stderr
    assert "guidelube decide: error: unrecognized arguments: --frction 520" in r.stderr
    r = subprocess.run([sys.executable, "-m", "guidelube.cli", "fleet", "status", "--bogus"],
                       capture_output=True, text=True)
    assert "guidelube fleet status: error: unrecognized arguments: --bogus" in r.stderr


def test_run_registers_only_its_own_command_but_its_errors_and_help_are_as_before():
    # `guidelube run ...` builds a parser of the run module only (the controller's start-up)
    r = guidelube("run", "--confg", "x.toml")
    assert r.returncode == 2
    assert "usage: guidelube run" in r.stderr
    assert "guidelube run: error: the following arguments are required: --config" in r.stderr
    r = guidelube("run", "--config", "x.toml", "--bogus")
    assert "guidelube run: error: unrecognized arguments: --bogus" in r.stderr
    # a top-level option before the command: the whole tree, as before
    r = guidelube("-h", "run")
    assert r.returncode == 0
    for name in ("decide", "config", "fis", "io", "run", "status", "export"):
        assert f"    {name} " in r.stdout, name
