"""Test helpers of the MQTT part: a real Mosquitto on a free port, an independent subscriber,
and (run as a script) a box harness that runs the real outbox + link in a child process.

The broker is /usr/sbin/mosquitto with its own config in a temp directory: never the
system's broker, never a fixed port (other engineers run tests at the same time).
"""

from __future__ import annotations

import contextlib
import getpass
import json
import os
import shutil
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import paho.mqtt.client as mqtt
from paho.mqtt.enums import CallbackAPIVersion, MQTTProtocolVersion

MOSQUITTO = shutil.which("mosquitto") or "/usr/sbin/mosquitto"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_port(port: int, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", port), 0.2):
            return
        time.sleep(0.02)
    raise RuntimeError(f"mosquitto did not listen on {port}")


# Every broker and subscriber started and not yet stopped: tests/conftest.py stops what a
# test left (a fixture whose set-up failed after starting a broker never reaches its
# `finally`) and fails that test as leaking.
RUNNING: list[Any] = []


class Broker:
    """A Mosquitto process with its own config; stop() and start() keep the same port.
    A context manager too: `with Broker(d) as b:` stops it whatever happens."""

    def __enter__(self) -> Broker:
        if self.proc is None:
            self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def __init__(
        self,
        directory: Path,
        extra_conf: str = "",
        port: int | None = None,
        listener_conf: str | None = None,
        persist: bool = False,
    ) -> None:
        self.persist = persist
        self.dir = directory
        self.dir.mkdir(parents=True, exist_ok=True)
        self.port = port or free_port()
        self.extra_conf = extra_conf
        self.listener_conf = listener_conf
        self.proc: subprocess.Popen[bytes] | None = None
        self.log_path = self.dir / "mosquitto.log"

    def conf_text(self) -> str:
        if self.listener_conf is not None:
            return self.listener_conf.replace("{port}", str(self.port))
        # started as root, mosquitto drops to the user "mosquitto", which can read neither
        # pytest's private temp directory nor write its persistence file there
        return (
            f"user {getpass.getuser()}\n"
            f"listener {self.port} 127.0.0.1\n"
            "allow_anonymous true\n"
            # never drop QoS 1 messages for a slow test subscriber (the default queue is
            # 1000 per client, and a burst after an outage can be longer)
            "max_queued_messages 0\n"
            + (
                f"persistence true\npersistence_location {self.dir}/\n"
                if self.persist
                else "persistence false\n"
            )
            + f"{self.extra_conf}\n"
        )

    def start(self) -> None:
        """Start and make sure it is OUR mosquitto that listens: other suites pick free
        ports at the same time, and a port taken between free_port() and the bind would
        otherwise connect the tests to someone else's server."""
        fixed = self._started_once if hasattr(self, "_started_once") else False
        for _attempt in range(5):
            conf = self.dir / "mosquitto.conf"
            conf.write_text(self.conf_text())
            log = open(self.log_path, "ab")  # noqa: SIM115 - closed in stop()
            self._log = log
            self.proc = subprocess.Popen([MOSQUITTO, "-c", str(conf)], stdout=log, stderr=log)
            try:
                wait_port(self.port)
                time.sleep(0.05)  # a failed bind exits at once
                if self.proc.poll() is None:
                    self._started_once = True
                    RUNNING.append(self)
                    return
            except RuntimeError:
                pass
            self.stop()
            if not fixed and self.listener_conf is None:
                self.port = free_port()  # lost the race for that port: take another
            else:
                time.sleep(0.5)  # a restart on its own port: wait for it to be free
        raise RuntimeError(f"mosquitto failed: {self.log_path.read_text()[-2000:]}")

    def stop(self) -> None:
        if self in RUNNING:
            RUNNING.remove(self)
        if self.proc is not None:
            self.proc.terminate()
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
            self.proc = None
            self._log.close()


@dataclass
class Received:
    topic: str
    payload: bytes
    retain: bool
    properties: Any = None

    def json(self) -> Any:
        return json.loads(self.payload)


@dataclass
class Subscriber:
    """An independent paho client (not the link's code) that records what it receives."""

    port: int
    topics: list[str]
    client_id: str = ""
    messages: list[Received] = field(default_factory=list)
    username: str | None = None
    password: str | None = None
    tls: dict[str, Any] | None = None
    # keep the session (and queued QoS 1 messages) across a broker restart
    persistent: bool = False

    def __post_init__(self) -> None:
        self._lock = threading.Lock()
        self._subscribed = threading.Event()
        self.client = mqtt.Client(
            CallbackAPIVersion.VERSION2,
            client_id=self.client_id or f"sub-{os.getpid()}-{id(self)}",
            protocol=MQTTProtocolVersion.MQTTv5,
        )
        if self.username:
            self.client.username_pw_set(self.username, self.password)
        if self.tls:
            self.client.tls_set(**self.tls)
        self.client.on_message = self._on_message
        self.client.on_connect = self._on_connect
        self.client.on_subscribe = lambda *a: self._subscribed.set()

    def _on_connect(self, client: Any, userdata: Any, flags: Any, rc: Any, props: Any) -> None:
        for t in self.topics:
            client.subscribe(t, qos=1)

    def _on_message(self, client: Any, userdata: Any, msg: Any) -> None:
        with self._lock:
            self.messages.append(
                Received(msg.topic, bytes(msg.payload), bool(msg.retain), msg.properties)
            )

    def start(self) -> Subscriber:
        if self.persistent:
            from paho.mqtt.packettypes import PacketTypes
            from paho.mqtt.properties import Properties

            props = Properties(PacketTypes.CONNECT)
            props.SessionExpiryInterval = 3600
            self.client.reconnect_delay_set(0.05, 0.5)
            self.client.connect("127.0.0.1", self.port, 30, clean_start=False, properties=props)
            self.client.loop_start()
            RUNNING.append(self)
            if not self._subscribed.wait(10):
                raise RuntimeError("subscriber did not subscribe")
            return self
        self.client.connect("127.0.0.1", self.port, 30)
        self.client.loop_start()
        RUNNING.append(self)
        if not self._subscribed.wait(10):
            raise RuntimeError("subscriber did not subscribe")
        return self

    def stop(self) -> None:
        if self in RUNNING:
            RUNNING.remove(self)
        if self.client is None:
            return  # stopped already
        self.client.disconnect()
        self.client.loop_stop()
        # paho keeps its wake-up socket pair until the client object goes: drop it now, so
        # that a test still holding this subscriber (its messages) holds no sockets
        self.client = None  # type: ignore[assignment]

    def on(self, suffix: str) -> list[Received]:
        with self._lock:
            return [m for m in self.messages if m.topic.endswith(suffix)]

    def wait_for(self, predicate: Any, timeout_s: float = 20.0) -> None:
        """Wait (real time, for the network) until predicate(self) is true."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self._lock:
                snapshot = list(self.messages)
            if predicate(snapshot):
                return
            time.sleep(0.02)
        raise AssertionError(f"timed out; received {len(self.messages)} messages")


def publish_once(
    port: int,
    topic: str,
    payload: bytes | str,
    *,
    retain: bool = False,
    properties: Any = None,
    **auth: Any,
) -> None:
    c = mqtt.Client(CallbackAPIVersion.VERSION2, protocol=MQTTProtocolVersion.MQTTv5)
    if auth.get("username"):
        c.username_pw_set(auth["username"], auth.get("password"))
    if auth.get("tls"):
        c.tls_set(**auth["tls"])
    c.connect("127.0.0.1", port, 30)
    c.loop_start()
    info = c.publish(topic, payload, qos=1, retain=retain, properties=properties)
    info.wait_for_publish(10)
    c.disconnect()
    c.loop_stop()


@contextlib.contextmanager
def running(proc_args: list[str], **kw: Any) -> Iterator[subprocess.Popen[bytes]]:
    p = subprocess.Popen(proc_args, **kw)
    try:
        yield p
    finally:
        if p.poll() is None:
            p.kill()
        p.wait(10)


# -- the box harness (python tests/mqtt_helpers.py box PORT DB MACHINE N PERIOD_S) ---------


def _box_main(argv: list[str]) -> int:
    """A child process that runs the real outbox + link and produces lube events.

    Each event is enqueued and committed before its number is printed on stdout, so the
    parent knows that every printed seq is durable. Used by the kill -9 tests while the
    controller's own process is not part of this test.
    """
    import sqlite3

    from guidelube.config.mqtt import MqttConfig
    from guidelube.mqtt.link import MqttLink
    from guidelube.state.outbox import create_schema, enqueue

    port, db, machine, n, period = int(argv[0]), argv[1], argv[2], int(argv[3]), float(argv[4])
    cfg = MqttConfig(host="127.0.0.1", port=port, reconnect_min_s=0.05, reconnect_max_s=0.2)
    conn = sqlite3.connect(db, isolation_level=None)
    conn.execute("PRAGMA journal_mode=WAL")
    conn.execute("PRAGMA synchronous=FULL")
    create_schema(conn)
    link = MqttLink(cfg, site="s1", machine=machine, outbox_path=db)
    link.publish_state({"mode": "smart"})
    link.start()
    for _ in range(n):
        conn.execute("BEGIN IMMEDIATE")
        seq = enqueue(
            conn,
            "lube",
            {"time": time.time(), "mode": "smart", "level": 2, "pri_s": 15, "oil_ml": 27.0},
            machine=machine,
        )
        conn.execute("COMMIT")
        print(seq, flush=True)
        link.wake()
        time.sleep(period)
    print("done", flush=True)
    time.sleep(3600)  # wait to be killed or terminated
    return 0


def _box_forker_main(argv: list[str]) -> int:
    """The box harness as a fork server, for the tests that kill it many times: imports once,
    then for each `fork FIFO` line on stdin forks a child that runs _box_main(argv) with its
    stdout on FIFO and answers the child's pid; `reap PID` waits for that child and answers
    the signal that ended it (0 for an exit). Each child is a process of its own, killed -9
    like any other, only without paying the interpreter's start-up and imports again."""
    import sqlite3  # noqa: F401 (what _box_main imports, loaded before any fork)

    from guidelube.config.mqtt import MqttConfig  # noqa: F401
    from guidelube.mqtt.link import MqttLink  # noqa: F401
    from guidelube.mqtt.outbox import create_schema, enqueue  # noqa: F401

    for line in sys.stdin:
        cmd, _, arg = line.strip().partition(" ")
        if cmd == "fork":
            sys.stdout.flush()
            pid = os.fork()
            if pid == 0:  # the child: the box, its stdout on the FIFO
                try:
                    fd = os.open(arg, os.O_WRONLY)
                    os.dup2(fd, 1)
                    os.close(fd)
                    _box_main(argv)
                finally:
                    os._exit(0)
            print(pid, flush=True)
        elif cmd == "reap":
            _, status = os.waitpid(int(arg), 0)
            print(os.WTERMSIG(status) if os.WIFSIGNALED(status) else 0, flush=True)
    return 0


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "box":
        sys.exit(_box_main(sys.argv[2:]))
    if len(sys.argv) > 1 and sys.argv[1] == "box-forker":
        sys.exit(_box_forker_main(sys.argv[2:]))


# -- a box simulator: the link plus a small command handler built on the real rollout -----


class BoxHandler:
    """A controller stand-in for tests of command effects: mode, job, and signed model
    updates through guidelube.rollout (every outcome an outbox event, as the controller
    does). Runs inline on the link's thread (MqttLink(handler=...))."""

    def __init__(
        self,
        models_dir: Path,
        trust: Any,
        machine: str,
        *,
        trial_cycles: int = 2,
        machine_type: str = "okuma-lb15-ii",
    ) -> None:
        from guidelube.rollout import Rollout

        self.machine = machine
        self.mode = "smart"
        self.link: Any = None
        self.rollout = Rollout(
            models_dir, trust, machine_type=machine_type, trial_cycles=trial_cycles, time=time.time
        )

    def _event(self, outcome: Any) -> None:
        if self.link is not None:
            self.link.outbox.enqueue(
                "rollout", dict(outcome.to_event(), time=time.time()), machine=self.machine
            )
            self.link.wake()

    def handle_command(self, name: str, args: dict[str, Any]) -> dict[str, Any]:
        from guidelube.signing import EnvelopeRejected

        if name == "mode":
            self.mode = args["mode"]
            return {"mode": self.mode}
        if name == "fis-update":
            try:
                outcome = self.rollout.offer(args["envelope"])
            except EnvelopeRejected as exc:
                from guidelube.rollout import rejected_outcome

                self._event(rejected_outcome(exc))
                raise
            self._event(outcome)
            return outcome.to_event()
        if name == "fis-rollback":
            outcome = self.rollout.rollback(args["slot"])
            self._event(outcome)
            return outcome.to_event()
        from guidelube.errors import GuidelubeError

        raise GuidelubeError(f"{name}: not handled by this test box")

    def pump_cycle(self, healthy: bool) -> list[Any]:
        """What the loop does between and after pump cycles."""
        outcomes = list(self.rollout.apply_staged()) + list(self.rollout.record_cycle(healthy))
        for o in outcomes:
            self._event(o)
        return outcomes
