"""What a stop could not write, and how the next start learns of it.

A stop whose state database still fails (a full disk) loses the changes kept in memory
(state/kept.py): the cycle records of phases that pumped, their event/lube payloads. The stop
says so: each such change is one journal line of JSON at priority err (`describe` makes it),
and it leaves a marker for the next start, which raises `records_lost` from it.

The marker has to be written when the disk is full, so its space is taken at start: a file
of MARKER_BYTES blanks beside the state database (`NAME.unwritten`), which the stop
overwrites in place (no new block needed) and the next start blanks again. Where that
fails too (a read-only remount), the stop writes it to the service's runtime directory
($RUNTIME_DIRECTORY, systemd's RuntimeDirectory=: a tmpfs that outlives the process).
"""

from __future__ import annotations

import dataclasses
import inspect
import json
import logging
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

log = logging.getLogger("guidelube.state.store")

MARKER_BYTES = 4096
# arguments left out of a change's journal line: the serialised cycle state is the
# controller's working state, not a record (and kilobytes of it)
_LEFT_OUT = frozenset({"self", "cycle_state"})


def describe(fn: Callable[..., Any], args: tuple[Any, ...],
             kwargs: dict[str, Any]) -> dict[str, Any]:
    """A kept write as a JSON-able record: {"unwritten": method, argument: value...}."""
    try:
        bound = inspect.signature(fn).bind(*args, **kwargs)
    except TypeError:
        return {"unwritten": fn.__name__, "args": [_plain(a) for a in args[1:]]}
    out: dict[str, Any] = {"unwritten": fn.__name__}
    for name, value in bound.arguments.items():
        if name not in _LEFT_OUT:
            out[name] = _plain(value)
    return out


def _plain(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return dataclasses.asdict(value)
    return value


def line(record: dict[str, Any]) -> str:
    return json.dumps(record, default=str)  # "unwritten" first: what the change was


def cycles_of(records: list[dict[str, Any]]) -> list[int]:
    """The cycle numbers whose record (start or end) is among `records`, in order."""
    seen: list[int] = []
    for r in records:
        end = r.get("end")
        no = end.get("cycle_no") if isinstance(end, dict) else r.get("cycle_no")
        if isinstance(no, int) and no not in seen:
            seen.append(no)
    return sorted(seen)


def marker_path(db: Path) -> Path:
    return db.with_name(db.name + ".unwritten")


def runtime_marker(db: Path) -> Path | None:
    runtime = os.environ.get("RUNTIME_DIRECTORY", "").split(":")[0]
    return Path(runtime) / (db.name + ".unwritten") if runtime else None


def reserve(db: Path) -> None:
    """Take the marker's space now, while the disk has some: MARKER_BYTES blanks (an existing
    marker of that size, perhaps holding a loss not yet raised, is left as it is)."""
    path = marker_path(db)
    try:
        if path.exists() and path.stat().st_size == MARKER_BYTES:
            return
        if path.exists() and path.read_bytes().strip():
            # a marker of another size that holds something (an editor or `cp` rewrote it,
            # or garbage): a loss not yet raised; read first, clear_marker makes its room
            return
        with open(path, "wb") as f:
            f.write(b" " * MARKER_BYTES)
            f.flush()
            os.fsync(f.fileno())
    except OSError as exc:
        log.warning("%s: no room kept for the unwritten-changes marker (%s)", path,
                    exc.strerror or exc)


def _overwrite(path: Path, data: bytes) -> None:
    """`data` padded with blanks to MARKER_BYTES, written over the reserved file in place."""
    fd = os.open(path, os.O_WRONLY | os.O_CLOEXEC)  # no O_CREAT, no O_TRUNC: its own blocks
    try:
        if os.fstat(fd).st_size != MARKER_BYTES:
            raise OSError(f"not the reserved {MARKER_BYTES} bytes")
        os.pwrite(fd, data.ljust(MARKER_BYTES, b" "), 0)
        os.fsync(fd)
    finally:
        os.close(fd)


def write_marker(db: Path, summary: dict[str, Any]) -> Path | None:
    """Leave `summary` for the next start; where it went, or None (said at err)."""
    data = json.dumps(summary, default=str, sort_keys=True).encode()
    if len(data) > MARKER_BYTES:  # the cycle list is the only thing that grows
        cycles = summary.get("cycles") or []
        short = dict(summary, cycles=cycles[:8] + cycles[-8:], cycles_cut=len(cycles))
        data = json.dumps(short, default=str, sort_keys=True).encode()[:MARKER_BYTES]
    failures = []
    try:
        _overwrite(marker_path(db), data)
        return marker_path(db)
    except OSError as exc:
        failures.append(f"{marker_path(db)}: {exc.strerror or exc}")
    runtime = runtime_marker(db)
    if runtime is not None:
        try:
            runtime.write_bytes(data)
            return runtime
        except OSError as exc:
            failures.append(f"{runtime}: {exc.strerror or exc}")
    log.error("no marker of the unwritten changes could be left for the next start (%s): "
              "only this journal says they were lost", "; ".join(failures) or
              "no runtime directory")
    return None


def read_marker(db: Path) -> dict[str, Any] | None:
    """What the last stop could not write (its summary), or None."""
    for path in (marker_path(db), runtime_marker(db)):
        if path is None:
            continue
        try:
            text = path.read_bytes().strip()
        except OSError:
            continue
        if not text:
            continue
        try:
            got = json.loads(text)
        except ValueError:
            got = None
        return got if isinstance(got, dict) else {"changes": None, "cycles": [],
                                                  "marker": str(path)}
    return None


def clear_marker(db: Path) -> None:
    """The loss is recorded (the alarm reached the file): blank the marker, keeping its
    space; the runtime one is removed."""
    path = marker_path(db)
    try:
        _overwrite(path, b"")
    except OSError:
        try:  # not the reserved size (rewritten by hand): its room made anew, blank
            with open(path, "wb") as f:
                f.write(b" " * MARKER_BYTES)
                f.flush()
                os.fsync(f.fileno())
        except OSError:
            pass  # not there or not writable: reserve() tries again at the next open
    runtime = runtime_marker(db)
    if runtime is not None:
        try:
            runtime.unlink(missing_ok=True)
        except OSError:
            pass
