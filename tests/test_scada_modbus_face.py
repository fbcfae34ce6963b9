"""The box's read-only Modbus face ([scada] modbus_listen), as a SCADA sees it: a real
`guidelube run` process against the simulator on a scaled clock, read with pymodbus's client
(functions 3 and 4) and with hand-made frames as mbpoll sends them. The mode, the alarms
and the oil counters it serves are those `guidelube status --json` shows; every write is
refused with exception 1, an address past the table with 2; a frame that is not Modbus
closes only its own connection. The register table is defined once: the docs' table is
generated from it."""

from __future__ import annotations

import json
import os
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
from controller_support import sim_controller_data, toml_dumps
from guidelube.clock import ScaledClock
from guidelube.config import parse_config
from guidelube.scada import registers
from mqtt_helpers import free_port
from pymodbus.client import ModbusTcpClient

pytest.importorskip("guidelube_tools.sim.server")
from guidelube_tools.sim.schedule import default_schedule  # noqa: E402
from guidelube_tools.sim.server import SimServer  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SPEED = 20.0


def test_docs_register_table_is_the_one_the_server_encodes() -> None:
    doc = (REPO / "docs" / "scada.md").read_text()
    assert registers.markdown() in doc, (
        "regenerate: python -m guidelube.scada.registers (into docs/scada.md)")


def test_encode_decode_round_trip_saturates_and_marks_missing_values() -> None:
    words = registers.encode({"mode": "shadow", "alarms": ["low_level", "made_up"],
                              "f_dry_n": -12.34, "oil_total_ml": 1e12, "level": None,
                              "im_a": float("nan"), "pri_s": 24.0})
    back = registers.decode(words)
    assert back["mode"] == 3 and back["level"] is None and back["im_a"] is None
    assert back["f_dry_n"] == pytest.approx(-12.3) and back["pri_s"] == pytest.approx(24.0)
    assert back["oil_total_ml"] == pytest.approx(0xFFFFFFFE / 10)  # saturated, not wrapped
    low = registers.ALARM_BITS.index("low_level")
    assert back["alarms"] == (1 << low) | (1 << registers.OTHER_ALARM_BIT)


