"""The I/O modules' register tables as their manuals print them: an independent model.

The simulator's module emulation and the tests' expectations come from here, not from the
device profiles (guidelube/profiles/*.json): a profile is the box's reading of a manual, and
a simulator built as the profile's exact inverse only proves that the code agrees with
itself. These tables are transcribed from the manuals in their own words and numbers:
addresses as printed (the Modicon reference numbers 00001 / 10001 / 30001 / 40001 are
1-based where the manual prints them so; WAGO prints register addresses in hex, 0-based),
names as printed. `tests/test_io_manual_tables.py` compares every profile with its table
and fails where they disagree.

How a printed reference becomes a PDU address on the wire is a reading of its own, stated
once here (`pdu_address`): the Modicon convention, 40001 is holding register 0, 30001 input
register 0, 10001 discrete input 0, 00001 coil 0. For the ADAM-6000 family that reading is
not settled (the manual's own examples read one higher): the profiles and this model take the
convention, and `io verify` is where a module settles it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True)
class Printed:
    """One row (or run of rows) of a manual's Modbus table, as printed."""

    reference: int | str  # 40001 / "0x1000": what the manual prints
    name: str  # the manual's own words
    channels: int = 1  # consecutive channels the row covers
    words_per_channel: int = 1  # registers each channel takes (2 for a float)
    note: str = ""
    # the word order the manual states for a multi-word value ("Hi word first": ABCD)
    word_order: str | None = None
    # for a hex (WAGO) address: the table it is in, when not the holding registers
    function: str | None = None


@dataclass(frozen=True)
class Manual:
    """A module's manual, as far as the box uses it."""

    model: str
    source: str
    rows: dict[str, Printed]
    notes: list[str] = field(default_factory=list)


def pdu_address(reference: int | str) -> tuple[str, int]:
    """(function, 0-based PDU address) of a printed reference: a Modicon number (00001 coil
    0, 10001 discrete input 0, 30001 input register 0, 40001 holding register 0), or a WAGO
    hex register address ("0x1000": holding register 4096)."""
    if isinstance(reference, str):
        return "holding_register", int(reference, 16)
    if 1 <= reference <= 9999:
        return "coil", reference - 1
    if 10001 <= reference <= 19999:
        return "discrete_input", reference - 10001
    if 30001 <= reference <= 39999:
        return "input_register", reference - 30001
    if 40001 <= reference <= 49999:
        return "holding_register", reference - 40001
    raise ValueError(f"{reference}: not a Modicon reference number")


# ---------------------------------------------------------------------------- WAGO
# WAGO-I/O-SYSTEM 750 ETHERNET couplers (750-352 manual v1.3.0 pp. 173-176; 750-341 manual
# section 6.5.1, "Watchdog (Fieldbus failure)"). Register addresses printed in hex; the
# manual prints the Modicon number beside each (0x1000 = "MODBUS Address 404097").
WAGO_750_352 = Manual(
    model="WAGO 750-352 / 750-341 ETHERNET fieldbus coupler",
    source="WAGO 750-352 manual v1.3.0, MODBUS Functions, watchdog registers pp. 173-176; "
    "WAGO 750-341 manual 6.5.1.1 Watchdog (Fieldbus failure), 6.5.1.2 Watchdog Register",
    rows={
        "WD_TIME": Printed("0x1000", "Watchdog time, WD_TIME", note="100 ms per digit; "
                           "0 switches the watchdog off; not writable while it runs"),
        "WD_FCM_1_16": Printed("0x1001", "Watchdog function coding mask, function code "
                               "1...16, WD_FCM_1_16", note="bit 0 = function code 1, bit 1 "
                               "= function code 2, ...; not writable while it runs"),
        "WD_FCM_17_32": Printed("0x1002", "Watchdog function coding mask, function code "
                                "17...32, WD_FCM_17_32"),
        "WD_TRIGGER": Printed("0x1003", "Watchdog-Trigger, WD_TRIGGER", note="the writing "
                              "of a non zero value will trigger the watchdog; triggered each "
                              "time the contents are modified; values following each other "
                              "must differ"),
        "WD_AC_TRG_TIME": Printed("0x1004", "Minimum current trigger time, WD_AC_TRG_TIME"),
        "WD_AC_STOP_MASK": Printed("0x1005", "Stop Watchdog, WD_AC_STOP_MASK",
                                   note="0xAAAA followed by 0x5555 stops it"),
        "WD_RUNNING": Printed("0x1006", "While watchdog is running, WD_RUNNING",
                              note="0x0000 not active, 0x0001 active, 0x0002 exhausted"),
        "WD_RESTART": Printed("0x1007", "Restart watchdog, WD_RESTART", note="0x1 restarts "
                              "it; if it was stopped before the overrun, it is not restarted"),
        "WD_AC_STOP_SIMPLE": Printed("0x1008", "Simply stop watchdog, WD_AC_STOP_SIMPLE",
                                     note="0xAA55 or 0x55AA stops it; an existing watchdog "
                                     "fault is reset"),
        "output image": Printed("0x0000", "process image of the output bits, written from "
                                "0x0000", function="coil"),
        "output read-back": Printed("0x0200", "process image of the output bits, read back "
                                    "from 0x0200", function="coil"),
    },
    notes=[
        "To activate it: set the time (0x1000), then the function code mask (0x1001), "
        "finally change the Watchdog-Trigger register (0x1003) to a non-zero value to start "
        "the timer (750-341 manual 6.5.1.1).",
        "If the watchdog times out, the fieldbus controller answers all following MODBUS "
        "TCP/IP requests with the exception code 0x0004 (Slave Device Failure) "
        "(750-341 manual 6.5.1.1).",
    ],
)
WAGO_RUNNING = {"not active": 0, "active": 1, "exhausted": 2}
WAGO_STOP_SIMPLE_VALUES = (0xAA55, 0x55AA)
WAGO_TIME_UNIT_S = 0.1

