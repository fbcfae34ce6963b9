"""The recorder: events, telemetry and state from the broker into the fleet store, in batches.

Several recorders can share the load through an MQTT 5 shared subscription
($share/GROUP/...): the broker gives each message to one member of the group. A recorder's
session persists at the broker (clean_start false, a session expiry), so messages published
while it was down are delivered when it comes back.

A batch is committed when it holds `batch_size` messages or when its first message is
`batch_s` old, whichever comes first; its messages are acknowledged (PUBACK, paho's manual
ack) only after the commit, so a recorder that dies or loses its database mid-batch leaves
them with the broker, which delivers them again. A message is acknowledged only on the
connection it came on: after paho reconnects, a held batch's packet ids belong to the lost
connection (the broker sends those messages again, or, when it lost the session, may give
the ids to new messages); and a broker that lost the session is subscribed to again. Events are at-least-once: the store keys
them by event id and event time and ignores a duplicate (see fleet.store), which also makes
two recorders writing the same event harmless.
"""

from __future__ import annotations

import json
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import paho.mqtt.client as mqtt
from guidelube.errors import GuidelubeError
from guidelube.mqtt import topics

from guidelube_tools.fleet.connection import BrokerOptions, FleetClient
from guidelube_tools.fleet.store import (
    EARLIEST,
    LATEST,
    Batch,
    EventRow,
    PostgresStore,
    SqliteStore,
    StateRow,
    TelemetryRow,
    Written,
    compact,
    event_from_body,
    open_store,
    redact,
)

__all__ = ["SqliteStore", "PostgresStore", "open_store", "record", "parse_message"]

Row = EventRow | TelemetryRow | StateRow


def _name_ok(v: Any) -> bool:
    return isinstance(v, str) and 0 < len(v) <= 64


def _time_ok(t: Any) -> bool:
    return (isinstance(t, int | float) and not isinstance(t, bool)
            and EARLIEST <= float(t) < LATEST)


