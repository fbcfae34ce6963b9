"""deploy/node-red/guidelube-flow.json imported into a real Node-RED 4.x against a real
Mosquitto and a real box (controller + simulator on a simulated clock, MqttLink): the flow
reads the retained state, the telemetry and every lube event (oil counted once per
event_id), and its mode inject sends a command the box runs and answers.

Node-RED is not a Debian package; the test runs where `node-red` (4.x) is on PATH or named
by $GUIDELUBE_NODE_RED (e.g. after `npm install --prefix DIR node-red@4`: DIR/node_modules/
.bin/node-red), and is skipped with that reason elsewhere. The flow's JSON is checked
everywhere."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import time
import urllib.request
from pathlib import Path
from typing import Any

import pytest
from mqtt_helpers import Broker, Subscriber, free_port, publish_once

FLOW = Path(__file__).resolve().parents[1] / "deploy" / "node-red" / "guidelube-flow.json"


def _node_red() -> tuple[str, str] | None:
    exe = os.environ.get("GUIDELUBE_NODE_RED") or shutil.which("node-red")
    if not exe:
        return None
    d = Path(exe).resolve().parent
    for _ in range(6):
        pkg = d / "package.json"
        if pkg.exists() and json.loads(pkg.read_text()).get("name") == "node-red":
            return exe, json.loads(pkg.read_text())["version"]
        d = d.parent
    return exe, "unknown"


def test_the_flow_reads_state_telemetry_and_events_and_sends_a_mode_command_only() -> None:
    nodes = json.loads(FLOW.read_text())
    by_type: dict[str, list[dict[str, Any]]] = {}
    for n in nodes:
        by_type.setdefault(n["type"], []).append(n)
    subscribed = {n["topic"] for n in by_type["mqtt in"]}
    assert {"guidelube/v1/+/+/state", "guidelube/v1/+/+/telemetry",
            "guidelube/v1/+/+/event/lube"} <= subscribed
    assert all(n["datatype"] == "json" and n["qos"] == "1" for n in by_type["mqtt in"])
    ids = {n["id"] for n in nodes}
    for n in nodes:
        for outs in n.get("wires", []):
            assert set(outs) <= ids, n["id"]
    mode_fn = next(n for n in by_type["function"] if "cmd/mode" in n["func"])
    assert "'/cmd/mode'" in mode_fn["func"] and "event_id" in next(
        n["func"] for n in by_type["function"] if "event/lube" in n["name"] or "oil" in n["name"])


@pytest.fixture()
def node_red(tmp_path: Path):
    found = _node_red()
    if found is None:
        pytest.skip("node-red is not installed (npm install node-red@4; or set GUIDELUBE_NODE_RED)")
    exe, version = found
    if not version.startswith("4."):
        pytest.skip(f"node-red {version} is not 4.x")
    broker = Broker(tmp_path / "broker")
    broker.start()
    flow = FLOW.read_text().replace('"port": "1883"', f'"port": "{broker.port}"')
    flow = flow.replace("const SITE = 'plant-1';", "const SITE = 'test';")
    flow = flow.replace("const MACHINE = 'lathe-7';", "const MACHINE = 'lathe-1';")
    user = tmp_path / "nr"
    user.mkdir()
    (user / "flows.json").write_text(flow)
    port = free_port()
    (user / "settings.js").write_text(
        f"module.exports = {{uiHost: '127.0.0.1', uiPort: {port}, flowFile: 'flows.json',"
        f" userDir: {json.dumps(str(user))}, credentialSecret: false,"
        " editorTheme: {tours: false}, logging: {console: {level: 'warn'}}};")
    proc = subprocess.Popen([exe, "--settings", str(user / "settings.js"), "--userDir", str(user)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                with urllib.request.urlopen(url + "/flows", timeout=2) as r:
                    if r.status == 200:
                        break
            except OSError:
                pass
            assert proc.poll() is None, proc.stdout.read() if proc.stdout else ""
            assert time.monotonic() < deadline, "node-red did not start"
            time.sleep(0.2)
        # subscribed once a probe state comes back derived
        sub = Subscriber(broker.port, ["guidelube-nodered/#"]).start()
        deadline = time.monotonic() + 30
        while not sub.on("probe/status"):
            publish_once(broker.port, "guidelube/v1/x/probe/state",
                         json.dumps({"status": "online", "machine": "probe"}))
            assert time.monotonic() < deadline, "node-red never subscribed"
            time.sleep(0.3)
        yield broker, sub, url
        sub.stop()
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
        broker.stop()


def test_node_red_imports_the_flow_and_exercises_it_against_a_real_box(node_red: Any,
                                                                      tmp_path: Path) -> None:
    from test_mqtt_controller import Rig

    broker, sub, url = node_red
    r = Rig(tmp_path / "box", broker)
    try:
        r.step_until(lambda: bool(sub.on("lathe-1/status")))
        r.run_for(1200)
        cycles = [c for c in r.store.cycles(limit=1000) if c["status"] != "pumping"]
        assert len(cycles) >= 3
        oil = sum(c["oil_ml"] for c in cycles)
        sub.wait_for(lambda ms: any(m.topic.endswith("lathe-1/oil")
                                    and m.json()["cycles"] == len(cycles) for m in ms))
        last = [m.json() for m in sub.on("lathe-1/oil")][-1]
        assert last["oil_ml"] == pytest.approx(oil, abs=0.05)
        status = [m.json() for m in sub.on("lathe-1/status")][-1]
        assert status["online"] is True and status["mode"] == "smart"
        assert any(m.json()["z_current_a"] is not None for m in sub.on("lathe-1/telemetry"))
        req = urllib.request.Request(url + "/inject/gl_mode_inject", method="POST")
        with urllib.request.urlopen(req, timeout=5) as resp:
            assert resp.status == 200
        r.step_until(lambda: bool(sub.on("lathe-1/reply")))
        reply = sub.on("lathe-1/reply")[-1].json()
        assert reply["ok"] is True and reply["command"] == "mode", reply
        assert r.ctl.mode == "shadow"
    finally:
        r.close()
