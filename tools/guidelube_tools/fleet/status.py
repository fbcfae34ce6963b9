"""Fleet status from the retained `state` messages: one row per machine."""

from __future__ import annotations

import json
import threading
import time
from typing import Any

import paho.mqtt.client as mqtt
from guidelube.mqtt import topics
from guidelube.mqtt.payloads import StatePayload
from pydantic import ValidationError

from guidelube_tools.fleet.connection import BrokerOptions, FleetClient


def collect_states(
    opts: BrokerOptions, *, site: str = "+", wait_s: float = 1.0
) -> dict[str, dict[str, Any]]:
    """The retained state of every machine: {"site/machine": state}. Malformed ones are
    reported with `error` instead of being dropped silently."""
    found: dict[str, dict[str, Any]] = {}
    lock = threading.Lock()
    last = [time.monotonic()]

    def on_message(msg: mqtt.MQTTMessage) -> None:
        parsed = topics.parse(msg.topic)
        if parsed is None or parsed.kind != "state":
            return
        key = f"{parsed.site}/{parsed.machine}"
        try:
            state = StatePayload.model_validate_json(msg.payload).model_dump(mode="json")
        except ValidationError as exc:
            state = {
                "machine": parsed.machine,
                "site": parsed.site,
                "error": f"bad state: {exc.errors()[0]['msg']}",
            }
        with lock:
            found[key] = state
            last[0] = time.monotonic()

    client = FleetClient(opts, on_message)
    try:
        client.subscribe(f"{topics.ROOT}/{site}/+/state")
        # retained messages arrive right after SUBACK; stop once they have stopped coming
        deadline = time.monotonic() + wait_s
        while time.monotonic() < deadline:
            time.sleep(0.05)
            with lock:
                if found and time.monotonic() - last[0] > min(0.3, wait_s):
                    break
    finally:
        client.close()
    return dict(sorted(found.items()))


def stored_states(db: str, *, site: str = "+") -> dict[str, dict[str, Any]]:
    """The last state of every machine as the recorders stored it (`guidelube_state_last`):
    what `fleet status --db` shows when the broker cannot be reached."""
    from guidelube_tools.fleet.store import is_postgres, open_store

    if not is_postgres(db):
        from pathlib import Path

        from guidelube.errors import InputError

        if not Path(db).exists():
            raise InputError(f"--db {db}: no such file")
    store = open_store(db, create=False)
    try:
        found = {}
        for payload in store.last_states(None if site == "+" else site):
            try:
                state = StatePayload.model_validate(payload).model_dump(mode="json")
            except ValidationError as exc:
                state = {"machine": payload.get("machine"), "site": payload.get("site"),
                         "error": f"bad state: {exc.errors()[0]['msg']}"}
            found[f"{state.get('site')}/{state.get('machine')}"] = state
    finally:
        store.close()
    return dict(sorted(found.items()))


def _model_label(m: dict[str, Any]) -> str:
    """v3 for a rolled-out model; the model's name or the start of its id for one from the
    config (it has no roll-out version)."""
    if m.get("version") is not None:
        return f"v{m['version']}"
    if m.get("status") not in (None, "ok", "active", "trial"):
        return "invalid"
    return str(m.get("name") or (m.get("model_id") or "")[:12] or "?")


def status_rows(states: dict[str, dict[str, Any]]) -> list[dict[str, Any]]:
    rows = []
    for key, s in states.items():
        models = s.get("models") or {}
        rows.append(
            {
                "site": s.get("site", key.split("/")[0]),
                "machine": s.get("machine", key.split("/")[-1]),
                "online": bool(s.get("online")),
                "mode": s.get("mode"),
                "effective_mode": s.get("effective_mode"),
                "models": {
                    slot: (m.get("version"), m.get("status"), _model_label(m))
                    for slot, m in sorted(models.items())
                },
                "alarms": list(s.get("alarms") or []),
                "oil_today_ml": s.get("oil_today_ml"),
                "reservoir_ml": s.get("reservoir_ml"),
                "refill_days": s.get("refill_days"),
                "since": s.get("time"),
                "error": s.get("error"),
            }
        )
    return rows


def to_json(rows: list[dict[str, Any]]) -> str:
    out = []
    for r in rows:
        r = dict(r)
        r["models"] = {k: {"version": v[0], "status": v[1], "label": v[2]}
                       for k, v in r["models"].items()}
        out.append(r)
    return json.dumps(out, indent=1)
