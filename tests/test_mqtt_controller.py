"""The MQTT link on the real controller: Controller + Modbus adapter against the simulator
(in-process, on one SimulatedClock) + MqttLink to a real Mosquitto. The lube events the
broker carries are exactly the cycles the state store recorded, in order and gapless; a
command through the broker is run by the loop and answered; a signed model pushed through
the broker is staged, activated between cycles, and committed after healthy cycles."""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import jsonschema
import pytest
from controller_support import sim_controller_data
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
from guidelube.clock import SimulatedClock
from guidelube.config import parse_config
from guidelube.controller.api import CommandQueue
from guidelube.controller.loop import Controller
from guidelube.controller.models import ModelSet
from guidelube.inputs import open_inputs
from guidelube.mqtt.link import MqttLink
from guidelube.rollout import Rollout
from guidelube.signing import TrustStore, sign_envelope
from guidelube.state import StateStore
from mqtt_helpers import Broker, Subscriber, publish_once

pytest.importorskip("guidelube_tools.sim.server")
from guidelube_tools.sim.schedule import default_schedule  # noqa: E402
from guidelube_tools.sim.server import SimServer  # noqa: E402

START = 1_800_000_000.0
MODELS = Path(__file__).resolve().parents[1] / "firmware_py" / "guidelube" / "models"
SCHEMAS = Path(__file__).resolve().parents[1] / "schemas" / "mqtt"
KEY = Ed25519PrivateKey.generate()
BASE = "guidelube/v1/test/lathe-1"


class Rig:
    def __init__(self, tmp_path: Path, broker: Broker) -> None:
        self.clock = SimulatedClock(START)
        self.sim = SimServer(
            parse_config(sim_controller_data(tmp_path, 1)).io,
            clock=self.clock,
            schedule=default_schedule(),
            initial_film=0.7,
        )
        self.sim.start()
        mqtt = {
            "host": "127.0.0.1",
            "port": broker.port,
            "reconnect_min_s": 0.05,
            "reconnect_max_s": 0.2,
        }
        self.cfg = parse_config(sim_controller_data(tmp_path, self.sim.port, mqtt=mqtt))
        assert self.cfg.mqtt is not None
        self.io = open_inputs(self.cfg.io, self.clock)
        self.io.open()
        self.store = StateStore(self.cfg.state.db_path, machine="lathe-1")
        self.commands = CommandQueue()
        self.link = MqttLink(
            self.cfg.mqtt,
            site=self.cfg.machine.site,
            machine="lathe-1",
            outbox_path=self.cfg.state.db_path,
            commands=self.commands,
            clock=self.clock,
        )
        self.rollout = Rollout(
            tmp_path / "rollout",
            TrustStore.of(KEY.public_key()),
            machine_type=self.cfg.machine.machine_type,
            trial_cycles=2,
            time=self.clock.time,
        )
        self.ctl = Controller(
            self.cfg,
            self.io,
            self.clock,
            self.store,
            ModelSet.load(self.cfg.models),
            link=self.link,
            commands=self.commands,
            rollout=self.rollout,
        )
        self.ctl.start()
        self.link.start()

    def run_for(self, seconds: float) -> None:
        end = self.clock.time() + seconds
        while self.clock.time() < end:
            self.ctl.step()
            self.clock.advance(self.cfg.controller.poll_period_s)

    def step_until(self, predicate: Any, timeout_s: float = 20.0) -> None:
        """Run the loop (simulated time) until the network (real time) delivered something."""
        deadline = time.monotonic() + timeout_s
        while not predicate():
            assert time.monotonic() < deadline, "timed out"
            self.ctl.step()
            self.clock.advance(self.cfg.controller.poll_period_s)
            time.sleep(0.005)

    def close(self) -> None:
        try:
            self.ctl.close()  # closes the link too (its shutdown path)
        finally:
            self.sim.stop()


