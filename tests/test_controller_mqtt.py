"""The controller with its MQTT link against a real Mosquitto (started by the test on a free
port with its own config) and the simulator over Modbus TCP: lube and alarm events arrive
with their sequence numbers, commands change the controller and get replies, a bad command
changes nothing."""

from __future__ import annotations

import contextlib
import json
import shutil
import time

import pytest
from controller_support import sim_controller_data
from guidelube.clock import SimulatedClock
from guidelube.config import parse_config
from guidelube.controller.api import CommandQueue
from guidelube.controller.loop import Controller
from guidelube.controller.models import ModelSet
from guidelube.inputs import open_inputs
from guidelube.state import StateStore

pytest.importorskip("guidelube_tools.sim.server")
if shutil.which("mosquitto") is None and not __import__("os").path.exists("/usr/sbin/mosquitto"):
    pytest.skip("mosquitto is not installed", allow_module_level=True)
from guidelube.mqtt.link import MqttLink  # noqa: E402
from guidelube_tools.sim.schedule import level_schedule  # noqa: E402
from guidelube_tools.sim.server import SimServer  # noqa: E402
from mqtt_helpers import Broker, Subscriber, publish_once  # noqa: E402

ROOT = "guidelube/v1/test/lathe-1/"


@pytest.fixture
def rig(tmp_path):
    # each part is stopped by the ExitStack as soon as it has started: a set-up that fails
    # half-way (the simulator's port, a bad config) leaves no broker or thread behind
    with contextlib.ExitStack() as stack:
        broker = stack.enter_context(Broker(tmp_path / "broker"))
        sub = Subscriber(broker.port, [ROOT + "#"])
        stack.callback(sub.stop)
        sub.start()
        clock = SimulatedClock(1_800_000_000.0)
        sim = SimServer(parse_config(sim_controller_data(tmp_path, 1)).io, clock=clock,
                        schedule=level_schedule(4), initial_film=0.7)
        stack.callback(sim.stop)
        sim.start()
        cfg = parse_config(sim_controller_data(
            tmp_path, sim.port, mqtt={"host": "127.0.0.1", "port": broker.port}))
        io = open_inputs(cfg.io, clock)
        stack.callback(io.close)
        io.open()
        store = StateStore(cfg.state.db_path, machine="lathe-1")
        stack.callback(store.close)
        commands = CommandQueue()
        ctl = Controller(cfg, io, clock, store, ModelSet.load(cfg.models), commands=commands)
        link = MqttLink(cfg.mqtt, site="test", machine="lathe-1",
                        outbox_path=cfg.state.db_path, commands=commands, handler=ctl,
                        clock=clock)
        stack.callback(link.close)
        ctl.link = link
        stack.callback(ctl.close)
        ctl.start()
        link.start()
        yield ctl, sim, sub, broker


def _run(ctl, seconds: float) -> None:
    end = ctl.clock.time() + seconds
    while ctl.clock.time() < end:
        ctl.step()
        ctl.clock.advance(ctl.cfg.controller.poll_period_s)


