"""A Sparkplug B host application of the tests' own, written from the Eclipse Sparkplug 3.0
specification (not from the box's metric table): it subscribes to spBv1.0/#, decodes every
payload with the .proto, and checks the edge-node rules as each message arrives:
- an NBIRTH before any NDATA of a session, with seq 0 and a bdSeq metric, every metric
  named, with a datatype, and aliases unique;
- NDATA metrics by alias only, every alias one the last NBIRTH defined;
- seq of NBIRTH/NDATA gapless per session, 0..255 wrapping;
- an NDEATH carries the bdSeq of the last NBIRTH and no seq.
Violations are collected (`errors`), not raised inside paho's thread."""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from typing import Any

import paho.mqtt.client as mqtt
from guidelube.sparkplug import sparkplug_b_pb2 as pb
from paho.mqtt.enums import CallbackAPIVersion


def value_of(metric: Any) -> Any:
    if metric.is_null:
        return None
    kind = metric.WhichOneof("value")
    return getattr(metric, kind) if kind else None


@dataclass
class Seen:
    kind: str
    node: str
    seq: int | None
    bdseq: int | None
    metrics: dict[str, Any]  # name -> value (NDATA: resolved through the birth's aliases)
    at: float = field(default_factory=time.monotonic)


class SparkplugHost:
    def __init__(self, port: int, group: str) -> None:
        self.group = group
        self.port = port
        self.seen: list[Seen] = []
        self.errors: list[str] = []
        self._aliases: dict[str, dict[int, str]] = {}
        self._seq: dict[str, int | None] = {}
        self._bdseq: dict[str, int | None] = {}
        self._lock = threading.Lock()
        self.client = mqtt.Client(CallbackAPIVersion.VERSION2, client_id=f"host-{id(self)}")
        self.client.on_message = self._on_message
        self.client.on_connect = lambda c, *a: c.subscribe("spBv1.0/#", qos=1)

    def start(self) -> SparkplugHost:
        self.client.connect("127.0.0.1", self.port, 30)
        self.client.loop_start()
        deadline = time.monotonic() + 10
        while not self.client.is_connected():
            assert time.monotonic() < deadline, "host did not connect"
            time.sleep(0.02)
        time.sleep(0.2)  # the SUBACK
        return self

    def stop(self) -> None:
        if self.client is None:
            return
        self.client.disconnect()
        self.client.loop_stop()
        self.client = None  # paho's wake-up socket pair goes with the client object

    def _on_message(self, client: Any, userdata: Any, msg: Any) -> None:
        parts = msg.topic.split("/")
        if len(parts) != 4 or parts[0] != "spBv1.0" or parts[1] != self.group:
            return
        kind, node = parts[2], parts[3]
        if kind in ("NCMD", "STATE"):
            return
        p = pb.Payload()
        try:
            p.ParseFromString(msg.payload)
        except Exception as exc:  # noqa: BLE001
            self._err(f"{kind}: undecodable: {exc}")
            return
        with self._lock:
            self._check(kind, node, p)

    def _err(self, text: str) -> None:
        self.errors.append(text)

    def _check(self, kind: str, node: str, p: Any) -> None:
        seq = p.seq if p.HasField("seq") else None
        metrics: dict[str, Any] = {}
        bdseq = None
        if kind == "NBIRTH":
            aliases: dict[int, str] = {}
            for m in p.metrics:
                if not m.name:
                    self._err("NBIRTH: a metric without a name")
                if not m.HasField("datatype"):
                    self._err(f"NBIRTH: {m.name} without a datatype")
                if m.HasField("alias"):
                    if m.alias in aliases:
                        self._err(f"NBIRTH: alias {m.alias} used twice")
                    aliases[m.alias] = m.name
                metrics[m.name] = value_of(m)
            bdseq = metrics.get("bdSeq")
            if seq != 0:
                self._err(f"NBIRTH seq {seq}, not 0")
            if bdseq is None:
                self._err("NBIRTH without bdSeq")
            if "Node Control/Rebirth" not in metrics:
                self._err("NBIRTH without Node Control/Rebirth")
            self._aliases[node] = aliases
            self._seq[node] = seq
            self._bdseq[node] = bdseq
        elif kind == "NDATA":
            if node not in self._aliases:
                self._err("NDATA before any NBIRTH")
                return
            last = self._seq.get(node)
            if last is None or seq != (last + 1) % 256:
                self._err(f"NDATA seq {seq} after {last}")
            self._seq[node] = seq
            for m in p.metrics:
                if m.name:
                    self._err(f"NDATA metric by name {m.name!r}, not by alias")
                name = self._aliases[node].get(m.alias)
                if name is None:
                    self._err(f"NDATA alias {m.alias} not in the NBIRTH")
                    continue
                metrics[name] = value_of(m)
        elif kind == "NDEATH":
            values = {m.name: value_of(m) for m in p.metrics}
            bdseq = values.get("bdSeq")
            if seq is not None:
                self._err("NDEATH with a seq")
            if bdseq != self._bdseq.get(node):
                self._err(f"NDEATH bdSeq {bdseq} != last NBIRTH's {self._bdseq.get(node)}")
            self._aliases.pop(node, None)
            self._seq[node] = None
        self.seen.append(Seen(kind, node, seq, bdseq, metrics))

    def of(self, kind: str) -> list[Seen]:
        with self._lock:
            return [s for s in self.seen if s.kind == kind]

    def wait_for(self, predicate: Any, timeout_s: float = 30.0) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if predicate(self):
                return
            time.sleep(0.05)
        raise AssertionError(f"timed out; seen {[(s.kind, s.seq, s.bdseq) for s in self.seen]}")

    def command(self, node: str, metrics: dict[str, tuple[int, Any]]) -> None:
        """NCMD: name -> (datatype, value), as a host sends it (by name)."""
        p = pb.Payload(timestamp=int(time.time() * 1000))
        for name, (dtype, value) in metrics.items():
            m = p.metrics.add(name=name, datatype=dtype)
            if isinstance(value, bool):
                m.boolean_value = value
            elif isinstance(value, str):
                m.string_value = value
            else:
                m.double_value = float(value)
        self.client.publish(f"spBv1.0/{self.group}/NCMD/{node}", p.SerializeToString(), qos=1)