def _status(db: Path) -> dict[str, Any]:
    r = subprocess.run([sys.executable, "-m", "guidelube.cli", "status", "--db", str(db),
                        "--json"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def _raw(port: int, pdu: bytes, unit: int = 1, tid: int = 7) -> bytes:
    with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
        s.sendall(struct.pack(">HHHB", tid, 0, len(pdu) + 1, unit) + pdu)
        head = s.recv(7)
        rtid, proto, length, runit = struct.unpack(">HHHB", head)
        assert (rtid, proto, runit) == (tid, 0, unit)
        body = b""
        while len(body) < length - 1:
            body += s.recv(length - 1 - len(body))
        return body


@pytest.fixture()
def box(tmp_path: Path):
    origin = time.time()
    clock = ScaledClock(SPEED, origin)
    sim = SimServer(parse_config(sim_controller_data(tmp_path, 1)).io, clock=clock,
                    schedule=default_schedule(job_s=300.0), initial_film=0.7)
    sim.start()
    port = free_port()
    data = sim_controller_data(
        tmp_path, sim.port, control={"pause_s": 120.0, "ordinary_off_s": 120.0},
        pump={"min_off_s": 0.0}, controller={"poll_period_s": 0.5},
        scada={"modbus_listen": f"127.0.0.1:{port}"})
    cfg = tmp_path / "box.toml"
    cfg.write_text(toml_dumps(data))
    log = (tmp_path / "run.log").open("w")
    proc = subprocess.Popen([sys.executable, "-m", "guidelube.cli", "run", "--config", str(cfg),
                             "--speed", str(SPEED), "--clock-origin", repr(origin)],
                            stdout=log, stderr=subprocess.STDOUT, env=dict(os.environ))
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                assert proc.poll() is None, (tmp_path / "run.log").read_text()
                assert time.monotonic() < deadline, "no Modbus face"
                time.sleep(0.2)
        yield port, Path(data["state"]["db_path"]), proc
    finally:
        proc.terminate()
        proc.wait(timeout=30)
        sim.stop()
        log.close()


def _read(client: ModbusTcpClient, fc: int) -> dict[str, Any]:
    read = client.read_input_registers if fc == 4 else client.read_holding_registers
    r = read(0, count=registers.SIZE, device_id=1)
    assert not r.isError(), r
    return registers.decode(list(r.registers))


def test_a_scada_reads_what_status_shows_and_cannot_write(box: Any) -> None:
    port, db, proc = box
    client = ModbusTcpClient("127.0.0.1", port=port, timeout=5)
    assert client.connect()
    try:
        # wait for two completed cycles and a live loop
        deadline = time.monotonic() + 120
        while True:
            v = _read(client, 4)
            if v["online"] == 1 and (v["cycles_total"] or 0) >= 2:
                break
            assert time.monotonic() < deadline, v
            time.sleep(0.5)
        # what status shows, read between two identical reads (a cycle that ends or an
        # alarm that changes in between makes another try)
        def facts(v: dict[str, Any]) -> tuple[Any, ...]:
            return (round(v["oil_total_ml"] * 10), v["cycles_total"], v["alarms"],
                    v["alarm_count"], v["mode"])  # oil in tenths of a ml, as served

        def status_facts(st: dict[str, Any]) -> tuple[Any, ...]:
            total = st["counters"]["total"]["all"]
            codes = {a["code"] for a in st["active_alarms"]}
            return (round(total["oil_ml"] * 10), total["cycles"], registers.alarm_bits(codes),
                    len(codes), registers.MODES[st["mode"]])

        seen = []
        for _ in range(40):
            before = _read(client, 4)
            st = _status(db)
            after = _read(client, 3)  # the holding mirror
            seen.append((facts(before), status_facts(st), facts(after)))
            if facts(before) == facts(after) == status_facts(st):
                break
            time.sleep(0.3)
        else:
            pytest.fail(f"the Modbus face never agreed with status: {seen[-3:]}")
        assert after["table_version"] == registers.TABLE_VERSION
        assert after["ticks"] > 0 and after["phase"] in registers.PHASES.values()
        # writes are refused with exception 1, the table's end with 2
        w = client.write_register(1, 2, device_id=1)
        assert w.isError() and w.exception_code == 1
        w = client.write_registers(0, [0, 0], device_id=1)
        assert w.isError() and w.exception_code == 1
        w = client.write_coil(0, True, device_id=1)
        assert w.isError() and w.exception_code == 1
        r = client.read_input_registers(registers.SIZE - 1, count=2, device_id=1)
        assert r.isError() and r.exception_code == 2
    finally:
        client.close()
    # mbpoll-style frames: unit 1, holding registers from 0, the mode among them
    body = _raw(port, struct.pack(">BHH", 3, 0, 4))
    assert body[:2] == bytes([3, 8])
    assert struct.unpack(">4H", body[2:])[0] == registers.TABLE_VERSION
    assert _raw(port, struct.pack(">BHH", 4, 0, 200)) == bytes([0x84, 3])  # > 125
    assert _raw(port, bytes([0x2B, 0x0E, 1, 0])) == bytes([0xAB, 1])  # no device id
    # a frame that is not Modbus TCP closes that connection only; the box keeps serving
    with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
        s.sendall(b"GET / HTTP/1.1\r\n\r\n")
        try:
            assert s.recv(16) == b""  # closed (or reset: it left the rest unread)
        except ConnectionResetError:
            pass
    assert _raw(port, struct.pack(">BHH", 4, 0, 1)) == bytes([4, 2, 0, registers.TABLE_VERSION])
    assert proc.poll() is None
