"""Durable controller state (SQLite): see store.py."""

from guidelube.state.store import (
    CycleEnd,
    StateStore,
    local_day,
    open_for_controller,
    open_readonly,
    reservoir_forecast,
)

__all__ = ["CycleEnd", "StateStore", "local_day", "open_for_controller", "open_readonly", "reservoir_forecast"]