# ---------------------------------------------------------------------------- Advantech
ADAM_6017 = Manual(
    model="Advantech ADAM-6017",
    source="Advantech ADAM-6000 Series User Manual, I/O Modbus Mapping Table, ADAM-6017",
    rows={
        "AI value": Printed(40001, "AI Value", channels=8),
        "DO value": Printed(17, "DO Value", channels=2),
        "AI type code": Printed(40201, "AI type code (input range)", channels=8,
                                note="the range code of each channel, read to check it"),
    },
)
ADAM_6018 = Manual(
    model="Advantech ADAM-6018",
    source="Advantech ADAM-6000 Series User Manual, I/O Modbus Mapping Table, ADAM-6018",
    rows={
        "AI value": Printed(40001, "AI Value", channels=8),
        "DO value": Printed(17, "DO Value", channels=8),
        "Burn out": Printed(121, "Burn out flag", channels=8,
                            note="1 when the channel cannot detect the thermocouple signal"),
        "AI type code": Printed(40201, "AI type code (input range)", channels=8),
    },
    notes=["ADAM-4000/6000 data format: under range reads 0x0000, over range 0xFFFF."],
)
ADAM_6060 = Manual(
    model="Advantech ADAM-6060",
    source="Advantech ADAM-6000 Series User Manual, I/O Modbus Mapping Table, ADAM-6060",
    rows={
        "DI value": Printed(1, "DI Value", channels=6),
        "Relay value": Printed(17, "Relay output value", channels=6),
    },
)
# ADAM-6000 manual, Data Formats and I/O Ranges: the type codes of the ranges the profiles
# name (hex, as printed)
ADAM_RANGE_CODES = {
    "+-10V": 0x08, "+-5V": 0x09, "+-1V": 0x0A, "+-500mV": 0x0B, "+-150mV": 0x0C,
    "0-20mA": 0x0D, "4-20mA": 0x07,
    "J": 0x0E, "K": 0x0F, "T": 0x10, "E": 0x11, "R": 0x12, "S": 0x13, "B": 0x14,
}

# ---------------------------------------------------------------------------- Moxa
MOXA_E1214 = Manual(
    model="Moxa ioLogik E1214",
    source="Moxa ioLogik E1200 Series User's Manual, Modbus/TCP Default Address Mappings, E1214",
    rows={
        "DO value": Printed(1, "DO (relay) Value", channels=6, note="0x0000-0x0005"),
        "DI value": Printed(10001, "DI Value", channels=6, note="0x0000-0x0005"),
    },
)
MOXA_E1240 = Manual(
    model="Moxa ioLogik E1240",
    source="Moxa ioLogik E1200 Series User's Manual, Modbus/TCP Default Address Mappings, "
    "E1240 Modbus Mapping",
    rows={
        "AI value": Printed(30001, "Read AI Value", channels=8, note="0x0000-0x0007"),
        "AI scaling value": Printed(30009, "Read AI Scaling Value Hi/Low (float)", channels=8,
                                    words_per_channel=2, note="0x0008-0x0017, Hi word first",
                                    word_order="ABCD"),
        "AI mode": Printed(40025, "AI Mode", channels=8, note="0x0018-0x001F"),
        "AI status": Printed(30061, "Read AI Current Mode Status", channels=8,
                             note="0x003C-0x0043: 0 normal, 1 burn-out, 2 over range, "
                             "3 under range"),
    },
)
# E1240 AI mode codes (web console / AI Mode register): the modes the box relies on
MOXA_E1240_AI_MODES = {"0-10V": 0, "4-20mA": 1, "0-20mA": 2, "4-20mA burn-out": 4}
MOXA_E1240_BURN_OUT_MA = 2.0  # the web console's default burn-out value

