"""deploy/: the systemd unit passes `systemd-analyze verify`, the install script installs
into a temporary root and is undone by the uninstall script, the example config is valid."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from guidelube.config import load_config

REPO = Path(__file__).resolve().parent.parent
DEPLOY = REPO / "deploy"


def _sh(*args: str | Path, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([str(a) for a in args], capture_output=True, text=True, timeout=120,
                          **kw)


def _unit_settings() -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for line in (DEPLOY / "guidelube.service").read_text().splitlines():
        if "=" in line and not line.startswith("#"):
            k, v = line.split("=", 1)
            out.setdefault(k.strip(), []).append(v.strip())
    return out


def test_unit_is_a_notify_service_with_watchdog_restart_user_state_and_sandbox():
    s = _unit_settings()
    assert s["Type"] == ["notify"] and s["Restart"] == ["always"]
    assert int(s["WatchdogSec"][0]) > 0
    assert s["User"] == ["guidelube"] and s["StateDirectory"] == ["guidelube"]
    for key in ("NoNewPrivileges", "ProtectSystem", "ProtectHome", "PrivateTmp",
                "RestrictAddressFamilies", "SystemCallFilter", "CapabilityBoundingSet"):
        assert key in s
    assert s["ExecStart"][0].endswith("guidelube run --config /etc/guidelube/guidelube.toml")


def test_unit_keeps_a_runtime_directory_across_restarts_for_the_unwritten_marker():
    s = _unit_settings()  # a stop that lost changes may leave its marker there
    assert s["RuntimeDirectory"] == ["guidelube"]
    assert s["RuntimeDirectoryPreserve"] == ["yes"]


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="no systemd here")
def test_systemd_analyze_verify_accepts_the_unit(tmp_path):
    # verify checks that ExecStart exists: point it at this checkout's console script,
    # everything else is the shipped unit, directive for directive
    exe = Path(sys.executable).parent / "guidelube"
    assert exe.exists()
    text = (DEPLOY / "guidelube.service").read_text().replace(
        "/opt/guidelube/venv/bin/guidelube", str(exe))
    unit = tmp_path / "guidelube.service"
    unit.write_text(text)
    r = _sh("systemd-analyze", "verify", unit, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "guidelube.service" not in r.stderr, r.stderr  # no warning about our unit


def test_systemd_analyze_verify_rejects_a_broken_unit(tmp_path):
    if shutil.which("systemd-analyze") is None:
        pytest.skip("no systemd here")
    unit = tmp_path / "guidelube.service"
    unit.write_text("[Service]\nType=notify\nExecStart=relative/path\n")
    r = _sh("systemd-analyze", "verify", unit, cwd=tmp_path)
    assert r.returncode != 0  # the check above can fail


def test_install_into_a_temporary_root_then_uninstall_keeps_config_and_state(tmp_path):
    root = tmp_path / "root"
    r = _sh(DEPLOY / "install.sh", "--destdir", root, "--no-pip", "--python", sys.executable)
    assert r.returncode == 0, r.stderr
    unit = root / "etc/systemd/system/guidelube.service"
    conf = root / "etc/guidelube/guidelube.toml"
    assert unit.read_text() == (DEPLOY / "guidelube.service").read_text()
    assert (root / "opt/guidelube/venv/bin/python").exists()
    assert (root / "var/lib/guidelube").is_dir()
    assert load_config(conf).machine.machine_type == "okuma-lb15-ii"
    assert oct(conf.stat().st_mode & 0o777) == "0o640"
    # the installed config names the installed schema for editors
    assert conf.read_text().splitlines()[0] == "#:schema /opt/guidelube/config.schema.json"
    assert (root / "opt/guidelube/config.schema.json").read_text() == (
        DEPLOY.parent / "schemas" / "config.schema.json").read_text()
    # a second install keeps the edited config
    conf.write_text(conf.read_text().replace('machine_id = "lb15-01"', 'machine_id = "x-7"'))
    (root / "var/lib/guidelube/state.db").write_bytes(b"counters")
    r = _sh(DEPLOY / "install.sh", "--destdir", root, "--no-pip", "--python", sys.executable)
    assert r.returncode == 0 and "keeping the existing" in r.stdout
    assert 'machine_id = "x-7"' in conf.read_text()
    r = _sh(DEPLOY / "uninstall.sh", "--destdir", root)
    assert r.returncode == 0, r.stderr
    assert not unit.exists() and not (root / "opt/guidelube").exists()
    assert conf.exists() and (root / "var/lib/guidelube/state.db").exists()
    r = _sh(DEPLOY / "uninstall.sh", "--destdir", root, "--purge")
    assert r.returncode == 0, r.stderr
    left = [p for p in root.rglob("*") if p.is_file()]
    assert left == []


def test_install_refuses_unknown_options_and_non_root_without_destdir(tmp_path):
    r = _sh(DEPLOY / "install.sh", "--frobnicate")
    assert r.returncode == 2 and "unknown option --frobnicate" in r.stderr
    if os.geteuid() != 0:
        r = _sh(DEPLOY / "install.sh")
        assert r.returncode == 2 and "run as root" in r.stderr
    r = _sh(DEPLOY / "install.sh", "--purge", "--destdir", tmp_path)
    assert r.returncode == 2 and "--purge only goes with --uninstall" in r.stderr


def test_example_lathe_config_is_valid_and_uses_real_module_profiles():
    cfg = load_config(DEPLOY / "examples" / "lathe-lb15.toml")
    profiles = {d.profile for d in cfg.io.devices.values()}
    assert {"adam-6017", "adam-6018", "wago-750-352-lube"} <= profiles
    assert cfg.controller.mode == "shadow"
    # the faithful models swing between grid points; a plant runs the default ones
    assert (cfg.models.friction_z, cfg.models.current_z) == ("default", "default")
    # a plant leans towards oil where the model is unsure (benchmarks/RESULTS-margin.md)
    assert cfg.control.friction_margin == "auto"
    names = set(cfg.io.signals)
    s = cfg.controller.signals
    for role in (s.z_current, s.pump_relay, s.pressure_switch, s.low_level, *s.temperatures):
        assert role in names


def test_config_default_models_are_the_default_not_the_faithful_ones():
    from guidelube.config import Config

    models = Config().models
    assert (models.friction_z, models.current_z) == ("default", "default")


def _files_and_dirs(root: Path) -> list[Path]:
    return sorted(root.rglob("*")) if root.exists() else []


def test_a_password_file_becomes_a_credential_loaded_by_a_drop_in_that_survives_reinstall(tmp_path):
    root = tmp_path / "root"
    secret = tmp_path / "pw"
    secret.write_text("hunter2\n")
    args = ("--destdir", root, "--no-pip", "--python", sys.executable)
    r = _sh(DEPLOY / "install.sh", *args, "--mqtt-password-file", secret)
    assert r.returncode == 0, r.stderr
    cred = root / "etc/guidelube/mqtt-password"
    dropin = root / "etc/systemd/system/guidelube.service.d/credentials.conf"
    assert cred.read_text() == "hunter2\n" and oct(cred.stat().st_mode & 0o777) == "0o600"
    assert "LoadCredential=mqtt-password:/etc/guidelube/mqtt-password" in dropin.read_text()
    assert "password_credential" in r.stdout  # the example config does not name it yet
    # a reinstall replaces the unit but keeps the credential and its drop-in
    unit = root / "etc/systemd/system/guidelube.service"
    unit.write_text(unit.read_text() + "# edited\n")
    r = _sh(DEPLOY / "install.sh", *args)
    assert r.returncode == 0, r.stderr
    assert unit.read_text() == (DEPLOY / "guidelube.service").read_text()
    assert "LoadCredential=mqtt-password:" in dropin.read_text()
    assert cred.read_text() == "hunter2\n"
    if shutil.which("systemd-analyze") is not None:
        v = _sh("systemd-analyze", "verify", "--root", root, "guidelube.service", cwd=tmp_path)
        assert "credentials.conf" not in v.stderr, v.stderr
    # uninstall keeps them (they are config); --purge removes them
    assert _sh(DEPLOY / "uninstall.sh", "--destdir", root).returncode == 0
    assert dropin.exists() and cred.exists()
    assert _sh(DEPLOY / "uninstall.sh", "--destdir", root, "--purge").returncode == 0
    assert not dropin.exists() and not cred.exists()


def test_a_missing_password_file_is_refused_before_anything_is_made(tmp_path):
    root = tmp_path / "root"
    r = _sh(DEPLOY / "install.sh", "--destdir", root, "--no-pip", "--python", sys.executable,
            "--mqtt-password-file", tmp_path / "nope")
    assert r.returncode == 2 and r.stderr.startswith("install.sh: password file")
    assert _files_and_dirs(root) == []


def _unreachable_index(tmp_path: Path) -> dict[str, str]:
    env = dict(os.environ)
    # an index on loopback where nothing listens: pip fails at once, as offline
    env.update(PIP_INDEX_URL="http://127.0.0.1:9/simple", PIP_RETRIES="0", PIP_TIMEOUT="2",
               PIP_NO_CACHE_DIR="1", PIP_FIND_LINKS="", PIP_CONFIG_FILE=os.devnull)
    return env


def test_a_failed_install_leaves_nothing_behind_and_names_its_cause_in_one_line(tmp_path):
    root = tmp_path / "root"
    r = _sh(DEPLOY / "install.sh", "--destdir", root, "--python", sys.executable,
            env=_unreachable_index(tmp_path))
    assert r.returncode != 0
    ours = [line for line in r.stderr.splitlines() if line.startswith("install.sh:")]
    assert len(ours) == 1, r.stderr
    assert "package index" in ours[0], ours[0]
    assert "pip:" in r.stderr  # the tail of pip's log above it
    assert _files_and_dirs(root) == [], _files_and_dirs(root)


def test_a_failed_reinstall_keeps_the_working_install(tmp_path):
    root = tmp_path / "root"
    r = _sh(DEPLOY / "install.sh", "--destdir", root, "--no-pip", "--python", sys.executable)
    assert r.returncode == 0, r.stderr
    marker = root / "opt/guidelube/venv/marker"
    marker.write_text("the working venv")
    before = {p: p.read_bytes() for p in root.rglob("*") if p.is_file()}
    r = _sh(DEPLOY / "install.sh", "--destdir", root, "--python", sys.executable,
            env=_unreachable_index(tmp_path))
    assert r.returncode != 0
    after = {p: p.read_bytes() for p in root.rglob("*") if p.is_file()}
    assert after == before


def test_32_bit_arm_without_compilers_is_refused_in_one_line_before_any_change(tmp_path):
    fake = tmp_path / "python3"
    fake.write_text(
        "#!/bin/sh\n"
        'case "$*" in *platform.machine*) echo armv7l; exit 0;; esac\n'
        f'exec {sys.executable} "$@"\n')
    fake.chmod(0o755)
    root = tmp_path / "root"
    env = dict(os.environ, CC="/nonexistent/cc")
    r = _sh(DEPLOY / "install.sh", "--destdir", root, "--python", fake, env=env)
    assert r.returncode == 2
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "armv7l" in r.stderr and "build-essential" in r.stderr and "wheelhouse" in r.stderr
    assert _files_and_dirs(root) == []
