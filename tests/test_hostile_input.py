"""Issue 10: every hostile input found at commit 5585310, each refused as a bounded, typed,
one-line error, and none of them stops the box. Each test of a case the issue found failed
on that commit; two more pin what already held there (MQTT 3.1.1 retained commands at
subscribe, the one refusal type's subclasses are checked as a whole).

The hostile files live in tests/fuzz/corpus/ (the fuzzing suite replays all of them); the
tests here say what each one must do: which message, that the controller keeps running on
the timer, that nothing unauthenticated reaches the outbox.
"""

from __future__ import annotations

import base64
import json
import re
import subprocess
import sys
import time
import tracemalloc
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import pytest
from controller_support import ScriptedMachine, base_config, sim_controller_data, toml_dumps
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
from guidelube.cli import main
from guidelube.clock import SimulatedClock
from guidelube.config import ConfigError, load_config
from guidelube.controller.api import Command
from guidelube.controller.loop import Controller
from guidelube.controller.models import ModelSet
from guidelube.errors import InputRefused
from guidelube.fis import FisFileError, load_fis, parse_fis_bytes
from guidelube.mqtt.commands import CommandRefused, parse_command
from guidelube.rollout import Rollout, check_fis_model
from guidelube.signing import EnvelopeRejected, Manifest, TrustStore, sign_envelope
from guidelube.state import StateStore

CORPUS = Path(__file__).resolve().parent / "fuzz" / "corpus"
FIS = CORPUS / "fis"


