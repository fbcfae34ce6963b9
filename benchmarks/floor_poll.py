"""The floor of the controller footprint benchmark: the least a Modbus poller that also
holds an MQTT client can be. pymodbus's sync client and paho-mqtt (the controller's own
I/O libraries), no config validation, no models, no state: it sends the same read
requests per poll as the controller (the plan is given as JSON by controller_bench.py),
every PERIOD seconds, and prints "ready" once connected. With MQTT_PORT, its paho client
connects to that broker on HOST (its network loop on its own thread, as the controller's
link runs) and "ready" waits for the broker's CONNACK too; without, the client is held,
not connected.

    python benchmarks/floor_poll.py HOST PORT PERIOD PLAN_JSON [MQTT_PORT] [--config FILE]

--config FILE: before connecting, also validate the controller's config file the way the
controller does (guidelube.config.load_config: pydantic, which DESIGN.md makes the edge
runtime's validator, with the controller's settings: no plugin scan, importlib.metadata
deferred). Not a floor any more: the share of the controller's footprint that pydantic
and its config validation take, measured beside it.
"""

from __future__ import annotations

import json
import os
import sys
import threading
import time

import paho.mqtt.client as mqtt
from pymodbus.client import ModbusTcpClient


def main() -> int:
    argv = sys.argv[1:]
    if "--config" in argv:
        i = argv.index("--config")
        config = argv[i + 1]
        del argv[i:i + 2]
        os.environ.setdefault("PYDANTIC_DISABLE_PLUGINS", "__all__")
        try:
            from guidelube.lazy import defer_import
        except ImportError:  # a guidelube from before it (a before/after comparison)
            pass
        else:
            defer_import("importlib.metadata", functions=("entry_points",))
        from guidelube.config import load_config

        load_config(config)
    sys.argv[1:] = argv
    host, port, period, plan = sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), sys.argv[4]
    blocks = json.loads(plan)
    client = ModbusTcpClient(host, port=port, timeout=1.0)
    client.connect()
    mqttc = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2, client_id="floor",
                        protocol=mqtt.MQTTv5)  # the controller link's default
    if len(sys.argv) > 5:
        connected = threading.Event()
        mqttc.on_connect = lambda *a: connected.set()
        mqttc.connect(host, int(sys.argv[5]))
        mqttc.loop_start()
        connected.wait(10.0)
    read = {
        "coil": client.read_coils,
        "discrete_input": client.read_discrete_inputs,
        "input_register": client.read_input_registers,
        "holding_register": client.read_holding_registers,
    }
    print("ready", flush=True)
    next_poll = time.monotonic()
    while True:
        for b in blocks:
            read[b["function"]](b["start"], count=b["count"], device_id=b["device_id"])
        next_poll += period
        time.sleep(max(0.0, next_poll - time.monotonic()))


if __name__ == "__main__":
    sys.exit(main())
