"""An `[io]` wiring made for a chosen set of device profiles (`guidelube sim --profiles`).

Given module profiles in order (say moxa-e1240, adam-6018, moxa-e1214), each becomes a device
(ids 1, 2, 3, ...) and the signals the controller knows are placed on the first free
channels of the right kind, in the order of the profiles:

    analog inputs        z_current, x_current, spindle_current
    thermocouple inputs  temp_ta, temp_tb, temp_tc, temp_td, then ambient_temp
    relay outputs        pump_relay, alarm_output (digital outputs when no relays)
    digital inputs       pressure_switch, low_level_switch

plus the lathe's PLC (device 10: cutting conditions as in the default wiring). A current
goes on the input range that resolves it finest: a clamp voltage (0.01 V/A for the feed
axes, 0.1 V/A for the spindle) on a voltage range that holds the span, or a 4-20 mA (0-20
mA) transmitter over 0-15 A (spindle 0-10 A). The wiring is returned as the same
dictionary a config file's [io] table gives, so it can be written out for the controller
(`--write-config`) and validated by the controller's own IoConfig.
"""

from __future__ import annotations

from typing import Any

from guidelube.errors import ConfigError
from guidelube.io.profiles import RawRange, load_profile

from guidelube_tools.toml_write import dumps

PLC_DEVICE_ID = 10
# (signal, span in amperes, clamp volts per ampere)
CURRENTS = (("z_current", 15.0, 0.01), ("x_current", 15.0, 0.01), ("spindle_current", 10.0, 0.1))
TEMPERATURES = ("temp_ta", "temp_tb", "temp_tc", "temp_td", "ambient_temp")
OUTPUTS = ("pump_relay", "alarm_output")
SWITCHES = ("pressure_switch", "low_level_switch")
REQUIRED = ("z_current", "pump_relay")


def _plc(bus: str) -> tuple[dict[str, Any], dict[str, dict[str, Any]]]:
    device = {"bus": bus, "device_id": PLC_DEVICE_ID}
    signals: dict[str, dict[str, Any]] = {}
    for name, addr, unit in (
        ("spindle_speed", 100, "rpm"),
        ("feed", 102, "mm/rev"),
        ("depth_of_cut", 104, "mm"),
    ):
        signals[name] = {
            "device": "plc",
            "function": "holding_register",
            "address": addr,
            "data_type": "float32",
            "word_order": "CDAB",
            "unit": unit,
        }
    signals["cutting"] = {"device": "plc", "function": "discrete_input", "address": 0}
    return device, signals


def _current_channel(
    ranges: dict[str, RawRange], span_a: float, volts_per_a: float
) -> tuple[str, float, float] | None:
    """(range name, scale, offset) resolving the current finest, or None."""
    best: tuple[float, str, float, float] | None = None
    for name, rng in ranges.items():
        (r0, r1), (e0, e1) = rng.raw, rng.eng
        lo, hi = min(e0, e1), max(e0, e1)
        per_count = abs(e1 - e0) / abs(r1 - r0)
        if rng.unit == "V":
            if not (lo <= 0.0 and hi >= span_a * volts_per_a):
                continue
            scale, offset = 1.0 / volts_per_a, 0.0
            res_a = per_count / volts_per_a
        elif rng.unit == "mA" and (lo, hi) in ((4.0, 20.0), (0.0, 20.0)):
            scale = span_a / (hi - lo)
            offset = -lo * scale
            res_a = per_count * scale
        else:
            continue
        if best is None or res_a < best[0]:
            best = (res_a, name, scale, offset)
    return None if best is None else (best[1], best[2], best[3])


def wiring_for_profiles(
    profile_ids: list[str], host: str = "127.0.0.1", port: int = 5020
) -> dict[str, Any]:
    """The [io] table serving the controller's signals on these modules."""
    if not profile_ids:
        raise ConfigError("--profiles: give at least one profile")
    bus = "sim"
    io: dict[str, Any] = {
        "buses": {bus: {"type": "tcp", "host": host, "port": port}},
        "devices": {},
        "signals": {},
    }
    # the queues of signals still to place, per channel kind
    currents = list(CURRENTS)
    temps = list(TEMPERATURES)
    outputs = list(OUTPUTS)
    switches = list(SWITCHES)
    names_used: dict[str, int] = {}
    spare_outputs: list[tuple[str, str, int]] = []  # digital outputs, if relays run out
    for i, pid in enumerate(profile_ids, start=1):
        profile = load_profile(pid)  # ProfileError (one line) for an unknown id
        k = names_used.get(pid, 0)
        names_used[pid] = k + 1
        dev = pid if k == 0 else f"{pid}.{k + 1}"
        if i >= PLC_DEVICE_ID:
            raise ConfigError("--profiles: at most 9 modules (device 10 is the PLC)")
        io["devices"][dev] = {"bus": bus, "device_id": i, "profile": pid}
        for gname, g in profile.groups.items():
            for ch in range(g.count):
                where = {"device": dev, "group": gname, "channel": ch}
                if g.kind == "analog_input" and currents:
                    name, span, vpa = currents[0]
                    chosen = _current_channel(g.ranges, span, vpa)
                    if chosen is None:
                        break  # this group cannot carry a current
                    currents.pop(0)
                    rng, scale, offset = chosen
                    sig = {**where, "input_range": rng, "scale": scale, "unit": "A"}
                    if offset:
                        sig["offset"] = offset
                    sig.update(valid_min=0.0, valid_max=span)
                    io["signals"][name] = sig
                elif g.kind == "thermocouple_input" and temps:
                    name = temps.pop(0)
                    sig = {**where, "unit": "C"}
                    if g.ranges and "K" in g.ranges:
                        sig["input_range"] = "K"
                    sig.update(valid_min=-10.0 if name == "ambient_temp" else 0.0, valid_max=50.0)
                    io["signals"][name] = sig
                elif g.kind == "relay_output" and outputs:
                    io["signals"][outputs.pop(0)] = where
                elif g.kind == "digital_output":
                    spare_outputs.append((dev, gname, ch))
                elif g.kind == "digital_input" and switches:
                    io["signals"][switches.pop(0)] = where
    for dev, gname, ch in spare_outputs:
        if not outputs:
            break
        io["signals"][outputs.pop(0)] = {"device": dev, "group": gname, "channel": ch}
    for name in REQUIRED:
        if name not in io["signals"]:
            kind = "an analog input" if name == "z_current" else "a relay or digital output"
            raise ConfigError(
                f"--profiles {','.join(profile_ids)}: no module has {kind} for {name}"
            )
    plc, plc_signals = _plc(bus)
    io["devices"]["plc"] = plc
    io["signals"].update(plc_signals)
    return io


def io_to_toml(io: dict[str, Any], header: str = "") -> str:
    """[io] profile_dir (when set) and the [io.buses.*], [io.devices.*], [io.signals.*]
    tables (flat values only)."""
    out: dict[str, Any] = {k: io[k] for k in ("profile_dir",) if io.get(k) is not None}
    out.update({t: io[t] for t in ("buses", "devices", "signals")})
    return dumps({"io": out}, header)
