"""Issue 21: the safety rules that hold for faults nobody named, each tested as a rule (its
docs/controller.md section "Safety rules"), outside the control loop:

- One coil, one role: outputs compared by where they land (endpoint, unit, function,
  address), at `config check` and at run time; `min_off_s` below every pause.
- A model is plausible or it is not used: a target span required (output.range or the
  training domain), with a width, and a friction model reaching two configured levels;
  refused at load (the controller's slots), on roll-out and by `fis verify`.
- Nothing at start is fatal: a state file that cannot be opened, read or written gives an
  in-memory store that says why, a damaged one is moved aside (kept).
"""

from __future__ import annotations

import json
import os
import random
import subprocess
import sys
from datetime import UTC, datetime, timedelta
from pathlib import Path

import pytest
from controller_support import deep_update, sim_controller_data, toml_dumps
from guidelube.config import parse_config
from guidelube.config.roles import check_controller, landing, same_coil
from guidelube.errors import ConfigError

GUIDELUBE = Path(sys.executable).parent / "guidelube"
EXAMPLES = Path(__file__).resolve().parent.parent / "deploy" / "examples"
MODELS = Path(__file__).resolve().parent.parent / "firmware_py" / "guidelube" / "models"


# -- one coil, one role ----------------------------------------------------------------------
def _data(tmp_path: Path, **sections):
    data = sim_controller_data(tmp_path, 5020)
    deep_update(data, sections)
    return data


# three ways to reach the pump relay's coil (WAGO node, unit 3, coil 0) under another name
SAME_COIL = {
    "second signal on the relay channel": (
        {"io": {"signals": {"lamp": {"device": "pump", "group": "relay", "channel": 0}}}},
        "lamp"),
    "raw coil on the same address": (
        {"io": {"signals": {"lamp": {"device": "pump", "function": "coil", "address": 0,
                                     "data_type": "bool"}}}},
        "lamp"),
    "the same module through a second bus to the same host and port": (
        {"io": {"buses": {"again": {"type": "tcp", "host": "localhost", "port": 5020}},
                "devices": {"pump2": {"bus": "again", "device_id": 3,
                                      "profile": "wago-750-352-lube"}},
                "signals": {"lamp": {"device": "pump2", "group": "relay", "channel": 0}}}},
        "lamp"),
}


@pytest.mark.parametrize("way", sorted(SAME_COIL))
def test_an_alarm_output_on_the_pump_relay_coil_reached_another_way_is_refused(
        tmp_path, way):
    extra, name = SAME_COIL[way]
    data = _data(tmp_path, **extra, controller={"signals": {"alarm_output": name}})
    cfg = parse_config(data, "c.toml")
    assert same_coil(cfg, name, "pump_relay")
    with pytest.raises(ConfigError, match=(
            r'c\.toml \[controller\.signals\] alarm_output = "lamp": lands on the pump '
            r"relay's coil \(127\.0\.0\.1:5020 unit 3 coil 0, signal pump_relay\): one "
            r"coil, one role")):
        check_controller(cfg, "c.toml")