def _run_until(ctl, sub, predicate, timeout_s: float = 20.0) -> None:
    """Step the loop (simulated time) until a message has arrived (real time)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        ctl.step()
        ctl.clock.advance(ctl.cfg.controller.poll_period_s)
        if predicate(list(sub.messages)):
            return
        time.sleep(0.01)
    raise AssertionError([m.topic for m in sub.messages])


def test_lube_events_reach_the_broker_with_inputs_and_sequence(rig):
    ctl, _, sub, _ = rig
    _run(ctl, 700)
    _run_until(ctl, sub, lambda ms: sum(m.topic.endswith("event/lube") for m in ms) >= 2)
    events = [m.json() for m in sub.on("event/lube")]
    from guidelube.mqtt.payloads import LubeEvent

    for e in events:
        for key in ("event_id", "seq", "time", "mode", "level", "pri_s", "oil_ml"):
            assert key in e
        LubeEvent.model_validate(e)  # the MQTT part's payload model, strict
    assert [e["seq"] for e in events] == sorted(e["seq"] for e in events)
    last = events[-1]
    assert (last["level"], last["pri_s"], last["oil_ml"]) == (4, 24.0, pytest.approx(43.2))
    assert last["dry_friction_n"] == pytest.approx(556.24, abs=0.05)  # sent to 0.1 N
    state = [m.json() for m in sub.on("/state")]
    assert state and state[-1]["online"] is True and state[-1]["mode"] == "smart"


def test_mode_command_changes_the_mode_and_replies_ok(rig):
    ctl, _, sub, broker = rig
    _run(ctl, 5)
    publish_once(broker.port, ROOT + "cmd/mode", json.dumps({"mode": "ordinary"}))
    _run_until(ctl, sub, lambda ms: any(m.topic.endswith("reply/mode") for m in ms))
    reply = sub.on("reply/mode")[-1].json()
    assert reply["ok"] is True
    assert ctl.mode == "ordinary" and ctl.store.meta("mode") == "ordinary"


def test_invalid_job_command_gets_an_error_reply_and_changes_nothing(rig):
    ctl, _, sub, broker = rig
    _run(ctl, 5)
    before = ctl.job
    publish_once(broker.port, ROOT + "cmd/job",
                 json.dumps({"speed_rpm": 500, "doc_mm": "deep", "feed_mm_rev": 0.4}))
    _run_until(ctl, sub, lambda ms: any(m.topic.endswith("reply/job") for m in ms))
    reply = sub.on("reply/job")[-1].json()
    assert reply["ok"] is False and "doc_mm" in reply["error"]
    assert ctl.job == before


def test_low_level_alarm_is_published_as_an_alarm_event(rig):
    ctl, sim, sub, _ = rig
    _run(ctl, 5)
    sim.inject("low-level")
    # no telemetry period ends within the debounce
    ctl.publisher.last_telemetry = ctl.clock.time()
    for _ in range(4):  # the debounce (3 polls): step until the alarm is raised
        ctl.step()
        ctl.clock.advance(ctl.cfg.controller.poll_period_s)
        if "low_level" in ctl.store.active_codes():
            break
    # the retained state (Home Assistant's alarm sensors read it) names the alarm in the
    # same tick it was raised, not at the next telemetry period
    assert "low_level" in ctl.publisher.last_state_doc["alarms"]
    _run_until(ctl, sub, lambda ms: any(
        m.topic.endswith("event/alarm") and m.json()["code"] == "low_level" for m in ms))
    alarm = [m.json() for m in sub.on("event/alarm") if m.json()["code"] == "low_level"][0]
    assert alarm["state"] == "raised" and alarm["seq"] >= 1
    from guidelube.mqtt.payloads import AlarmEvent

    AlarmEvent.model_validate(alarm)
    _run_until(ctl, sub, lambda ms: any(
        m.topic.endswith("/state") and "low_level" in m.json().get("alarms", []) for m in ms))


def test_telemetry_carries_signals_and_estimates_and_validates(rig):
    from guidelube.mqtt.payloads import TelemetryPayload

    ctl, _, sub, _ = rig
    _run_until(ctl, sub, lambda ms: any(m.topic.endswith("telemetry") for m in ms))
    t = sub.on("telemetry")[-1].json()
    TelemetryPayload.model_validate(t)
    assert t["signals"]["z_current"] is None or t["signals"]["z_current"] >= 0
    assert "temp_ta" in t["signals"] and t["mode"] == "smart"


def _declared(name: str) -> set[str]:
    from guidelube.mqtt.payloads import schema_for

    return set(schema_for(name)["properties"])


def test_every_telemetry_and_state_field_is_declared_and_numbers_are_rounded(rig):
    ctl, _, sub, _ = rig
    _run(ctl, 700)  # two cycles: decisions, IM, oil counters
    _run_until(ctl, sub, lambda ms: sum(m.topic.endswith("telemetry") for m in ms) >= 2)
    telemetry = [m.json() for m in sub.on("telemetry")]
    states = [m.json() for m in sub.on("/state")]
    for t in telemetry:
        assert set(t) <= _declared("telemetry"), set(t) - _declared("telemetry")
        for key, decimals in (("im_a", 3), ("i_dry_a", 3), ("f_dry_n", 1), ("pri_s", 2)):
            if t.get(key) is not None:
                assert t[key] == round(t[key], decimals)
        for name in ("z_current", "x_current"):  # unit A: to the mA
            v = t["signals"].get(name)
            assert v is None or v == round(v, 3)
    assert any(t.get("im_a") is not None for t in telemetry)
    for st in states:
        assert set(st) <= _declared("state"), set(st) - _declared("state")
    last = states[-1]
    # republished when the oil counters changed: not 0 ml after two cycles
    assert last["oil_today_ml"] > 0 and last["cycles_today"] >= 1
    assert 0 < last["reservoir_ml"] < 4000
    lube = [m.json() for m in sub.on("event/lube")]
    assert lube and set(lube[-1]) <= _declared("event-lube")
    assert lube[-1]["run_s"] > 0 and lube[-1]["baseline_ml"] > 0


def test_shadow_mode_state_carries_the_ledger_and_lube_events_the_would_be_decision(rig):
    """Through the real broker: in shadow mode each lube event carries smart's would-be
    decision (valid against schemas/mqtt), and the retained state the shadow summary, equal
    to the ledger read from the cycle records."""
    from pathlib import Path

    import jsonschema
    from guidelube.mqtt.payloads import LubeEvent, StatePayload

    ctl, _, sub, _ = rig
    assert ctl.handle_command("mode", {"mode": "shadow"})["ok"]
    _run(ctl, 1000)
    _run_until(ctl, sub, lambda ms: sum(
        m.topic.endswith("event/lube") and m.json().get("shadow") is not None
        for m in ms) >= 2)
    schemas = Path(__file__).resolve().parents[1] / "schemas" / "mqtt"
    lube_schema = json.loads((schemas / "event-lube.schema.json").read_text())
    shadow_events = [m.json() for m in sub.on("event/lube") if m.json().get("shadow")]
    for e in shadow_events:
        LubeEvent.model_validate(e)
        jsonschema.validate(e, lube_schema)
        assert e["run_mode"] == "shadow" and e["mode"] == "ordinary"
        assert e["shadow"]["level"] == 4 and e["shadow"]["pri_s"] < e["pri_s"]
    want = ctl.store.shadow_summary(ctl.clock.time())
    _run_until(ctl, sub, lambda ms: any(
        m.topic.endswith("/state") and m.json().get("shadow") == want for m in ms))
    state = [m.json() for m in sub.on("/state") if m.json().get("shadow")][-1]
    StatePayload.model_validate(state)
    jsonschema.validate(state, json.loads((schemas / "state.schema.json").read_text()))
    assert state["shadow"]["cycles"] >= 2 and state["shadow"]["saving_pct"] > 0
