"""CNC servers of the tests' own, each run as a process on loopback and steered through a
JSON control file (read every 0.1 s), so a test can change the speed, the feed, a unit or
the program while the bridge reads:

    python tests/cnc_servers.py opcua PORT CONTROL.json
    python tests/cnc_servers.py mtconnect PORT CONTROL.json

opcua: an OPC UA server (asyncua) with the OPC 40502 structure as the specification names
it: Objects/CncInterface/CncSpindleList/<spindle>/ActSpeed and CncChannelList/<channel>/
ActFeedrate, ActOverride, ActStatus, ActProgramStatus, ActMainProgramName, the types' own
names in the CNC namespace (http://opcfoundation.org/UA/CNC), the instances in the
vendor's, every analog value with its EngineeringUnits (EUInformation).
mtconnect: an agent's /probe and /current for a lathe modelled on the Okuma OSP device of
MTConnect's demo (a Controller with a Path, a rotary spindle C), with MTConnect's units; the
control file can make it serve hostile documents (entity expansion, deep nesting, a huge
body) or a second spindle."""

from __future__ import annotations

import asyncio
import json
import sys
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

DEFAULTS: dict[str, Any] = {
    "speed": 625.0, "speed_unit": "rpm", "feed": 125.0, "feed_unit": "mm/min",
    "override": 100.0, "status": 0, "program_status": 1, "program": "O1234",
    "spindles": ["S1"], "channels": ["Channel1"], "hostile": None, "instance": 1,
    "execution": "ACTIVE",
}


def control(path: Path) -> dict[str, Any]:
    try:
        return {**DEFAULTS, **json.loads(path.read_text())}
    except (OSError, ValueError):
        return dict(DEFAULTS)


# -- OPC UA ---------------------------------------------------------------------------
async def opcua(port: int, ctl_path: Path) -> None:
    from asyncua import Server, ua

    server = Server()
    await server.init()
    server.set_endpoint(f"opc.tcp://127.0.0.1:{port}/cnc")
    server.set_security_policy([ua.SecurityPolicyType.NoSecurity])
    cnc = await server.register_namespace("http://opcfoundation.org/UA/CNC")
    vendor = await server.register_namespace("urn:guidelube:test:cnc")
    c = control(ctl_path)
    iface = await server.nodes.objects.add_object(ua.NodeId("CncInterface", vendor),
                                                  ua.QualifiedName("CncInterface", cnc))
    spindles = await iface.add_object(ua.NodeId("CncSpindleList", vendor),
                                      ua.QualifiedName("CncSpindleList", cnc))
    channels = await iface.add_object(ua.NodeId("CncChannelList", vendor),
                                      ua.QualifiedName("CncChannelList", cnc))

    def eu(text: str) -> Any:
        return ua.EUInformation(NamespaceUri="http://www.opcfoundation.org/UA/units/un/cefact",
                                UnitId=-1, DisplayName=ua.LocalizedText(text),
                                Description=ua.LocalizedText(text))

    async def analog(parent: Any, ident: str, name: str, value: float, unit: str) -> Any:
        var = await parent.add_variable(ua.NodeId(ident, vendor), ua.QualifiedName(name, cnc),
                                        ua.Variant(float(value), ua.VariantType.Double))
        prop = await var.add_property(ua.NodeId(ident + ".EU", vendor),
                                      ua.QualifiedName("EngineeringUnits", 0), eu(unit))
        return var, prop

    nodes: dict[str, Any] = {}
    for s in c["spindles"]:
        sp = await spindles.add_object(ua.NodeId(s, vendor), ua.QualifiedName(s, vendor))
        nodes[f"speed.{s}"] = await analog(sp, f"{s}.ActSpeed", "ActSpeed", c["speed"],
                                           c["speed_unit"])
    for ch in c["channels"]:
        chn = await channels.add_object(ua.NodeId(ch, vendor), ua.QualifiedName(ch, vendor))
        nodes["feed"] = await analog(chn, f"{ch}.ActFeedrate", "ActFeedrate", c["feed"],
                                     c["feed_unit"])
        nodes["override"] = await analog(chn, f"{ch}.ActOverride", "ActOverride",
                                         c["override"], "%")
        nodes["status"] = await chn.add_variable(
            ua.NodeId(f"{ch}.ActStatus", vendor), ua.QualifiedName("ActStatus", cnc),
            ua.Variant(int(c["status"]), ua.VariantType.Int32))
        nodes["program_status"] = await chn.add_variable(
            ua.NodeId(f"{ch}.ActProgramStatus", vendor),
            ua.QualifiedName("ActProgramStatus", cnc),
            ua.Variant(int(c["program_status"]), ua.VariantType.Int32))
        nodes["program"] = await chn.add_variable(
            ua.NodeId(f"{ch}.ActMainProgramName", vendor),
            ua.QualifiedName("ActMainProgramName", cnc),
            ua.Variant(str(c["program"]), ua.VariantType.String))
    async with server:
        print("ready", flush=True)
        while True:
            c = control(ctl_path)
            for key, (var, prop) in ((k, v) for k, v in nodes.items()
                                     if isinstance(v, tuple)):
                if key.startswith("speed."):
                    await var.write_value(float(c["speed"]))
                    await prop.write_value(eu(c["speed_unit"]))
                elif key == "feed":
                    await var.write_value(float(c["feed"]))
                    await prop.write_value(eu(c["feed_unit"]))
                elif key == "override":
                    await var.write_value(float(c["override"]))
            await nodes["status"].write_value(ua.Variant(int(c["status"]), ua.VariantType.Int32))
            await nodes["program_status"].write_value(
                ua.Variant(int(c["program_status"]), ua.VariantType.Int32))
            await nodes["program"].write_value(ua.Variant(str(c["program"]),
                                                          ua.VariantType.String))
            await asyncio.sleep(0.1)


