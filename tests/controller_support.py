"""Helpers for the controller's tests: models that reproduce the source's tables, a config.

`grid_model` builds a zero-order FIS with triangular MFs peaking at the source's grid
values, so at each of the 48 grid points exactly one rule fires with weight 1 and the model
returns the table value: I_dry and F_dry at the five validation levels are the source's.
It stands in for the trainer's faithful models where a test must not depend on training.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

from guidelube.fis import FisModel, save_fis
from guidelube_tools.sim.roles import SIGNAL_ROLES
from guidelube_tools.toml_write import dumps

SOURCE_DATA = Path(__file__).resolve().parent.parent / "tools" / "guidelube_tools" / "sim" / "data"
INPUTS = (("speed_rpm", "rpm"), ("doc_mm", "mm"), ("feed_mm_rev", "mm/rev"))
LEVELS = [  # (speed, doc, feed) of the source's five validation levels (table 6)
    (1000.0, 0.5, 0.1), (750.0, 0.5, 0.25), (500.0, 1.0, 0.25), (500.0, 1.5, 0.4),
    (250.0, 1.5, 0.5),
]
SOURCE_PRI_S = [10.0, 15.0, 20.0, 24.0, 28.0]
SOURCE_OIL_ML = [18.0, 27.0, 36.0, 43.2, 50.4]


def _tri(points: list[float], k: int) -> list[float]:
    lo = points[k - 1] if k > 0 else points[0] - 1.0
    hi = points[k + 1] if k + 1 < len(points) else points[-1] + 1.0
    return [lo, points[k], hi]


def grid_model(csv_path: Path, target: str, role: str, out_name: str) -> dict[str, Any]:
    rows = list(csv.DictReader(csv_path.open()))
    axes = [sorted({float(r[name]) for r in rows}) for name, _ in INPUTS]
    table = {tuple(float(r[n]) for n, _ in INPUTS): float(r[target]) for r in rows}
    if role == "current":  # the source's typo: E23 and E28 read 315 for 3.15 A
        table = {k: (v / 100 if v > 100 else v) for k, v in table.items()}
    inputs = [
        {"name": name, "unit": unit, "range": [axis[0], axis[-1]],
         "mfs": [{"name": f"mf{k + 1}", "type": "trimf", "params": _tri(axis, k)}
                 for k in range(len(axis))]}
        for (name, unit), axis in zip(INPUTS, axes, strict=True)
    ]
    consequents = [[table[(s, d, f)]] for s in axes[0] for d in axes[1] for f in axes[2]]
    return {
        "format": "guidelube-fis", "format_version": 1, "name": out_name, "role": role,
        "axis": "z", "inputs": inputs,
        # the training targets' span, as the trainer writes it (a model needs one)
        "output": {"name": out_name, "unit": "N" if role == "friction" else "A",
                   "range": [min(table.values()), max(table.values())]},
        "order": 0, "rules": {"grid": True, "consequents": consequents},
        "provenance": {"trainer": "tests.controller_support.grid_model"},
    }


def write_models(directory: Path) -> tuple[Path, Path]:
    directory.mkdir(parents=True, exist_ok=True)
    f = directory / "friction.json"
    i = directory / "current.json"
    save_fis(FisModel.model_validate(grid_model(
        SOURCE_DATA / "table_4_6_friction.csv", "FKZ_N", "friction", "F_dry_N")), f)
    save_fis(FisModel.model_validate(grid_model(
        SOURCE_DATA / "table_5_1_current.csv", "IZ_A", "current", "I_dry_A")), i)
    return f, i


def dump(obj: Any) -> str:
    return json.dumps(obj, indent=1, default=str)


class ScriptedMachine:
    """A scripted signal source for the loop's logic tests: a test sets the values and the
    qualities; writes to coils are kept. Integration tests use the real Modbus adapter
    against the simulator instead; this exists so that the loop's decisions can be checked
    over hours of simulated time in well under a second."""

    def __init__(self, clock: Any, *, cut_s: float = 60.0, gap_s: float = 20.0) -> None:
        from guidelube.io.quality import Quality, Reading

        self._Reading, self._Quality = Reading, Quality
        self.clock = clock
        self.cut_s, self.gap_s = cut_s, gap_s
        self.im_a = 2.47
        self.idle_a = 0.3
        # every signal base_config names has a value (a configured signal that is never
        # read is a fault the controller alarms on)
        self.values: dict[str, Any] = {"pressure": False, "low_level": False, "TC": 24.0,
                                       "TD": 24.0}
        self.bad: dict[str, str] = {}  # signal -> quality name
        self.coils: dict[str, bool] = {"pump_relay": True, "alarm_output": False}
        self.writes: list[tuple[float, str, bool]] = []
        self.pressure_follows_pump = True
        self.moving = True
        self.closed = False

    def z_current(self, t: float) -> float:
        if not self.moving:
            return 0.0
        phase = t % (self.cut_s + self.gap_s)
        return self.im_a if phase < self.cut_s else self.idle_a

    def read_all(self, *, force: bool = False) -> dict[str, Any]:
        t = self.clock.time()
        vals = dict(self.values)
        vals["z_current"] = self.z_current(t)
        if self.pressure_follows_pump:
            vals["pressure"] = self.coils["pump_relay"]
        out = {}
        for name, v in vals.items():
            if name in self.bad:
                out[name] = self._Reading(name, None, "", self._Quality(self.bad[name]), t,
                                          "scripted fault")
            else:
                out[name] = self._Reading(name, v, "", self._Quality.good, t)
        return out

    def write_coil(self, name: str, on: bool) -> Any:
        self.coils[name] = on
        self.writes.append((self.clock.time(), name, on))
        return self._Reading(name, on, "", self._Quality.good, self.clock.time())

    def close(self) -> None:
        self.closed = True


def base_config(tmp_path: Path, **sections: dict[str, Any]) -> Any:
    from guidelube.config import parse_config

    f, i = write_models(tmp_path / "models")
    data: dict[str, Any] = {
        "models": {"friction_z": str(f), "current_z": str(i)},
        "state": {"db_path": str(tmp_path / "state.db")},
        "cutting": {"source": "command", "detect_current_a": 1.0, "detect_min_s": 5.0,
                    "spike_max_s": 0.0},
        "pump": {"min_off_s": 0.0, "pressure_alarm_s": 8.0},
        "supervision": {"over_temperature_c": 45.0},
        "controller": {"poll_period_s": 1.0, "signals": {
            "z_current": "z_current", "pump_relay": "pump_relay",
            "pressure_switch": "pressure", "low_level": "low_level",
            "alarm_output": "alarm_output", "temperatures": ["TC", "TD"]}},
    }
    for k, v in sections.items():
        data.setdefault(k, {}).update(v)
    return parse_config(data, "test.toml")


SIM_IO_TOML = (Path(__file__).resolve().parent.parent / "tools" / "guidelube_tools" / "sim"
               / "sim_io.toml")
SIM_SIGNALS = SIGNAL_ROLES  # the simulator's wiring, role by role (sim/roles.py)


def sim_io_data() -> dict[str, Any]:
    import tomllib

    return tomllib.loads(SIM_IO_TOML.read_text())


def sim_controller_data(tmp_path: Path, port: int, **sections: dict[str, Any]) -> dict[str, Any]:
    """A controller config (as a dict) wired to the simulator's registers on `port`."""
    f, i = write_models(tmp_path / "models")
    data = sim_io_data()
    data["io"]["buses"]["sim"]["port"] = port
    data.update({
        "machine": {"site": "test", "machine_id": "lathe-1"},
        "models": {"friction_z": str(f), "current_z": str(i)},
        "state": {"db_path": str(tmp_path / "state.db")},
        "cutting": {"source": "plc"},
        "pump": {"min_off_s": 2.0},
        "controller": {"poll_period_s": 2.0, "signals": dict(SIM_SIGNALS)},
    })
    deep_update(data, sections)
    return data


def deep_update(base: dict[str, Any], extra: dict[str, Any]) -> None:
    for k, v in extra.items():
        if isinstance(v, dict) and isinstance(base.get(k), dict):
            deep_update(base[k], v)
        else:
            base[k] = v


toml_dumps = dumps  # the tools' TOML writer, for the configs the tests write