@pytest.fixture()
def rig(tmp_path: Path) -> Iterator[tuple[Rig, Broker, Subscriber]]:
    broker = Broker(tmp_path / "broker")
    broker.start()
    sub = Subscriber(broker.port, [f"{BASE}/#"]).start()
    r = Rig(tmp_path / "box", broker)
    try:
        # the online state follows the link's SUBSCRIBE on the same connection: once it is
        # here, a command published now is delivered
        r.step_until(lambda: bool(sub.on("/state")))
        yield r, broker, sub
    finally:
        r.close()
        sub.stop()
        broker.stop()


def test_lube_events_on_the_broker_are_the_stored_cycles_in_order(rig: Any) -> None:
    r, broker, sub = rig
    r.run_for(3600)
    cycles = [c for c in reversed(r.store.cycles(limit=10_000)) if c["status"] != "pumping"]
    assert len(cycles) >= 8
    sub.wait_for(lambda ms: len([m for m in ms if m.topic.endswith("event/lube")]) >= len(cycles))
    events = [m.json() for m in sub.on("event/lube")]
    # one gapless sequence over every event kind (an alarm, e.g. the in-process rig's
    # unarmed module watchdog, takes its number too); lube events in order within it
    seqs = sorted({m.json()["seq"] for m in sub.messages if "/event/" in m.topic})
    assert seqs == list(range(1, len(seqs) + 1))
    lube_seqs = [e["seq"] for e in events][: len(cycles)]
    assert lube_seqs == sorted(lube_seqs) and len(set(lube_seqs)) == len(lube_seqs)
    lube_schema = json.loads((SCHEMAS / "event-lube.schema.json").read_text())
    for e, c in zip(events, cycles, strict=False):
        assert (e["cycle_no"], e["oil_ml"], e["mode"]) == (c["cycle_no"], c["oil_ml"], c["mode"])
        assert e["machine"] == "lathe-1" and e["event_id"]
        jsonschema.validate(e, lube_schema)
    states = [m.json() for m in sub.on("/state")]
    assert states and states[-1]["online"] is True and states[-1]["mode"] == "smart"
    state_schema = json.loads((SCHEMAS / "state.schema.json").read_text())
    for s in states:
        jsonschema.validate(s, state_schema)


def test_mode_command_through_the_broker_is_run_by_the_loop_and_answered(rig: Any) -> None:
    r, broker, sub = rig
    r.run_for(60)
    publish_once(broker.port, f"{BASE}/cmd/mode", b'{"mode": "ordinary", "request_id": "q1"}')
    r.step_until(lambda: bool(sub.on("/reply/mode")))
    reply = sub.on("/reply/mode")[0].json()
    assert reply["ok"] is True and reply["request_id"] == "q1" and r.ctl.mode == "ordinary"
    publish_once(broker.port, f"{BASE}/cmd/mode", b'{"mode": "eco"}')
    r.step_until(lambda: len(sub.on("/reply/mode")) >= 2)
    assert sub.on("/reply/mode")[1].json()["ok"] is False and r.ctl.mode == "ordinary"


def test_signed_model_is_staged_activated_between_cycles_and_committed(rig: Any) -> None:
    r, broker, sub = rig
    now = datetime.fromtimestamp(START, UTC)
    env = sign_envelope(
        (MODELS / "friction_default.json").read_bytes(),
        KEY,
        model_id="fkz",
        role="friction",
        axis="z",
        version=1,
        machine_type="okuma-lb15-ii",
        created=now - timedelta(minutes=1),
        expires=now + timedelta(days=1),
    )
    publish_once(broker.port, f"{BASE}/cmd/fis-update", json.dumps({"envelope": env}))
    r.step_until(lambda: bool(sub.on("/reply/fis-update")))
    assert sub.on("/reply/fis-update")[0].json()["ok"] is True
    r.step_until(
        lambda: any(m.json()["action"] == "committed" for m in sub.on("event/rollout")),
        timeout_s=60,
    )
    actions = [m.json()["action"] for m in sub.on("event/rollout")]
    reasons = [c["reasons"] for c in r.store.cycles(limit=10)]
    assert actions == ["staged", "activated", "committed"], (actions, reasons)
    assert r.rollout.versions()["friction_z"]["status"] == "active"