# -- MTConnect ------------------------------------------------------------------------
NS = "urn:mtconnect.org:MTConnectDevices:1.3"
NS_STREAMS = "urn:mtconnect.org:MTConnectStreams:1.3"
MT_UNITS = {"rpm": "REVOLUTION/MINUTE", "mm/min": None, "mm/s": "MILLIMETER/SECOND"}


def probe_doc(c: dict[str, Any]) -> bytes:
    spindles = "".join(
        f'<Rotary id="{s}" name="{s}"><DataItems>'
        f'<DataItem category="SAMPLE" id="{s}speed" name="{s}speed" type="ROTARY_VELOCITY" '
        f'subType="ACTUAL" units="{c.get("mt_speed_units", "REVOLUTION/MINUTE")}"/>'
        f'</DataItems></Rotary>' for s in c["spindles"])
    return (f'<?xml version="1.0" encoding="UTF-8"?>'
            f'<MTConnectDevices xmlns="{NS}"><Header creationTime="2026-12-24T00:00:00Z" '
            f'sender="test" instanceId="{c["instance"]}" bufferSize="1024" version="1.3"/>'
            f'<Devices><Device id="okuma" name="OKUMA.Lathe" uuid="OKUMA.Lathe.123456">'
            f'<DataItems><DataItem category="EVENT" id="avail" type="AVAILABILITY"/></DataItems>'
            f'<Components><Axes id="a" name="base"><Components>{spindles}'
            f'</Components></Axes><Controller id="cont" name="controller"><Components>'
            f'<Path id="path" name="path"><DataItems>'
            f'<DataItem category="SAMPLE" id="Fact" type="PATH_FEEDRATE" subType="ACTUAL" '
            f'units="MILLIMETER/SECOND"/>'
            f'<DataItem category="SAMPLE" id="Fovr" type="PATH_FEEDRATE_OVERRIDE" '
            f'subType="PROGRAMMED" units="PERCENT"/>'
            f'<DataItem category="EVENT" id="execution" type="EXECUTION"/>'
            f'<DataItem category="EVENT" id="program" type="PROGRAM"/>'
            f'</DataItems></Path></Components></Controller></Components></Device></Devices>'
            f'</MTConnectDevices>').encode()