def _int_ok(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and 0 <= v < 2**63


def parse_message(topic: str, payload: bytes, received_at: float,
                  payload_mode: str = "compact") -> Row | None:
    """The row for one message, or None when it is not a well-formed event, telemetry or
    state (a recorder counts those as ignored and never stores them)."""
    parsed = topics.parse(topic)
    if parsed is None:
        return None
    try:
        body = json.loads(payload)
        # what PostgreSQL cannot store (NUL, a lone surrogate) would refuse the whole batch
        # again at every redelivery: such a message is ignored here. Both can only come as
        # escapes (JSON has no raw control characters), so most messages skip the check.
        if b"\\u" in payload and _unstorable(body):
            return None
    except (ValueError, UnicodeError, RecursionError):
        return None
    if not isinstance(body, dict) or not _time_ok(body.get("time")):
        return None
    t = float(body["time"])
    if parsed.kind == "state":
        if not isinstance(body.get("online"), bool):
            return None
        return StateRow(site=parsed.site, machine=parsed.machine, time=t,
                        online=body["online"], payload=body)
    if not _int_ok(body.get("seq")):
        return None
    seq = int(body["seq"])
    if parsed.kind == "telemetry":
        level = body.get("level")
        return TelemetryRow(
            site=parsed.site, machine=parsed.machine, seq=seq, time=t,
            level=level if isinstance(level, int) and _int_ok(level) and level < 32768 else None,
            pri_s=_float(body.get("pri_s")), im_a=_float(body.get("im_a")),
            payload=compact(body, payload_mode) or {},
        )
    if parsed.kind != "event" or parsed.name not in ("lube", "alarm", "rollout"):
        return None
    if not _name_ok(body.get("event_id")):
        return None
    if parsed.name == "lube" and not _amount_ok(body.get("oil_ml")):
        return None  # a lube event's oil is what it is for
    return event_from_body(
        body, event_id=body["event_id"], site=parsed.site, machine=parsed.machine,
        kind=parsed.name, seq=seq, time=t, mode=_mode(parsed.name, body),
        oil_ml=body.get("oil_ml"),
        received_at=received_at, payload_mode=payload_mode,
    )


def _mode(kind: str, body: dict[str, Any]) -> Any:
    """A lube event's mode for the oil figures: a shadow cycle (the timer pumped while the box
    recorded smart's decision: `run_mode` shadow) is its own mode, `shadow`."""
    if kind == "lube" and body.get("run_mode") == "shadow":
        return "shadow"
    return body.get("mode")


def _unstorable(body: Any) -> bool:
    try:
        return "\\u0000" in json.dumps(body, ensure_ascii=False).encode("utf-8").decode()
    except UnicodeError:
        return True


MAX_AMOUNT = 1e9  # ml or s: far above any real pump cycle, far below the rollup's integers


def _amount_ok(v: Any) -> bool:
    return (isinstance(v, int | float) and not isinstance(v, bool)
            and 0 <= float(v) <= MAX_AMOUNT)


def _float(v: Any) -> float | None:
    return float(v) if isinstance(v, int | float) and not isinstance(v, bool) else None


def _write_isolating(store: PostgresStore | SqliteStore, batch: Batch,
                     counts: dict[str, int]) -> Written:
    """Write the batch; when the database refuses its data (a value out of a column's
    range), write its rows one by one and leave out (count as ignored) those it refuses,
    so that one bad message cannot stop every recorder at every redelivery. Any other
    error (the database down, a permission) is raised: nothing is acknowledged."""
    try:
        return store.write(batch)
    except Exception as exc:
        if not _is_data_error(exc):
            raise
    new: list[str] = []
    dup = tele = states = 0
    for row in [*batch.events, *batch.telemetry, *batch.states]:
        one = Batch()
        getattr(one, {EventRow: "events", TelemetryRow: "telemetry",
                      StateRow: "states"}[type(row)]).append(row)
        try:
            w = store.write(one)
        except Exception as exc:
            if not _is_data_error(exc):
                raise
            counts["ignored"] += 1
            if isinstance(row, EventRow):
                batch.events.remove(row)
            continue
        new += w.new_event_ids
        dup += w.duplicates
        tele += w.telemetry
        states += w.states
    return Written(new, dup, tele, states)


def _is_data_error(exc: Exception) -> bool:
    try:
        import psycopg
    except ImportError:  # pragma: no cover - SQLite only
        return False
    return isinstance(exc, psycopg.errors.DataError)


@dataclass(frozen=True)
class Received:
    mid: int
    qos: int
    topic: str
    payload: bytes
    generation: int  # the connection it came on (FleetClient.ack)


class _Counts(dict[str, int]):
    def events(self) -> int:
        return self["stored"] + self["duplicates"]


def record(
    opts: BrokerOptions,
    store: PostgresStore | SqliteStore,
    *,
    group: str = "guidelube-recorders",
    site: str = "+",
    shared: bool = True,
    max_events: int | None = None,
    duration_s: float | None = None,
    batch_size: int = 1000,
    batch_s: float = 0.5,
    prune_every_s: float = 3600.0,
    on_event: Callable[[EventRow, bool], None] | None = None,
    on_batch: Callable[[int], None] | None = None,
    on_counts: Callable[[dict[str, int]], None] | None = None,
    stop: threading.Event | None = None,
    ready: threading.Event | None = None,
) -> dict[str, int]:
    """Record until max_events events arrived (stored or duplicates), duration_s passed, or
    stop is set; the last partial batch is committed (and acknowledged) before returning.
    Returns the counts: stored, duplicates, ignored, telemetry, states, batches, stale (stored
    but not acknowledged: received on a connection that was lost before their commit)."""
    inbox: queue.Queue[Received] = queue.Queue()

    def on_message(msg: mqtt.MQTTMessage, generation: int) -> None:
        inbox.put(Received(msg.mid, msg.qos, msg.topic, bytes(msg.payload), generation))

    stop = stop or threading.Event()
    opts = replace(opts, client_id=opts.client_id or f"guidelube-recorder-{group}")
    client = FleetClient(opts, on_message, clean_start=False, session_expiry_s=7 * 86400,
                         manual_ack=True, receive_maximum=min(65535, 2 * batch_size),
                         with_generation=True)
    counts = _Counts(stored=0, duplicates=0, ignored=0, telemetry=0, states=0, batches=0,
                     stale=0)
    payload_mode = store.settings.get("payload", "compact")
    pending: list[Received] = []

    def flush() -> None:
        if not pending:
            return
        batch = Batch()
        now = time.time()
        for m in pending:
            row = parse_message(m.topic, m.payload, now, payload_mode)
            if isinstance(row, EventRow):
                batch.events.append(row)
            elif isinstance(row, TelemetryRow):
                batch.telemetry.append(row)
            elif isinstance(row, StateRow):
                batch.states.append(row)
            else:
                counts["ignored"] += 1
        try:
            written = _write_isolating(store, batch, counts)
        except Exception as exc:
            # nothing acknowledged: the broker keeps the batch and delivers it again
            first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
            raise GuidelubeError(
                f"cannot store a batch of {len(pending)} message(s) in {redact(store.url)}: "
                f"{first} (none acknowledged: the broker delivers them again)"
            ) from None
        for m in pending:
            if m.qos and not client.ack(m.mid, m.qos, m.generation):
                counts["stale"] += 1  # stored; the broker sends it again or lost it
        new = set(written.new_event_ids)
        counts["stored"] += len(new)
        counts["duplicates"] += len(batch.events) - len(new)
        counts["telemetry"] += written.telemetry
        counts["states"] += written.states
        counts["batches"] += 1
        if on_event is not None:
            for e in batch.events:
                on_event(e, e.event_id in new)  # a duplicate inside one batch counts once new
                new.discard(e.event_id)
        if on_batch is not None:
            on_batch(len(pending))
        if on_counts is not None:
            on_counts(dict(counts))
        pending.clear()

    try:
        root = f"{topics.ROOT}/{site}/+"
        for suffix in ("event/#", "telemetry", "state"):
            client.subscribe(f"$share/{group}/{root}/{suffix}" if shared else f"{root}/{suffix}")
        if ready is not None:
            ready.set()  # the broker confirmed the subscriptions
        if on_counts is not None:
            on_counts(dict(counts))  # the first line: subscribed
        store.prune(time.time())
        next_prune = time.monotonic() + prune_every_s
        end = time.monotonic() + duration_s if duration_s is not None else None
        first_at = 0.0
        pending_events = 0
        try:
            while not stop.is_set():
                now = time.monotonic()
                if end is not None and now >= end:
                    break
                if max_events is not None and counts.events() + pending_events >= max_events:
                    break
                wait = 0.1 if not pending else max(0.0, min(0.1, first_at + batch_s - now))
                try:
                    m = inbox.get(timeout=wait)
                except queue.Empty:
                    m = None
                if m is not None:
                    if not pending:
                        first_at = time.monotonic()
                    pending.append(m)
                    pending_events += "/event/" in m.topic
                if pending and (len(pending) >= batch_size
                                or time.monotonic() - first_at >= batch_s):
                    flush()
                    pending_events = 0
                if time.monotonic() >= next_prune:
                    store.prune(time.time())
                    next_prune = time.monotonic() + prune_every_s
        except KeyboardInterrupt:
            pass  # Ctrl-C: commit what was received, then stop
        flush()
    finally:
        client.close()
    return dict(counts)
