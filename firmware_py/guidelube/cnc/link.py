"""The file between the bridge and the controller: one JSON document, replaced atomically
(write beside it, fsync, rename) at every sample, so the controller reads a whole one or
the previous one. The controller judges it: too old (the bridge is gone or stalled), or
`ok` false (the CNC is gone, a session stalled, a unit refused), or a value null: that
condition is unknown, which falls back to ordinary mode, announced; never an old value kept
in force."""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

MAX_BYTES = 64 * 1024


def default_path(db_path: str | Path) -> Path:
    return Path(db_path).with_name("cnc.json")


def path_for(cfg: Any, config_dir: Path) -> Path:
    """The link file of a box's config: [cnc] link_file, else cnc.json beside the state
    database (both relative to the config's folder)."""
    if cfg.cnc is not None and cfg.cnc.link_file:
        p = Path(cfg.cnc.link_file)
        return p if p.is_absolute() else config_dir / p
    db = Path(cfg.state.db_path)
    return default_path(db if db.is_absolute() else config_dir / db)


def write(path: Path, doc: dict[str, Any]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    data = json.dumps(doc, allow_nan=False, separators=(",", ":")).encode()
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


@dataclass(frozen=True)
class CncView:
    """What the controller takes from the bridge this tick."""

    speed_rpm: float | None
    feed_mm_rev: float | None
    doc_mm: float | None  # from [cnc] programs for the active program
    program: str | None
    cutting: bool | None
    problem: str | None  # why the CNC's values are unknown now (None: they are good)
    spindle_stopped: bool = False  # read good, and the spindle stands (speed 0)


def _num(v: Any) -> float | None:
    if isinstance(v, bool) or not isinstance(v, int | float):
        return None
    f = float(v)
    return f if math.isfinite(f) and f > 0 else None


def read(path: Path, now: float, stale_after_s: float) -> CncView:
    """The bridge's last document judged at wall time `now` (the injected clock)."""
    try:
        with open(path, "rb") as f:
            raw = f.read(MAX_BYTES + 1)
    except FileNotFoundError:
        return CncView(None, None, None, None, None, "CNC bridge not running (no link file)")
    except OSError as exc:
        return CncView(None, None, None, None, None, f"CNC link file unreadable: {exc.strerror}")
    try:
        if len(raw) > MAX_BYTES:
            raise ValueError("too large")
        doc = json.loads(raw)
        if not isinstance(doc, dict):
            raise ValueError("not an object")
        t = float(doc["time"])
    except (ValueError, KeyError, TypeError):
        return CncView(None, None, None, None, None, "CNC link file damaged")
    age = now - t
    if not math.isfinite(age) or age > stale_after_s:
        return CncView(None, None, None, None, None,
                       f"CNC bridge stale ({age:.0f} s since its last sample)")
    if age < -stale_after_s:
        # a sample from the future (the wall clock stepped back after it was written, or
        # a file not written by the bridge) would never grow old: unknown, not fresh
        return CncView(None, None, None, None, None,
                       f"CNC link file stamped {-age:.0f} s in the future (the clock "
                       "stepped back?): not trusted")
    program = doc.get("program") if isinstance(doc.get("program"), str) else None
    cutting = doc.get("cutting") if isinstance(doc.get("cutting"), bool) else None
    if doc.get("ok") is not True:
        why = str(doc.get("problem") or "CNC not read")[:200]
        return CncView(None, None, None, program, None, why)
    speed = doc.get("speed_rpm")
    stopped = isinstance(speed, int | float) and not isinstance(speed, bool) and speed == 0
    return CncView(_num(speed), _num(doc.get("feed_mm_rev")),
                   _num(doc.get("doc_mm")), program, cutting, None, stopped)
