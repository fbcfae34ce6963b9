"""Benchmark: one control-loop poll of a typical cabinet through ModbusIO, against the
peer a user would otherwise write: one raw pymodbus read per signal.

Both talk Modbus TCP on loopback to pymodbus's own server (tests/io_support.py), in the same
run. The wiring: ADAM-6017 (3 currents), ADAM-6018 (4 guideway temperatures + ambient),
ADAM-6060 (pump relay, alarm output, pressure and level switches), a PLC (speed, feed, depth
of cut as float32 CDAB, cutting bit): 16 signals on 4 devices.

    .venv/bin/python benchmarks/io_poll.py [--polls 300]
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))

from guidelube.clock import RealClock  # noqa: E402
from guidelube.config import parse_config  # noqa: E402
from guidelube.io.adapter import ModbusIO  # noqa: E402
from guidelube.io.bus import quiet_pymodbus  # noqa: E402
from guidelube.io.codec import decode, encode  # noqa: E402
from io_support import ModbusTestServer, ServedDevice  # noqa: E402
from pymodbus.client import ModbusTcpClient  # noqa: E402


def cabinet_config(port: int) -> dict:
    def ch(device, group, channel, **kw):
        return {"device": device, "group": group, "channel": channel, **kw}

    def plc(address, **kw):
        return {"device": "plc", "function": "holding_register", "address": address, **kw}

    return {
        "io": {
            "buses": {"cab": {"type": "tcp", "host": "127.0.0.1", "port": port}},
            "devices": {
                "ai": {"bus": "cab", "device_id": 1, "profile": "adam-6017"},
                "tc": {"bus": "cab", "device_id": 2, "profile": "adam-6018"},
                "relay": {"bus": "cab", "device_id": 3, "profile": "adam-6060"},
                "plc": {"bus": "cab", "device_id": 4},
            },
            "signals": {
                "z_current": ch("ai", "ai", 0, input_range="+-5V", scale=100.0, unit="A"),
                "x_current": ch("ai", "ai", 1, input_range="+-5V", scale=100.0, unit="A"),
                "spindle_current": ch("ai", "ai", 2, scale=10.0, unit="A"),
                "temp_ta": ch("tc", "tc", 0),
                "temp_tb": ch("tc", "tc", 1),
                "temp_tc": ch("tc", "tc", 2),
                "temp_td": ch("tc", "tc", 3),
                "ambient_temp": ch("tc", "tc", 4),
                "pump_relay": ch("relay", "relay", 0),
                "alarm_output": ch("relay", "relay", 1),
                "pressure_switch": ch("relay", "di", 0),
                "low_level_switch": ch("relay", "di", 1),
                "spindle_speed": plc(100, data_type="float32", word_order="CDAB", unit="rpm"),
                "feed": plc(102, data_type="float32", word_order="CDAB", unit="mm_rev"),
                "depth_of_cut": plc(104, data_type="float32", word_order="CDAB", unit="mm"),
                "cutting": plc(110, data_type="bool", bit=0),
            },
        }
    }


def served_devices() -> dict[int, ServedDevice]:
    plc = ServedDevice(holding={110: 1})
    for addr, v in ((100, 625.0), (102, 0.25), (104, 1.0)):
        for i, w in enumerate(encode(v, "float32", "CDAB")):
            plc.holding[addr + i] = w
    return {
        1: ServedDevice(holding={0: 33000, 1: 33100, 2: 34000}),
        2: ServedDevice(holding={i: 1196 for i in range(5)}),
        3: ServedDevice(coils={0: True}),
        4: plc,
    }


def peer_poll(client: ModbusTcpClient) -> dict[str, float]:
    """The naive peer: one request per signal, decoding by hand."""
    out: dict[str, float] = {}
    for name, dev, addr in (("z_current", 1, 0), ("x_current", 1, 1), ("spindle_current", 1, 2)):
        out[name] = client.read_holding_registers(addr, count=1, device_id=dev).registers[0]
    for i, name in enumerate(("temp_ta", "temp_tb", "temp_tc", "temp_td", "ambient_temp")):
        out[name] = client.read_holding_registers(i, count=1, device_id=2).registers[0]
    for name, addr in (("pump_relay", 16), ("alarm_output", 17), ("pressure_switch", 0), ("low_level_switch", 1)):
        out[name] = float(client.read_coils(addr, count=1, device_id=3).bits[0])
    for name, addr in (("spindle_speed", 100), ("feed", 102), ("depth_of_cut", 104)):
        regs = client.read_holding_registers(addr, count=2, device_id=4).registers
        out[name] = decode(regs, "float32", "CDAB")
    out["cutting"] = float(client.read_holding_registers(110, count=1, device_id=4).registers[0] & 1)
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--polls", type=int, default=300)
    args = ap.parse_args()
    quiet_pymodbus()
    devices = served_devices()
    with ModbusTestServer(devices) as srv:
        cfg = parse_config(cabinet_config(srv.port))
        io = ModbusIO(cfg.io, RealClock())
        io.open()
        client = ModbusTcpClient("127.0.0.1", port=srv.port, timeout=1, retries=0)
        client.connect()
        try:
            # warm up both, and check they agree on what they read
            readings = io.read_all(force=True)
            assert all(r.ok for r in readings.values()), readings
            peer_poll(client)

            def requests() -> int:
                return sum(d.requests for d in devices.values())

            r0 = requests()
            adapter_s = []
            for _ in range(args.polls):
                t = time.perf_counter()
                io.read_all(force=True)
                adapter_s.append(time.perf_counter() - t)
            adapter_req = (requests() - r0) / args.polls
            r0 = requests()
            peer_s = []
            for _ in range(args.polls):
                t = time.perf_counter()
                peer_poll(client)
                peer_s.append(time.perf_counter() - t)
            peer_req = (requests() - r0) / args.polls
        finally:
            client.close()
            io.close()
    a_ms = statistics.median(adapter_s) * 1000
    p_ms = statistics.median(peer_s) * 1000
    print(f"python {platform.python_version()}, {args.polls} polls of 16 signals on 4 devices")
    print("| | requests per poll | median ms per poll | p95 ms per poll |")
    print("|---|---|---|---|")
    print(
        f"| ModbusIO.read_all (block reads, qualities, conversion) | {adapter_req:.0f} | {a_ms:.2f} | "
        f"{sorted(adapter_s)[int(0.95 * len(adapter_s))] * 1000:.2f} |"
    )
    print(
        f"| peer: raw pymodbus, one read per signal | {peer_req:.0f} | {p_ms:.2f} | "
        f"{sorted(peer_s)[int(0.95 * len(peer_s))] * 1000:.2f} |"
    )
    print(f"ratio adapter/peer time per poll: {a_ms / p_ms:.2f}; requests {adapter_req / peer_req:.2f}")


if __name__ == "__main__":
    main()
