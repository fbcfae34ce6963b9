"""Shadow mode on MQTT without a broker: the lube event of a shadow cycle, as the outbox
stores it (the bytes the link sends), carries the would-be decision, every number rounded
to the resolution its schema declares, and validates against schemas/mqtt; the retained
state's shadow summary validates too."""

from __future__ import annotations

import json
import re
import sqlite3
from pathlib import Path

import jsonschema
import pytest
from guidelube.core.resolution import LUBE_DECIMALS, SHADOW_DECIMALS
from guidelube.mqtt.payloads import LubeEvent, ShadowDecision, StatePayload
from guidelube.state import StateStore, outbox
from guidelube.state.shadow import shadow_ledger, shadow_state

SCHEMAS = Path(__file__).resolve().parents[1] / "schemas" / "mqtt"
F32_FEED = 0.10000000149011612  # 0.1 read from a PLC as a float32


def _resolution_decimals(description: str | None) -> int | None:
    """The decimals of the resolution a schema description ends with (`..., 0.01`)."""
    found = re.findall(r", (1|0\.0*1)(?=$|[:)])", description or "")
    if not found:
        return None
    return 0 if found[-1] == "1" else len(found[-1]) - 2


@pytest.mark.parametrize(("model", "decimals"), [(LubeEvent, LUBE_DECIMALS),
                                                  (ShadowDecision, SHADOW_DECIMALS)])
def test_rounding_tables_are_the_resolutions_the_schema_declares(model, decimals):
    declared = {name: _resolution_decimals(f.description)
                for name, f in model.model_fields.items()}
    assert {k: v for k, v in declared.items() if v is not None} == decimals


def test_shadow_lube_event_carries_the_would_be_decision_rounded_and_valid(tmp_path):
    event = {
        "time": 1_800_000_000.123, "cycle_no": 7, "mode": "ordinary", "run_mode": "shadow",
        "level": None, "pri_s": 30.0, "base_pri_s": 30.0, "ratio": 1.0, "on_s": 30.0000012,
        "oil_ml": 54.0000036, "status": "completed", "speed_rpm": 1000.0000001,
        "doc_mm": 0.5, "feed_mm_rev": F32_FEED, "im_a": 1.2345678901234567,
        "dry_current_a": 1.2109999999999999, "dry_friction_n": 517.8333333333334,
        "reasons": [], "run_s": 90.04999, "baseline_ml": 54.0,
        "shadow": {"level": 1, "base_pri_s": 10.0, "ratio": 0.9834567890123, "pri_s":
                   9.834567890123, "oil_ml": 5.9007407340738, "mode": "smart",
                   "pause_s": 60.0, "unmargined_level": 1, "friction_margin_n": 0.0,
                   "margin_raised": False},
    }
    conn = sqlite3.connect(tmp_path / "o.db")
    outbox.create_schema(conn)
    outbox.enqueue(conn, "lube", event, machine="lathe-1")
    conn.commit()
    (payload,) = [json.loads(r[0]) for r in conn.execute("SELECT payload FROM outbox")]
    conn.close()
    assert payload["feed_mm_rev"] == 0.1 and payload["im_a"] == 1.235
    assert payload["dry_friction_n"] == 517.8 and payload["oil_ml"] == 54.0
    assert payload["shadow"]["pri_s"] == 9.83 and payload["shadow"]["oil_ml"] == 5.9
    assert payload["shadow"]["level"] == 1 and payload["shadow"]["ratio"] == 0.9835
    # no number carries more figures than its resolution
    assert "0000000149" not in json.dumps(payload)
    LubeEvent.model_validate(payload)
    schema = json.loads((SCHEMAS / "event-lube.schema.json").read_text())
    jsonschema.validate(payload, schema)
    bad = dict(payload, shadow=dict(payload["shadow"], level=9))
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(bad, schema)


def test_retained_state_shadow_summary_validates(tmp_path):
    from test_shadow_ledger import NOW, _cycle, _smart

    store = StateStore(tmp_path / "s.db")
    assert store.shadow_summary(NOW) is None  # before a shadow cycle: no `shadow`
    _cycle(store, 1, NOW - 600, _smart(1, 10.0), [])
    _cycle(store, 2, NOW - 300, None, ["ordinary fallback: no valid current_z model"])
    summary = store.shadow_summary(NOW)
    assert summary == shadow_state(shadow_ledger(store.conn, NOW))
    store.close()
    assert summary["cycles"] == 1 and summary["undecided"] == 1
    state = {"machine": "lathe-1", "site": "s", "online": True, "status": "online",
             "time": NOW, "shadow": summary}
    StatePayload.model_validate(state)
    jsonschema.validate(state, json.loads((SCHEMAS / "state.schema.json").read_text()))