def test_config_check_refuses_a_second_role_on_the_pump_coil_with_rc_nonzero(tmp_path):
    extra, name = SAME_COIL["raw coil on the same address"]
    path = tmp_path / "c.toml"
    path.write_text(toml_dumps(_data(tmp_path, **extra,
                                     controller={"signals": {"alarm_output": name}})))
    r = subprocess.run([str(GUIDELUBE), "config", "check", str(path)], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode != 0
    assert "lands on the pump relay's coil" in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_a_switch_role_reading_the_pump_coil_by_another_name_is_refused(tmp_path):
    extra, name = SAME_COIL["raw coil on the same address"]
    cfg = parse_config(_data(tmp_path, **extra,
                             controller={"signals": {"pressure_switch": name}}), "c.toml")
    with pytest.raises(ConfigError, match=r"pressure_switch = \"lamp\": lands on the "
                       r"pump_relay coil"):
        check_controller(cfg, "c.toml")


def test_neighbouring_channels_and_other_units_are_other_coils(tmp_path):
    cfg = parse_config(_data(tmp_path), "c.toml")
    assert not same_coil(cfg, "alarm_output", "pump_relay")  # channel 1, not 0
    assert landing(cfg, "pump_relay")[3:] == (3, "coil", 0)
    assert landing(cfg, "alarm_output")[3:] == (3, "coil", 1)
    check_controller(cfg, "c.toml")
    for example in sorted(EXAMPLES.glob("*.toml")):  # the shipped configs still pass
        from guidelube.config import load_config

        check_controller(load_config(example), example.name)


@pytest.mark.parametrize(("control", "where"), [
    ({"pause_s": 60.0}, "[control] pause_s = 60"),
    ({"ordinary_off_s": 90.0}, "[control] ordinary_off_s = 90"),
])
def test_min_off_at_or_above_a_pause_is_refused(control, where):
    with pytest.raises(ConfigError) as exc:
        parse_config({"pump": {"min_off_s": 90.0}, "control": control}, "c.toml")
    assert (f"c.toml: [pump] min_off_s = 90: must be below every pause ({where})"
            in str(exc.value))
    parse_config({"pump": {"min_off_s": 59.0}, "control": {"pause_s": 60.0}}, "c.toml")


# -- a model is plausible or it is not used --------------------------------------------------
def _constant_friction(tmp_path: Path, value_n: float = 1.0, **output) -> Path:
    """The finding's model: a friction model that predicts `value_n` everywhere."""
    from controller_support import SOURCE_DATA, grid_model
    from guidelube.fis import FisModel, save_fis

    data = grid_model(SOURCE_DATA / "table_4_6_friction.csv", "FKZ_N", "friction", "F_dry_N")
    data["rules"]["consequents"] = [[value_n] for _ in data["rules"]["consequents"]]
    data["output"] = {"name": "F_dry_N", "unit": "N", **output}
    path = tmp_path / f"constant-{value_n:g}.json"
    save_fis(FisModel.model_validate(data), path)
    return path


@pytest.mark.parametrize(("output", "why"), [
    ({}, "no output.range"),
    ({"range": [480.0, 600.0]}, "leaves the training targets' span"),
])
def test_an_implausible_friction_model_is_refused_by_fis_check(tmp_path, output, why):
    path = _constant_friction(tmp_path, **output)
    r = subprocess.run([str(GUIDELUBE), "fis", "check", str(path)], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 1 and why in r.stderr, r.stderr


def test_a_friction_model_in_one_level_everywhere_is_not_loaded_by_the_controller(tmp_path):
    from guidelube.config.controller import ModelsConfig
    from guidelube.controller.models import ModelSet

    # 560 N +-: inside its own span everywhere, but every cut is level 5
    path = _constant_friction(tmp_path, 565.0, range=[561.0, 570.0])
    models = ModelSet.load(ModelsConfig(friction_z=str(path), current_z="default"))
    assert "friction_z" not in models.predictors
    err = models.errors["friction_z"]
    assert str(path) in err and "not plausible" in err and "all fall in level 5" in err
    # the configured levels are what it must span: with one boundary inside its output it
    # tells two cuts apart
    varied = _constant_friction(tmp_path, 1.0, range=[0.5, 1.5])
    models = ModelSet.load(ModelsConfig(friction_z=str(varied), current_z="default"),
                           friction_levels_n=(0.9, 2.0, 3.0, 4.0))
    assert "friction_z" not in models.predictors  # constant: all level 2 still
    assert "level 2" in models.errors["friction_z"]


def test_a_model_without_range_gets_its_span_from_its_training_domain():
    from guidelube.fis import load_fis
    from guidelube.fis.plausible import plausibility_problem

    data = json.loads((MODELS / "friction_default.json").read_text())
    assert data.get("training_domain")
    data["output"].pop("range")
    data.pop("identity", None)
    from guidelube.fis import FisModel

    assert plausibility_problem(FisModel.model_validate(data)) is None
    # one newton everywhere (a first-order consequent's constant is its last term)
    data["rules"]["consequents"] = [[0.0] * (len(c) - 1) + [1.0]
                                    for c in data["rules"]["consequents"]]
    problem = plausibility_problem(FisModel.model_validate(data))
    assert problem is not None and "training_domain" in problem and "no width" in problem
    for name in ("friction_default", "current_default", "current_faithful"):
        assert plausibility_problem(load_fis(MODELS / f"{name}.json")) is None, name


def test_the_shipped_and_example_models_still_load():
    from guidelube.config import load_config
    from guidelube.config.controller import ModelsConfig
    from guidelube.controller.models import ModelSet

    for spec in ("default", "faithful"):
        models = ModelSet.load(ModelsConfig(friction_z=spec, current_z=spec))
        assert not models.errors, (spec, models.errors)
    for example in sorted(EXAMPLES.glob("*.toml")):
        cfg = load_config(example)
        models = ModelSet.load(cfg.models, example.parent,
                               friction_levels_n=cfg.control.friction_levels_n)
        assert not models.errors, (example.name, models.errors)


def _envelope(tmp_path: Path, model: Path) -> tuple[Path, Path]:
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
    from guidelube.signing import sign_envelope

    key = Ed25519PrivateKey.generate()
    now = datetime.now(UTC)
    env = sign_envelope(model.read_bytes(), key, model_id="flat-1n", role="friction",
                        axis="z", version=2, machine_type="okuma-lb15-ii", created=now,
                        expires=now + timedelta(days=1))
    e = tmp_path / "flat.envelope.json"
    e.write_text(json.dumps(env))
    pub = tmp_path / "trust.pem"
    pub.write_bytes(key.public_key().public_bytes(
        serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo))
    return e, pub


def test_fis_verify_refuses_a_signed_model_that_predicts_one_newton_everywhere(tmp_path):
    envelope, pub = _envelope(tmp_path, _constant_friction(tmp_path))
    r = subprocess.run([str(GUIDELUBE), "fis", "verify", str(envelope), "--trust", str(pub)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode != 0, r.stdout
    assert "flat-1n" in r.stderr and "not plausible" in r.stderr, r.stderr


def test_roll_out_refuses_a_friction_model_that_does_not_span_the_configured_levels(tmp_path):
    from guidelube.rollout import check_fis_model
    from guidelube.signing import EnvelopeRejected, Manifest, sha256_hex

    body = _constant_friction(tmp_path, 565.0, range=[561.0, 570.0]).read_bytes()
    now = datetime.now(UTC)
    manifest = Manifest.model_validate(dict(
        model_id="level5", role="friction", axis="z", version=3, machine_type="lathe",
        created=now, expires=now + timedelta(days=1), sha256=sha256_hex(body)))
    with pytest.raises(EnvelopeRejected, match=r"model level5 v3 is not plausible: .*level 5"):
        check_fis_model(body, manifest)
    with pytest.raises(EnvelopeRejected, match="not plausible"):
        check_fis_model(body, manifest, friction_levels_n=(515.0, 530.0, 545.0, 560.0))


# -- nothing at start is fatal: storage ------------------------------------------------------
def _real_db(path: Path) -> None:
    from guidelube.state import StateStore

    s = StateStore(path)
    s.raise_alarm("x", "y", 1.0)
    for k in range(200):
        s.record_cut({"started_at": k, "ended_at": k + 1.0, "speed_rpm": 500.0, "doc_mm": 1.0,
                      "feed_mm_rev": 0.25, "im_a": 2.5, "x_current_a": None,
                      "spindle_current_a": None, "temperatures": {}, "mode": "smart",
                      "since_lube_s": 1.0})
    s.conn.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    s.close()


def _garbage(path: Path) -> None:
    path.write_bytes(random.Random(7).randbytes(64 * 1024))


def _truncated(path: Path) -> None:
    _real_db(path)
    size = path.stat().st_size
    with path.open("r+b") as f:
        f.truncate(size // 2)


@pytest.mark.parametrize("damage", [_garbage, _truncated], ids=["garbage", "truncated"])
def test_a_damaged_state_file_is_moved_aside_and_the_store_runs_in_memory(tmp_path, damage):
    from guidelube.state import open_for_controller

    db = tmp_path / "state.db"
    damage(db)
    before = db.read_bytes()
    store = open_for_controller(db, machine="lathe-1", at=1_800_000_000.0)
    try:
        assert store.start_problem is not None and store.write_error == store.start_problem
        assert "moved aside to state.db.damaged-" in store.start_problem
        aside = [p for p in tmp_path.glob("state.db.damaged-*")
                 if not p.name.endswith(("-wal", "-shm"))]
        assert len(aside) == 1 and aside[0].read_bytes() == before  # kept as it was
        assert not db.exists()  # the next start begins a new file
        # a working store: records, alarms, counters in memory; never flushed to a file
        assert store.raise_alarm("storage_error", "x", 1.0)
        assert "storage_error" in store.active_codes()
        assert store.flush() is False
    finally:
        store.close()
    fresh = open_for_controller(db)
    try:
        assert fresh.start_problem is None
    finally:
        fresh.close()


def test_a_state_directory_that_cannot_be_created_gives_an_in_memory_store(tmp_path):
    from guidelube.state import open_for_controller

    blocker = tmp_path / "var"
    blocker.write_text("a file where the state directory should be")
    store = open_for_controller(blocker / "lib" / "state.db")
    try:
        assert store.start_problem is not None
        assert "cannot open state database" in store.start_problem
        assert "in-memory" in store.start_problem
        assert store.shared_path.startswith("file:") and "mode=memory" in store.shared_path
        # the MQTT link's outbox reaches the same in-memory database
        from guidelube.state.outbox import Outbox

        store.raise_alarm("storage_error", "x", 1.0)
        box = Outbox(store.shared_path)
        try:
            assert [r.kind for r in box.pending()] == ["alarm"]
        finally:
            box.close()
    finally:
        store.close()


def test_a_read_only_state_directory_gives_an_in_memory_store(tmp_path):
    from guidelube.state import open_for_controller

    d = tmp_path / "lib"
    d.mkdir()
    _real_db(d / "state.db")
    mounted = False
    if os.geteuid() == 0:
        # as root a chmod does not stop writes: a read-only bind mount, as an SD card's
        # remount after an error
        r = subprocess.run(["mount", "--bind", "-o", "ro", str(d), str(d)],
                           capture_output=True, text=True)
        if r.returncode != 0:
            pytest.skip(f"cannot remount read-only here: {r.stderr.strip()}")
        mounted = True
    else:
        d.chmod(0o555)
        (d / "state.db").chmod(0o444)
    try:
        store = open_for_controller(d / "state.db")
        try:
            assert store.start_problem is not None, "a read-only directory was writable"
            assert "in-memory" in store.start_problem
            assert "moved aside" not in store.start_problem
        finally:
            store.close()
        assert (d / "state.db").exists()
    finally:
        if mounted:
            subprocess.run(["umount", "-l", str(d)], capture_output=True)
        else:
            d.chmod(0o755)


def test_a_full_disk_at_start_gives_an_in_memory_store(tmp_path):
    """A full disk at start: a small tmpfs holding the state file, filled to the last
    byte (root only; skipped where mounting is not allowed)."""
    from guidelube.state import StateStore, open_for_controller

    d = tmp_path / "small"
    d.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(d)],
                       capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a small filesystem here: {r.stderr.strip()}")
    try:
        db = d / "state.db"
        s = StateStore(db)
        s.close()
        for name in ("state.db-wal", "state.db-shm"):
            (d / name).unlink(missing_ok=True)
        try:
            with (d / "filler").open("wb") as f:  # every byte left
                while True:
                    f.write(b"\0" * 4096)
                    f.flush()
        except OSError:
            pass
        store = open_for_controller(db)
        try:
            assert store.start_problem is not None, "a full disk was written"
            assert "in-memory" in store.start_problem
        finally:
            store.close()
        assert db.exists() and not list(d.glob("state.db.damaged-*"))
    finally:
        subprocess.run(["umount", "-l", str(d)], capture_output=True)


# -- the start's integrity check comes after the first poll -----------------------------------
def _damaged_deep(path: Path) -> None:
    """A state file damaged in pages only the cutting windows use (a bad SD card block):
    every query of the start works, only a check of every page finds it."""
    from guidelube.state import StateStore

    s = StateStore(path)
    s.conn.execute("PRAGMA synchronous=OFF")  # a test's set-up: 2000 commits, no fsync
    for k in range(2000):
        t = 1_799_999_000.0 + k / 10  # recent: the start's pruning keeps them
        s.record_cut({"started_at": t, "ended_at": t + 0.05, "speed_rpm": 500.0, "doc_mm": 1.0,
                      "feed_mm_rev": 0.25, "im_a": 2.5, "x_current_a": None,
                      "spindle_current_a": None, "temperatures": {}, "mode": "smart",
                      "since_lube_s": 1.0})
    s.conn.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    s.close()
    size = path.stat().st_size
    with path.open("r+b") as f:
        f.seek(size - 3 * 4096)
        f.write(random.Random(3).randbytes(2 * 4096))


def _controller_on(store, tmp_path):
    from controller_support import ScriptedMachine, base_config
    from guidelube.clock import SimulatedClock
    from guidelube.controller.loop import Controller
    from guidelube.controller.models import ModelSet

    cfg = base_config(tmp_path, controller={"mode": "ordinary", "poll_period_s": 1.0})
    clock = SimulatedClock(1_800_000_000.0)
    io = ScriptedMachine(clock)
    ctl = Controller(cfg, io, clock, store, ModelSet.load(cfg.models))
    return ctl, io, clock


def test_the_start_integrity_check_runs_after_the_first_poll_and_alarms_a_damaged_file(
        tmp_path):
    # PRAGMA quick_check reads every page: ~1.4 s on a year's database, and it ran inside
    # the store's open, before READY and the first poll. Deferred, a file damaged where no
    # start query reaches opens, is polled at once, and is storage_error (alarm output ON,
    # the timer) when the check that follows the first poll finds it; the next start moves
    # it aside
    from guidelube.state import open_for_controller

    db = tmp_path / "state.db"
    _damaged_deep(db)
    store = open_for_controller(db, machine="lathe-1", defer_check=True)
    assert store.start_problem is None and store.integrity == "deferred"
    ctl, io, clock = _controller_on(store, tmp_path)
    seen: list[str] = []
    read_all = io.read_all
    io.read_all = lambda: (seen.append(store.integrity), read_all())[1]
    try:
        ctl.start()
        ctl.step()  # the first poll: before the check
        assert seen == ["deferred"]
        assert store.wait_integrity(30.0) == "damaged"
        clock.advance(1.0)
        ctl.step()
        assert "storage_error" in store.active_codes()
        assert "quick_check" in (store.write_error or "")
        assert io.coils["alarm_output"] is True
    finally:
        ctl.close()
    assert (tmp_path / "state.db.check-failed").exists()
    again = open_for_controller(db, machine="lathe-1", defer_check=True)
    try:  # checked at once at the next start: moved aside, a new file begins
        assert again.start_problem is not None and "moved aside" in again.start_problem
        assert not (tmp_path / "state.db.check-failed").exists()
    finally:
        again.close()


def test_a_sound_state_file_passes_the_deferred_check_and_raises_nothing(tmp_path):
    from guidelube.state import open_for_controller

    db = tmp_path / "state.db"
    _real_db(db)
    store = open_for_controller(db, machine="lathe-1", defer_check=True)
    ctl, io, clock = _controller_on(store, tmp_path)
    try:
        ctl.start()
        ctl.step()
        assert store.wait_integrity(30.0) == "ok"
        clock.advance(1.0)
        ctl.step()
        assert store.write_error is None and "storage_error" not in store.active_codes()
    finally:
        ctl.close()
    assert not (tmp_path / "state.db.check-failed").exists()