def cli(capsys: Any, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def one_line_refusal(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "internal error" not in err and "Traceback" not in err, err
    return lines[0]


# -- 1. model files that crashed the tools and the controller --------------------------------

NUMERIC = [
    ("gauss-sigma-1e200.json", r"params\[0\]: 1e\+200 is beyond the limit of \+-1e\+09"),
    ("gauss-sigma-1e-200.json", r"gaussmf sigma must be >= 1e-09, got 1e-200"),
    ("gauss-centre-1e308.json", r"params\[1\]: 1e\+308 is beyond the limit"),
    ("gauss2-sigma-1e-200.json", r"gauss2mf sigma1 and sigma2 must be >= 1e-09"),
    ("gauss-sigma-1e-200.fis", r"\[Input1\] MF1: gaussmf sigma must be >= 1e-09"),
]


@pytest.mark.parametrize("name,message", NUMERIC, ids=[n for n, _ in NUMERIC])
def test_gauss_parameters_that_overflowed_are_refused_by_fis_check(capsys, name, message):
    code, _, err = cli(capsys, "fis", "check", str(FIS / name))
    assert code == 2
    assert re.search(message, one_line_refusal(err)), err


def test_membership_functions_compute_safely_for_any_parameters():
    # the scalar path a direct caller (the trainer) uses: never an exception
    from guidelube.fis.membership import membership, membership_scalar

    for mf, params in (("gaussmf", (1e200, 0.0)), ("gaussmf", (1e-200, 0.0)),
                       ("gaussmf", (1.0, 1e308)), ("gauss2mf", (1e-200, 0.0, 1e-200, 1.0))):
        for x in (-1e308, 0.0, 0.5, 1e308):
            y = membership_scalar(mf, params, x)
            assert 0.0 <= y <= 1.0
        assert ((0 <= membership(mf, params, [-1e308, 0.0, 1e308])) <= 1).all()


def test_100k_nested_arrays_are_refused_before_the_decoder_recurses(tmp_path, capsys):
    path = tmp_path / "deep.json"
    path.write_text("[" * 100_000 + "]" * 100_000)
    code, _, err = cli(capsys, "fis", "check", str(path))
    assert code == 2
    assert "nested deeper than 32 levels" in one_line_refusal(err)


def test_900_deep_provenance_is_refused_with_its_place(capsys):
    code, _, err = cli(capsys, "fis", "check", str(FIS / "provenance-900-deep.json"))
    assert code == 2 and "nested deeper than 32 levels" in one_line_refusal(err)


HOSTILE_FOR_THE_CONTROLLER = [
    "gauss-sigma-1e200.json", "gauss-sigma-1e-200.json", "gauss-centre-1e308.json",
    "gauss2-sigma-1e-200.json", "provenance-900-deep.json", "nested-arrays-5000.json",
]


@pytest.mark.parametrize("name", HOSTILE_FOR_THE_CONTROLLER)
def test_controller_with_a_hostile_friction_model_runs_on_the_timer_with_model_invalid(
    tmp_path, name
):
    cfg = base_config(tmp_path, models={"friction_z": str(FIS / name)})
    models = ModelSet.load(cfg.models)
    assert "friction_z" in models.errors and "friction_z" not in models.predictors
    clock = SimulatedClock(1_800_000_000.0)
    store = StateStore(cfg.state.db_path, machine="m1")
    ctl = Controller(cfg, ScriptedMachine(clock), clock, store, models, mode="smart")
    ctl.start()
    try:
        ctl.handle_command("job", {"speed_rpm": 500.0, "doc_mm": 1.0, "feed_mm_rev": 0.25})
        for _ in range(700):
            ctl.step()
            clock.advance(1.0)
        assert "model_invalid" in store.active_codes()
        done = [c for c in store.cycles(limit=100) if c["status"] == "completed"]
        assert done and all(c["mode"] == "ordinary" for c in done)
    finally:
        ctl.close()


def test_guidelube_run_with_a_hostile_model_keeps_lubricating_on_the_timer(tmp_path):
    pytest.importorskip("guidelube_tools.sim.server")
    from guidelube.clock import ScaledClock
    from guidelube.config import parse_config
    from guidelube_tools.sim.schedule import default_schedule
    from guidelube_tools.sim.server import SimServer

    speed, origin = 100.0, time.time()
    clock = ScaledClock(speed, origin)
    data = sim_controller_data(tmp_path, 1, models={
        "friction_z": str(FIS / "gauss-sigma-1e-200.json")})
    sim = SimServer(parse_config(data).io, clock=clock, schedule=default_schedule(job_s=600.0))
    sim.start()
    try:
        data["io"]["buses"]["sim"]["port"] = sim.port
        cfg = tmp_path / "lathe.toml"
        cfg.write_text(toml_dumps(data))
        proc = subprocess.run(
            [sys.executable, "-m", "guidelube.cli", "run", "--config", str(cfg), "--speed",
             str(speed), "--clock-origin", repr(origin), "--duration", "700"],
            capture_output=True, text=True, timeout=90)
    finally:
        sim.stop()
    assert proc.returncode == 0, proc.stderr[-2000:]
    status = subprocess.run(
        [sys.executable, "-m", "guidelube.cli", "status", "--config", str(cfg), "--json"],
        capture_output=True, text=True, timeout=30)
    doc = json.loads(status.stdout)
    assert "model_invalid" in {a["code"] for a in doc["active_alarms"]}
    done = [c for c in doc["last_cycles"] if c["status"] == "completed"]
    assert done and all(c["mode"] == "ordinary" for c in done)


# -- signed updates carrying hostile models ---------------------------------------------------

def _envelope(key: Any, body: bytes, version: int = 2, **kw: Any) -> dict[str, Any]:
    now = datetime.now(UTC)
    fields = dict(model_id="m", role="friction", axis="z", version=version,
                  machine_type="okuma-lb15-ii", created=now, expires=now + timedelta(days=3))
    fields.update(kw)
    return sign_envelope(body, key, **fields)


def _controller_with_rollout(tmp_path: Path) -> tuple[Controller, StateStore, Any, Any]:
    key = Ed25519PrivateKey.generate()
    clock = SimulatedClock(datetime.now(UTC).timestamp())
    cfg = base_config(tmp_path)
    rollout = Rollout(tmp_path / "rollout", TrustStore.of(key.public_key()),
                      machine_type="okuma-lb15-ii", trial_cycles=2, time=clock.time)
    store = StateStore(cfg.state.db_path, machine="m1")
    ctl = Controller(cfg, ScriptedMachine(clock), clock, store, ModelSet.load(cfg.models),
                     rollout=rollout)
    ctl.start()
    return ctl, store, key, clock


def _rollout_events(store: StateStore) -> list[dict[str, Any]]:
    return [json.loads(p) for (p,) in store.conn.execute(
        "SELECT payload FROM outbox WHERE kind = 'rollout' ORDER BY row_id")]


@pytest.mark.parametrize("name", ["gauss-sigma-1e-200.json", "gauss-centre-1e308.json",
                                  "provenance-900-deep.json", "mf-param-string.json"])
def test_signed_update_with_a_hostile_model_is_answered_and_the_loop_goes_on(tmp_path, name):
    ctl, store, key, clock = _controller_with_rollout(tmp_path)
    replies: list[dict[str, Any]] = []
    try:
        env = _envelope(key, (FIS / name).read_bytes())
        ctl.commands.put(Command("fis-update", {"envelope": env}, replies.append))
        ctl.step()
        clock.advance(1.0)
        ctl.step()
        assert len(replies) == 1 and replies[0]["ok"] is False
        assert "(schema)" in replies[0]["error"]
        (event,) = _rollout_events(store)
        assert event["action"] == "rejected" and event["reason"] == "schema"
        assert event["slot"] == "friction_z" and event["version"] == 2  # signed: believed
        assert len(event["detail"]) <= 300
    finally:
        ctl.close()


def test_roll_out_sanity_check_of_an_8_input_model_is_bounded_in_memory():
    body = (FIS / "inputs-8-costly-sanity-check.json").read_bytes()
    manifest = Manifest(model_id="w", version=1, role="friction", axis="z", machine_type="t",
                        sha256="0" * 64, created="2026-01-01T00:00:00Z",
                        expires="2027-01-01T00:00:00Z")
    tracemalloc.start()
    try:
        # every check runs over it within bounded memory; it has no output.range, so the
        # last one (guidelube.fis.plausible: a model needs a target span) refuses it
        with pytest.raises(EnvelopeRejected, match="not plausible: no output.range"):
            check_fis_model(body, manifest)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 64 * 1024 * 1024, f"peak {peak / 1e6:.0f} MB"  # was 1.1 GB at 5585310


def test_model_beyond_the_input_limit_is_refused_with_the_limit(capsys):
    code, _, err = cli(capsys, "fis", "check", str(FIS / "inputs-11.json"))
    assert code == 2 and "inputs: 11 inputs, the limit is 8" in one_line_refusal(err)


# -- 2. unbounded cost: counts and sizes are refused before anything is built -----------------

@pytest.mark.parametrize("name,message", [
    ("grid-20x20x20.json", "rules: 8000 rules, the limit is 4096"),
    ("rules-4097-explicit.json", "rules: 4097 rules, the limit is 4096"),
    ("mfs-1000-one-input.json", "inputs[0].mfs: 1000 MFs, the limit is 32"),
])
def test_rule_and_mf_counts_beyond_the_limits_are_refused_by_fis_check(capsys, name, message):
    code, _, err = cli(capsys, "fis", "check", str(FIS / name))
    assert code == 2 and message in one_line_refusal(err)


def test_100k_explicit_rules_and_a_50_cubed_grid_are_refused_unbuilt(tmp_path):
    base = json.loads((FIS / "inputs-8-costly-sanity-check.json").read_text())
    rules = dict(base, rules=[{"antecedent": [1] * 8, "consequent": [1.0]}] * 100_000)
    with pytest.raises(FisFileError, match="100000 rules, the limit is 4096"):
        from guidelube.fis.io import model_from_data

        model_from_data(rules, "r.json")
    grid = dict(base, inputs=base["inputs"][:3],
                rules={"grid": True, "consequents": [[1.0]] * 125_000})
    with pytest.raises(FisFileError, match="125000 rules, the limit is 4096"):
        model_from_data(grid, "g.json")


def test_20k_mfs_are_refused_by_count_and_the_name_check_is_linear():
    from guidelube.fis.io import model_from_data

    base = json.loads((FIS / "mfs-1000-one-input.json").read_text())
    base["inputs"][0]["mfs"] = base["inputs"][0]["mfs"] * 20
    with pytest.raises(FisFileError, match="20000 MFs, the limit is 32"):
        model_from_data(base, "m.json")


def test_a_200_mb_model_file_is_refused_unread(tmp_path, capsys):
    big = tmp_path / "big.json"
    with big.open("wb") as fh:  # sparse: costs no disk
        fh.truncate(200 * 1024 * 1024)
    tracemalloc.start()
    try:
        with pytest.raises(FisFileError, match="larger than the limit of 1048576 bytes"):
            load_fis(big)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 8 * 1024 * 1024
    code, _, err = cli(capsys, "fis", "eval", str(big), "1", "2", "3")
    assert code == 2 and "larger than the limit" in one_line_refusal(err)


# -- 3. loose types and values ----------------------------------------------------------------

@pytest.mark.parametrize("name,message", [
    ("mf-param-string.json", "params[1]: Input should be a valid number, got '125'"),
    ("mf-param-true.json", "params[0]: Input should be a valid number, got True"),
    ("gbell-b-zero.json", "gbellmf slope b must be > 0, got 0"),
    ("gbell-b-negative.json", "gbellmf slope b must be > 0, got -2"),
    ("format-version-true.json", "format_version: Input should be a valid integer, got True"),
])
def test_loose_mf_parameters_are_refused(name, message):
    with pytest.raises(FisFileError) as info:
        load_fis(FIS / name)
    assert message in str(info.value)


def test_fis_eval_never_prints_inf_nor_emits_infinity(capsys):
    path = FIS / "consequents-1e308-inf-output.json"
    for extra in ((), ("--json",)):
        code, out, err = cli(capsys, "fis", "eval", str(path), "500", "1", "0.3", *extra)
        assert code == 2 and out == ""
        assert "1e+308 is beyond the limit" in one_line_refusal(err)


# -- 4. MQTT ----------------------------------------------------------------------------------

def test_duplicate_keys_in_a_command_are_refused():
    with pytest.raises(CommandRefused, match="duplicate key 'mode'"):
        parse_command("mode", (CORPUS / "commands" / "mode--duplicate-keys.json").read_bytes(),
                      machine="m1", max_bytes=4096)


def test_retained_command_published_while_connected_is_refused_on_mqtt5(tmp_path):
    from guidelube.config.mqtt import MqttConfig
    from guidelube.mqtt.link import MqttLink
    from mqtt_helpers import Broker, Subscriber, publish_once

    base = "guidelube/v1/s1/m1"
    broker = Broker(tmp_path / "broker")
    broker.start()
    calls: list[str] = []

    class Handler:
        def handle_command(self, name: str, args: dict[str, Any]) -> dict[str, Any]:
            calls.append(name)
            return {}

    link = MqttLink(MqttConfig(host="127.0.0.1", port=broker.port, reconnect_min_s=0.05,
                               reconnect_max_s=0.2),
                    site="s1", machine="m1", outbox_path=tmp_path / "o.db", handler=Handler())
    sub = Subscriber(broker.port, [f"{base}/reply/#", f"{base}/state"]).start()
    try:
        link.start()
        sub.wait_for(lambda ms: any(m.topic.endswith("/state") for m in ms))  # subscribed
        publish_once(broker.port, f"{base}/cmd/mode", b'{"mode": "ordinary"}', retain=True)
        sub.wait_for(lambda ms: any(m.topic.endswith("/reply/mode") for m in ms))
        publish_once(broker.port, f"{base}/cmd/mode", b"", retain=True)  # clear it
        reply = sub.on("/reply/mode")[0].json()
    finally:
        link.close()
        sub.stop()
        broker.stop()
    assert reply["ok"] is False and "retained" in reply["error"]
    assert calls == []


def test_retained_command_stored_before_an_mqtt311_box_connects_is_refused(tmp_path):
    # 3.1.1 has no retain-as-published: the flag is seen on what the broker's store delivers
    # at subscribe, and that is refused (docs/mqtt.md says what remains on 3.1.1)
    from guidelube.config.mqtt import MqttConfig
    from guidelube.mqtt.link import MqttLink
    from mqtt_helpers import Broker, Subscriber, publish_once

    base = "guidelube/v1/s1/m3"
    broker = Broker(tmp_path / "broker")
    broker.start()
    calls: list[str] = []

    class Handler:
        def handle_command(self, name: str, args: dict[str, Any]) -> dict[str, Any]:
            calls.append(name)
            return {}

    publish_once(broker.port, f"{base}/cmd/mode", b'{"mode": "ordinary"}', retain=True)
    sub = Subscriber(broker.port, [f"{base}/reply/#"]).start()
    link = MqttLink(MqttConfig(host="127.0.0.1", port=broker.port, protocol="3.1.1",
                               reconnect_min_s=0.05, reconnect_max_s=0.2),
                    site="s1", machine="m3", outbox_path=tmp_path / "o.db", handler=Handler())
    try:
        link.start()
        sub.wait_for(lambda ms: any(m.topic.endswith("/reply/mode") for m in ms))
        reply = sub.on("/reply/mode")[0].json()
    finally:
        link.close()
        sub.stop()
        publish_once(broker.port, f"{base}/cmd/mode", b"", retain=True)
        broker.stop()
    assert reply["ok"] is False and "retained" in reply["error"]
    assert calls == []


def test_unsigned_update_with_a_300kb_role_leaves_only_a_bounded_reason(tmp_path):
    ctl, store, key, clock = _controller_with_rollout(tmp_path)
    replies: list[dict[str, Any]] = []
    try:
        env = {"format": "guidelube-fis-envelope", "format_version": 1,
               "manifest": {"role": "r" * 300_000, "axis": "z", "version": 2**60,
                            "model_id": "x" * 300_000},
               "model_b64": base64.b64encode(b"{}").decode()}
        ctl.commands.put(Command("fis-update", {"envelope": env}, replies.append))
        ctl.step()
        (event,) = _rollout_events(store)
        assert event["action"] == "rejected" and event["reason"] == "no_signature"
        assert event["slot"] == "unknown"
        assert "version" not in event and "model_id" not in event
        stored = b"".join(bytes(p) if isinstance(p, bytes) else p.encode() for (p,) in
                          store.conn.execute("SELECT payload FROM outbox"))
        assert b"rrrrrrrrrr" not in stored and str(2**60).encode() not in stored
        assert len(replies) == 1 and replies[0]["ok"] is False
        assert len(replies[0]["error"]) <= 300
    finally:
        ctl.close()


def test_unsigned_envelope_detail_is_bounded_and_printable():
    env = json.loads((CORPUS / "envelopes" / "key-id-huge.json").read_text())
    from guidelube.signing import verify_envelope

    with pytest.raises(EnvelopeRejected) as info:
        verify_envelope(env, TrustStore.of(Ed25519PrivateKey.generate().public_key()),
                        machine_type=None, now=time.time())
    assert info.value.reason == "unknown_key" and len(info.value.detail) <= 300
    assert info.value.manifest is None


# -- 5. messages ------------------------------------------------------------------------------

def test_corrupt_state_database_is_one_line_naming_the_file(tmp_path, capsys):
    db = tmp_path / "state.db"
    store = StateStore(db)
    with store.transaction() as c:
        for i in range(300):
            c.execute("INSERT INTO cycles (cycle_no, started_at, status, mode, run_mode, "
                      "base_pri_s, ratio, pri_s, inputs, reasons) VALUES (?,?,?,?,?,?,?,?,?,?)",
                      (i, float(i), "completed", "smart", "smart", 30.0, 1.0, 30.0,
                       json.dumps({"x": "y" * 300}), "[]"))
    store.close()
    data = bytearray(db.read_bytes())
    for page in range(10, 20):  # pages of the cycles table, not read when opening
        data[page * 4096:(page + 1) * 4096] = b"\x42" * 4096
    db.write_bytes(bytes(data))
    for suffix in ("-wal", "-shm"):
        Path(f"{db}{suffix}").unlink(missing_ok=True)
    code, _, err = cli(capsys, "status", "--db", str(db))
    assert code == 2
    line = one_line_refusal(err)
    assert str(db) in line and "malformed" in line


@pytest.mark.parametrize("text,message", [
    ("[pump]\nmax_on_s = nan\n", "c.toml [pump] max_on_s = nan: must be a finite number"),
    ("[control]\npause_s = inf\n", "c.toml [control] pause_s = inf: must be a finite number"),
])
def test_nan_and_inf_in_the_config_say_they_must_be_finite(tmp_path, text, message):
    path = tmp_path / "c.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert str(info.value) == message


def test_a_utf8_bom_in_the_config_is_accepted(tmp_path):
    path = tmp_path / "c.toml"
    path.write_bytes((CORPUS / "config" / "bom.toml").read_bytes())
    assert load_config(path).pump.max_on_s == 120


def test_every_refusal_type_is_the_one_refusal_type():
    for exc_type in (FisFileError, CommandRefused, EnvelopeRejected, ConfigError):
        assert issubclass(exc_type, InputRefused)
    from guidelube.io.codec import CodecError
    from guidelube.safejson import JsonRefused

    assert issubclass(CodecError, InputRefused) and issubclass(JsonRefused, InputRefused)


def test_parse_fis_bytes_refuses_a_bom_and_duplicate_keys_by_name():
    with pytest.raises(FisFileError, match="byte order mark"):
        parse_fis_bytes((FIS / "bom.json").read_bytes(), "b.json")
    with pytest.raises(FisFileError, match="duplicate key 'format'"):
        parse_fis_bytes((FIS / "duplicate-key.json").read_bytes(), "d.json")


def test_a_damaged_rollout_state_runs_the_box_on_the_config_models_with_an_alarm(tmp_path):
    from guidelube.commands.run import ROLLOUT_ALARM, start_rollout
    from guidelube.signing import generate_keypair

    generate_keypair(tmp_path / "trust", "fleet")
    (tmp_path / "trust" / "fleet.key").unlink()
    (tmp_path / "rollout").mkdir()
    (tmp_path / "rollout" / "rollout.json").write_text('{"slots": {}, "slots": {}}')
    cfg = base_config(tmp_path, mqtt={"host": "127.0.0.1", "trust_store_dir": "trust",
                                      "rollout_dir": "rollout"})
    store = StateStore(tmp_path / "s.db")
    try:
        clock = SimulatedClock(1_800_000_000.0)
        assert start_rollout(cfg, clock, tmp_path, store) is None
        (alarm,) = [a for a in store.active_alarms() if a["code"] == ROLLOUT_ALARM]
        assert "duplicate key 'slots'" in alarm["message"]
        (tmp_path / "rollout" / "rollout.json").unlink()
        assert start_rollout(cfg, clock, tmp_path, store) is not None
        assert ROLLOUT_ALARM not in store.active_codes()
    finally:
        store.close()


# -- issue 23: hostile CSVs for `guidelube train` and `guidelube fis eval` -------------------

REPO = Path(__file__).resolve().parents[1]
FRICTION_CSV = REPO / "tools" / "guidelube_tools" / "sim" / "data" / "table_4_6_friction.csv"
FRICTION_MODEL = REPO / "firmware_py" / "guidelube" / "models" / "friction_default.json"
CSV_INPUTS = "speed_rpm,doc_mm,feed_mm_rev"
QUICK_TRAIN = ["--mfs", "2,2,2", "--mf-type", "gbellmf", "--order", "1", "--epochs", "3",
               "--folds", "4", "--no-progress"]


def _friction_rows() -> tuple[str, list[list[str]]]:
    header, *rows = FRICTION_CSV.read_text().splitlines()
    return header, [r.split(",") for r in rows]


def _csv(path: Path, header: str, rows: list[list[str]]) -> Path:
    path.write_text("\n".join([header, *(",".join(r) for r in rows)]) + "\n")
    return path


def _peak_rss_mib(argv: list[str], tmp: Path) -> tuple[int, str, float]:
    """rc, stderr and the peak resident memory (VmHWM: this process's own, not the
    high-water mark a child inherits from the pytest process it was spawned from) of
    `guidelube ARGV` as its own process."""
    probe = ("import sys; from guidelube.cli import main; rc = main(sys.argv[2:]); "
             "open(sys.argv[1], 'w').write([l for l in open('/proc/self/status') "
             "if l.startswith('VmHWM')][0].split()[1]); sys.exit(rc)")
    hwm = tmp / "hwm.txt"
    proc = subprocess.run([sys.executable, "-c", probe, str(hwm), *argv],
                          stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                          timeout=100)
    return proc.returncode, proc.stderr, int(hwm.read_text()) / 1024


@pytest.mark.timeout(300)
def test_a_64_mb_line_is_refused_at_its_line_without_being_read_whole(tmp_path):
    pytest.importorskip("guidelube_tools.anfis.trainer")
    line_mb = 64
    big = tmp_path / "long.csv"
    with big.open("w") as fh:
        fh.write("speed_rpm,doc_mm,feed_mm_rev,FKZ_N\n250,0.5,0.1,521.4\n")
        for _ in range(line_mb):
            fh.write("9" * (1 << 20))
        fh.write("\n")
    for argv in (["fis", "eval", str(FRICTION_MODEL), "--data", str(big)],
                 ["train", "--data", str(big), "--inputs", CSV_INPUTS, "--target", "FKZ_N",
                  "--output", str(tmp_path / "m.json"), *QUICK_TRAIN]):
        rc, err, peak_mib = _peak_rss_mib(argv, tmp_path)
        assert rc == 2, err
        assert re.fullmatch(r"guidelube: \S*long\.csv: line 3: longer than 1,048,576 "
                            r"characters \(not a table of numbers\)\n", err), err
        # the old readers held the whole line (and its decoded copy) before refusing it
        assert peak_mib < line_mb, (argv[0], peak_mib)
    assert not (tmp_path / "m.json").exists()


@pytest.mark.parametrize("value", ["1e308", "-2e9", "1e10"])
def test_a_target_beyond_1e9_is_refused_at_its_line_with_rc_2_and_no_numpy_warning(
        tmp_path, capsys, value):
    pytest.importorskip("guidelube_tools.anfis.trainer")
    header, rows = _friction_rows()
    rows[2][-1] = value  # line 4 of the file
    data = _csv(tmp_path / "big.csv", header, rows)
    out = tmp_path / "m.json"
    code, _, err = cli(capsys, "train", "--data", str(data), "--inputs", CSV_INPUTS,
                       "--target", "FKZ_N", "--output", str(out), *QUICK_TRAIN)
    line = one_line_refusal(err)
    assert code == 2 and not out.exists()
    assert line == (f"guidelube: {data}: line 4, column FKZ_N: {value!r} is beyond the "
                    "largest magnitude a value may have (+-1e9)")
    # and fis eval / fis check on the same file: the same refusal when the column is used
    code, _, err = cli(capsys, "fis", "eval", str(FRICTION_MODEL), "--data", str(data),
                       "--inputs", "speed_rpm,doc_mm,FKZ_N")
    assert code == 2 and "line 4, column FKZ_N" in one_line_refusal(err)


@pytest.mark.timeout(300)
def test_a_model_the_file_format_cannot_hold_is_one_line_not_a_pydantic_dump(tmp_path):
    """Values inside the table's bound whose regression passes the model file's +-1e9: the
    trainer says so in one line (it printed a 65-line ValidationError and exited 1), and
    no numpy warning of the diverging fit reaches the terminal. A process of its own, as a
    user runs it (one BLAS thread, as `train` sets before numpy loads)."""
    pytest.importorskip("guidelube_tools.anfis.trainer")
    header, rows = _friction_rows()
    rows[2][-1] = "9.9e8"
    data = _csv(tmp_path / "spread.csv", header, rows)
    out = tmp_path / "m.json"
    r = subprocess.run([sys.executable, "-m", "guidelube.cli", "train", "--data", str(data),
                        "--inputs", CSV_INPUTS, "--target", "FKZ_N", "--output", str(out),
                        "--faithful", "--no-progress"], capture_output=True, text=True,
                       timeout=280)
    line = one_line_refusal(r.stderr)
    assert r.returncode == 2 and not out.exists()
    assert line.startswith("guidelube: train: the trained model does not fit a model file: ")
    assert "is beyond the limit of +-1e+09" in line and "Warning" not in r.stderr


def test_a_duplicate_header_name_is_refused_by_train_and_fis_eval(tmp_path, capsys):
    pytest.importorskip("guidelube_tools.anfis.trainer")
    header, rows = _friction_rows()
    data = _csv(tmp_path / "dup.csv", header.replace("FSZ_N", "FKZ_N"), rows)
    want = (f"guidelube: {data}: line 1: the header names column 'FKZ_N' twice "
            "(fields 10 and 11)")
    code, _, err = cli(capsys, "train", "--data", str(data), "--inputs", CSV_INPUTS,
                       "--target", "FKZ_N", "--output", str(tmp_path / "m.json"), *QUICK_TRAIN)
    assert code == 2 and one_line_refusal(err) == want
    code, out, err = cli(capsys, "fis", "eval", str(FRICTION_MODEL), "--data", str(data))
    assert code == 2 and out == "" and one_line_refusal(err) == want


def test_csv_refusals_name_the_line_of_the_file(tmp_path, capsys):
    """Line numbers are the file's: after a quoted field over two lines, after blank lines,
    and for a bad byte on line 2 (fis eval said line 1)."""
    cases = [
        (b"speed_rpm,doc_mm,feed_mm_rev,note\n250,0.5,0.1,\"two\nlines\"\n\n500,x,0.1,n\n",
         "line 5, column doc_mm: 'x' is not a number"),
        (b"speed_rpm,doc_mm,feed_mm_rev\n250,0.5,\xff\n", "line 2: not UTF-8 text"),
        (b"speed_rpm,doc_mm,feed_mm_rev\n250,0.5,0.1\n250,0.5\n", "line 3: 2 fields, the "
         "header has 3"),
    ]
    for i, (content, message) in enumerate(cases):
        path = tmp_path / f"c{i}.csv"
        path.write_bytes(content)
        code, out, err = cli(capsys, "fis", "eval", str(FRICTION_MODEL), "--data", str(path))
        assert code == 2 and out == ""
        assert one_line_refusal(err) == f"guidelube: {path}: {message}", content


def test_a_subnormal_target_is_refused_by_fis_check_instead_of_an_overflow_warning(
        tmp_path, capsys):
    import warnings

    data = tmp_path / "tiny.csv"
    data.write_text("speed_rpm,doc_mm,feed_mm_rev,FKZ_N\n250,0.5,0.1,521.4\n500,1,0.25,5e-324\n")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        code, out, err = cli(capsys, "fis", "check", str(FRICTION_MODEL), "--data", str(data),
                             "--target", "FKZ_N")
    assert code == 2
    assert one_line_refusal(err) == (
        f"guidelube: {data}: line 3, column FKZ_N: target 5e-324 is too close to 0 for a "
        "percentage error (at least 1e-09 in magnitude)")