# which manual a profile was transcribed from, by its (vendor, model) prefix
MANUAL_OF_MODEL = {
    ("WAGO", "750-352"): WAGO_750_352,
    ("Advantech", "ADAM-6017"): ADAM_6017,
    ("Advantech", "ADAM-6018"): ADAM_6018,
    ("Advantech", "ADAM-6060"): ADAM_6060,
    ("Moxa", "ioLogik E1214"): MOXA_E1214,
    ("Moxa", "ioLogik E1240"): MOXA_E1240,
}


def manual_for(vendor: str, model: str) -> Manual | None:
    """The manual of a module named by a profile's vendor and model, if this model has it."""
    for (v, prefix), manual in MANUAL_OF_MODEL.items():
        if vendor == v and model.startswith(prefix):
            return manual
    return None


def wago_register(name: str) -> int:
    """A WAGO watchdog register's PDU address, from the manual's table."""
    return pdu_address(WAGO_750_352.rows[name].reference)[1]


# where each profile's blocks sit in their manual's table: (group or block, row name)
PROFILE_ROWS: dict[str, dict[str, str]] = {
    "adam-6017": {"ai": "AI value", "do": "DO value"},
    "adam-6018": {"tc": "AI value", "do": "DO value", "tc.status": "Burn out"},
    "adam-6060": {"di": "DI value", "relay": "Relay value"},
    "moxa-e1214": {"relay": "DO value", "di": "DI value"},
    "moxa-e1240": {"ai": "AI scaling value", "ai_raw": "AI value", "ai.status": "AI status"},
    "wago-750-352-lube": {
        "relay": "output image", "relay.readback": "output read-back",
        "watchdog.timeout": "WD_TIME", "watchdog.mask": "WD_FCM_1_16",
        "watchdog.trigger": "WD_TRIGGER", "watchdog.status": "WD_RUNNING",
        "watchdog.restart": "WD_RESTART", "watchdog.clear": "WD_AC_STOP_SIMPLE",
    },
}


def disagreements(profile: Any, manual: Manual, rows: dict[str, str]) -> list[str]:
    """Where a profile's blocks differ from its manual's table (empty: they agree)."""
    out: list[str] = []

    def at(what: str, function: str, address: int, row_name: str, count: int | None = None,
           stride: int | None = None, word_order: str | None = None) -> None:
        row = manual.rows[row_name]
        fn, addr = pdu_address(row.reference)
        fn = row.function or fn
        if (function, address) != (fn, addr):
            out.append(f"{profile.id} {what}: {function} {address}, but the manual's "
                       f"{row.reference} ({row.name}) is {fn} {addr}")
        if count is not None and row.channels > 1 and count != row.channels:
            out.append(f"{profile.id} {what}: {count} channels, the manual has {row.channels}")
        if stride is not None and stride != row.words_per_channel:
            out.append(f"{profile.id} {what}: stride {stride}, the manual's {row.name} takes "
                       f"{row.words_per_channel} word(s) per channel")
        if row.word_order is not None and word_order is not None and word_order != row.word_order:
            out.append(f"{profile.id} {what}: word order {word_order}, the manual says "
                       f"{row.word_order} ({row.note})")

    for key, row_name in rows.items():
        group_name, _, part = key.partition(".")
        if group_name == "watchdog":
            wd = profile.watchdog
            if wd is None:
                out.append(f"{profile.id}: no watchdog, the manual has {row_name}")
                continue
            address = {
                "timeout": wd.timeout_address, "trigger": wd.trigger_address,
                "status": wd.status_address,
                "restart": wd.restart.address if wd.restart else None,
                "clear": wd.clear.address if wd.clear else None,
                "mask": next((w.address for w in (*wd.before, *wd.after)
                              if w.address not in (wd.timeout_address, wd.trigger_address)),
                             None),
            }[part]
            if address is None:
                out.append(f"{profile.id} watchdog {part}: missing (manual: {row_name})")
                continue
            at(f"watchdog {part}", "holding_register", address, row_name)
            continue
        g = profile.groups[group_name]
        if part == "status":
            assert g.status is not None
            at(f"group {group_name} status", g.status.function, g.status.address, row_name,
               stride=None)
        elif part == "readback":
            at(f"group {group_name} read-back", g.readback_function, g.readback_address,
               row_name)
        else:
            at(f"group {group_name}", g.function, g.address, row_name, g.count, g.stride,
               g.word_order)
    return out
