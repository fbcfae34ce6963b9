"""The outbox is state's (guidelube.state.outbox: storage knows no network); the MQTT link
reads it. Re-exported here for code written before it moved."""

from __future__ import annotations

from guidelube.state.outbox import (
    FillAlarm,
    Outbox,
    OutboxRow,
    create_schema,
    enqueue,
)

__all__ = ["FillAlarm", "Outbox", "OutboxRow", "create_schema", "enqueue"]
