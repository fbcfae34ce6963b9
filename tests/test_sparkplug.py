"""Sparkplug B ([mqtt] sparkplug = true), checked by a host of the tests' own
(sparkplug_host.py, from the specification) against a real Mosquitto and a real `guidelube
run` process on the simulator: NBIRTH with bdSeq and metric names before any NDATA, NDATA by
known aliases with gapless seq, a new NBIRTH after NCMD `Node Control/Rebirth`, a writable
metric run as the box's own command, an NDEATH (the Will) after kill -9 with the bdSeq of the
last NBIRTH, bdSeq advancing at the restart; a primary host's STATE gating the births."""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest
from mqtt_helpers import Broker, publish_once

pytest.importorskip("google.protobuf")
pytest.importorskip("guidelube_tools.sim.server")
from guidelube.sparkplug import metrics as spm  # noqa: E402
from guidelube.sparkplug.node import BdSeq  # noqa: E402
from process_box import ProcessBox  # noqa: E402
from sparkplug_host import SparkplugHost  # noqa: E402

GROUP, NODE = "plant-9", "lathe-1"


def test_bdseq_advances_across_restarts_and_wraps_at_255(tmp_path: Path) -> None:
    path = tmp_path / "sparkplug-bdseq"
    assert BdSeq(path).advance() == 0
    b = BdSeq(path)
    assert [b.advance(), b.advance()] == [1, 2]
    path.write_text("255\n")
    assert BdSeq(path).advance() == 0
    path.write_text("garbage")
    assert BdSeq(path).advance() == 0


def test_report_by_exception_waits_within_a_deadband_until_the_period() -> None:
    old = spm.current_values({"oil_total_ml": 100.0, "mode": "smart", "level": 2})
    small = spm.current_values({"oil_total_ml": 100.04, "mode": "smart", "level": 2})
    assert spm.changed(old, small, period_due=False) == []
    assert spm.changed(old, small, period_due=True) == ["Oil/Total"]
    other = spm.current_values({"oil_total_ml": 100.0, "mode": "shadow", "level": None})
    assert set(spm.changed(old, other, period_due=False)) == {"Mode/Set", "Decision/Level"}


def test_payloads_round_trip_with_unique_aliases_and_units() -> None:
    raw = spm.birth({"mode": "smart", "oil_total_ml": 12.5, "level": 3}, seq=0, bdseq=7,
                    timestamp_ms=1)
    p = spm.decode(raw)
    names = {m.name: m for m in p.metrics}
    assert spm.metric_value(names["bdSeq"]) == 7 and spm.metric_value(names["Mode/Set"]) == "smart"
    assert len({m.alias for m in p.metrics}) == len(p.metrics)
    oil = names["Oil/Total"]
    assert dict(zip(oil.properties.keys, [v.string_value for v in oil.properties.values],
                    strict=True))["engUnit"] == "mL"
    assert names["Currents/Z"].is_null  # not read: null, never 0
    with pytest.raises(ValueError):
        spm.decode(b"\xff\xff\xff")


def _box(tmp_path: Path, broker: Broker, **mqtt: object) -> ProcessBox:
    return ProcessBox(tmp_path, machine={"site": GROUP, "machine_id": NODE},
                      mqtt={"host": "127.0.0.1", "port": broker.port, "sparkplug": True,
                            "reconnect_min_s": 0.05, "reconnect_max_s": 0.5, **mqtt})