def current_doc(c: dict[str, Any]) -> bytes:
    speeds = "".join(f'<ComponentStream component="Rotary" name="{s}" componentId="{s}">'
                     f'<Samples><RotaryVelocity dataItemId="{s}speed" subType="ACTUAL" '
                     f'timestamp="2026-12-24T00:00:00Z" sequence="1">{c["speed"]}'
                     f'</RotaryVelocity></Samples></ComponentStream>' for s in c["spindles"])
    feed_mm_s = float(c["feed"]) / 60.0
    return (f'<?xml version="1.0" encoding="UTF-8"?>'
            f'<MTConnectStreams xmlns="{NS_STREAMS}"><Header creationTime="2026-12-24T00:00:00Z" '
            f'sender="test" instanceId="{c["instance"]}" bufferSize="1024" version="1.3"/>'
            f'<Streams><DeviceStream name="OKUMA.Lathe" uuid="OKUMA.Lathe.123456">{speeds}'
            f'<ComponentStream component="Path" name="path" componentId="path"><Samples>'
            f'<PathFeedrate dataItemId="Fact" subType="ACTUAL" sequence="2" '
            f'timestamp="2026-12-24T00:00:00Z">{feed_mm_s}</PathFeedrate>'
            f'<PathFeedrateOverride dataItemId="Fovr" sequence="3" '
            f'timestamp="2026-12-24T00:00:00Z">{c["override"]}</PathFeedrateOverride>'
            f'</Samples><Events><Execution dataItemId="execution" sequence="4" '
            f'timestamp="2026-12-24T00:00:00Z">{c["execution"]}</Execution>'
            f'<Program dataItemId="program" sequence="5" timestamp="2026-12-24T00:00:00Z">'
            f'{c["program"]}</Program></Events></ComponentStream></DeviceStream></Streams>'
            f'</MTConnectStreams>').encode()


def hostile_doc(kind: str) -> bytes:
    if kind == "entity":
        return (b'<?xml version="1.0"?><!DOCTYPE lolz [<!ENTITY lol "lol">'
                b'<!ENTITY lol2 "&lol;&lol;&lol;&lol;&lol;&lol;&lol;&lol;&lol;&lol;">'
                b'<!ENTITY lol3 "&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;">]>'
                b'<MTConnectStreams>&lol3;</MTConnectStreams>')
    if kind == "deep":
        return b"<a>" * 5000 + b"</a>" * 5000
    if kind == "huge":
        return b"<MTConnectStreams>" + b"x" * (8 * 1024 * 1024) + b"</MTConnectStreams>"
    return b"not xml at all"


def mtconnect(port: int, ctl_path: Path) -> None:
    class Handler(BaseHTTPRequestHandler):
        def log_message(self, *args: Any) -> None:
            pass

        def do_GET(self) -> None:  # noqa: N802
            c = control(ctl_path)
            path = self.path.split("?")[0].rstrip("/")
            if c["hostile"]:
                body = hostile_doc(c["hostile"])
            elif path.endswith("/probe"):
                body = probe_doc(c)
            elif path.endswith("/current"):
                body = current_doc(c)
            else:
                self.send_error(404)
                return
            self.send_response(200)
            self.send_header("Content-Type", "text/xml")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

    httpd = ThreadingHTTPServer(("127.0.0.1", port), Handler)
    print("ready", flush=True)
    httpd.serve_forever()


class ServerProcess:
    """A server of this module as a process; `stop()` ends it."""

    def __init__(self, kind: str, tmp: Path, **control_values: Any) -> None:
        import subprocess

        from mqtt_helpers import free_port

        self.kind = kind
        self.port = free_port()
        self.control_path = tmp / f"{kind}-control.json"
        self.set(**control_values)
        self.proc = subprocess.Popen([sys.executable, __file__, kind, str(self.port),
                                      str(self.control_path)], stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True)
        assert self.proc.stdout is not None
        deadline = time.monotonic() + 240  # asyncua's start is seconds of CPU
        line = ""
        while "ready" not in line:
            line = self.proc.stdout.readline()
            assert line or self.proc.poll() is None, "server died"
            assert time.monotonic() < deadline, "server did not start"
        self._reader = threading.Thread(target=self.proc.stdout.read, daemon=True)
        self._reader.start()

    @property
    def endpoint(self) -> str:
        return (f"opc.tcp://127.0.0.1:{self.port}/cnc" if self.kind == "opcua"
                else f"http://127.0.0.1:{self.port}")

    def set(self, **values: Any) -> None:
        current = {}
        if self.control_path.exists():
            current = json.loads(self.control_path.read_text())
        current.update(values)
        tmp = self.control_path.with_suffix(".tmp")
        tmp.write_text(json.dumps(current))
        tmp.replace(self.control_path)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except Exception:  # noqa: BLE001
                self.proc.kill()
                self.proc.wait(timeout=10)
        self._reader.join(timeout=5)
        if self.proc.stdout is not None:
            self.proc.stdout.close()


if __name__ == "__main__":
    kind, port, ctl = sys.argv[1], int(sys.argv[2]), Path(sys.argv[3])
    if kind == "opcua":
        asyncio.run(opcua(port, ctl))
    else:
        mtconnect(port, ctl)
