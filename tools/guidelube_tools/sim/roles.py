"""Which of the simulator's signals (sim_io.toml) plays which role in the controller's
`[controller.signals]`: the one map the demo and the tests wire a controller with."""

from __future__ import annotations

from typing import Any

SIGNAL_ROLES: dict[str, Any] = {
    "z_current": "z_current", "x_current": "x_current", "spindle_current": "spindle_current",
    "temperatures": ["temp_ta", "temp_tb", "temp_tc", "temp_td"],
    "ambient_temperature": "ambient_temp", "pump_relay": "pump_relay",
    "pressure_switch": "pressure_switch", "low_level": "low_level_switch",
    "alarm_output": "alarm_output", "plc_speed": "spindle_speed", "plc_doc": "depth_of_cut",
    "plc_feed": "feed", "plc_cutting": "cutting",
}