def test_an_edge_node_births_reports_rebirths_takes_commands_and_dies_with_its_bdseq(
        tmp_path: Path) -> None:
    broker = Broker(tmp_path / "broker")
    broker.start()
    host = SparkplugHost(broker.port, GROUP).start()
    box = _box(tmp_path, broker)
    try:
        box.start()
        host.wait_for(lambda h: len(h.of("NDATA")) >= 3, timeout_s=60)
        births = host.of("NBIRTH")
        assert host.seen[0].kind == "NBIRTH"  # nothing before the birth
        first = births[0]
        assert first.seq == 0 and first.bdseq is not None
        for name in ("Oil/Total", "Mode/Set", "Pump/On", "Model/F_dry", "Alarms/Active",
                     "Commands/mode", "Node Control/Rebirth", "Currents/Z",
                     "Temperatures/temp_ta", "Reservoir/Remaining", "Models/Versions"):
            assert name in first.metrics, name
        assert isinstance(first.metrics["Temperatures/temp_ta"], float)
        assert first.metrics["Mode/Set"] == "smart"
        # rebirth on request: seq 0 again, the same bdSeq
        n = len(births)
        host.command(NODE, {"Node Control/Rebirth": (spm.BOOLEAN, True)})
        host.wait_for(lambda h: len(h.of("NBIRTH")) > n)
        again = host.of("NBIRTH")[-1]
        assert again.seq == 0 and again.bdseq == first.bdseq
        # a writable metric is the box's own command
        host.command(NODE, {"Commands/mode": (spm.STRING, "shadow")})
        host.wait_for(lambda h: any(s.metrics.get("Mode/Set") == "shadow"
                                    for s in h.of("NDATA")))
        # an unknown metric and a refused value change nothing
        host.command(NODE, {"Commands/mode": (spm.STRING, "turbo"),
                            "Pump/On": (spm.BOOLEAN, True)})
        # kill -9: the broker sends the Will, an NDEATH with the last NBIRTH's bdSeq
        box.kill()
        host.wait_for(lambda h: len(h.of("NDEATH")) >= 1)
        assert host.of("NDEATH")[-1].bdseq == first.bdseq
        # a restart: a new session with the next bdSeq
        box.start()
        host.wait_for(lambda h: h.of("NBIRTH")[-1].bdseq != first.bdseq, timeout_s=60)
        assert host.of("NBIRTH")[-1].bdseq == (first.bdseq + 1) % 256
        assert host.of("NBIRTH")[-1].metrics["Mode/Set"] == "shadow"  # stored mode
        host.wait_for(lambda h: len(h.of("NDATA")) >= 1)
        # a clean stop (SIGTERM): the node sends its NDEATH itself
        last = host.of("NBIRTH")[-1].bdseq
        box.proc.terminate()
        box.proc.wait(timeout=30)
        host.wait_for(lambda h: len(h.of("NDEATH")) >= 2)
        assert host.of("NDEATH")[-1].bdseq == last
        assert host.errors == [], host.errors
    finally:
        host.stop()
        box.stop()
        broker.stop()


def test_with_a_primary_host_births_wait_for_its_state_online(tmp_path: Path) -> None:
    broker = Broker(tmp_path / "broker")
    broker.start()
    host = SparkplugHost(broker.port, GROUP).start()
    box = _box(tmp_path, broker, primary_host_id="scada-1")
    state = "spBv1.0/STATE/scada-1"
    try:
        box.start()
        deadline = time.monotonic() + 60
        while "connected (bdSeq" not in box.log():  # the node's own connection is up
            assert time.monotonic() < deadline, box.log()
            time.sleep(0.1)
        time.sleep(1.5)  # ... and stays silent: no host yet
        assert host.of("NBIRTH") == []
        publish_once(broker.port, state, json.dumps({"online": True, "timestamp": 1000}),
                     retain=True)
        host.wait_for(lambda h: len(h.of("NBIRTH")) == 1)
        born = host.of("NBIRTH")[0].bdseq
        publish_once(broker.port, state, json.dumps({"online": False, "timestamp": 2000}),
                     retain=True)
        host.wait_for(lambda h: len(h.of("NDEATH")) == 1)
        assert host.of("NDEATH")[0].bdseq == born
        publish_once(broker.port, state, json.dumps({"online": True, "timestamp": 3000}),
                     retain=True)
        host.wait_for(lambda h: len(h.of("NBIRTH")) == 2)
        assert host.of("NBIRTH")[1].bdseq == (born + 1) % 256
        assert host.errors == [], host.errors
    finally:
        host.stop()
        box.stop()
        broker.stop()
