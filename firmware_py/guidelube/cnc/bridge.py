"""The bridge's loop: read the CNC through a source (OPC UA or MTConnect), turn what it read
into the controller's conditions, and write the link file, every `sample_s`.

The feed the models want is per revolution (mm/rev). Where the CNC reports it, it is used;
otherwise it is the path feedrate (mm/min) divided by the spindle speed of the same sample
(under G96, constant surface speed, S changes with the diameter: never an old S with a new
feedrate). A stopped spindle gives no feed (not infinity). The depth of cut comes from
[cnc] programs for the active program; where the program is not listed it is left to the
controller (the job command, else [cutting] doc_mm)."""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from guidelube.cnc import link

log = logging.getLogger("guidelube.cnc")


class SourceError(Exception):
    """The CNC could not be read (gone, refused, a stalled session, a unit refused)."""


@dataclass
class Sample:
    speed_rpm: float | None = None
    feed_mm_min: float | None = None
    feed_mm_rev: float | None = None
    override_pct: float | None = None
    cutting: bool | None = None
    program: str | None = None
    problems: list[str] = field(default_factory=list)


@dataclass
class Inventory:
    """What `--check` lists: the spindles, channels or data items found, with units."""

    found: list[str]
    missing: list[str]


class Source(Protocol):
    def connect(self) -> Inventory: ...
    def read(self) -> Sample: ...
    def close(self) -> None: ...


def _round(v: float | None, digits: int) -> float | None:
    return None if v is None else round(v, digits)


def document(sample: Sample, programs: dict[str, float], now: float) -> dict[str, Any]:
    """The link document of one sample."""
    speed = sample.speed_rpm
    if sample.feed_mm_rev is not None:
        feed, feed_from = sample.feed_mm_rev, "cnc feed per revolution"
    elif sample.feed_mm_min is not None and speed is not None and speed > 0:
        feed, feed_from = sample.feed_mm_min / speed, "cnc feedrate / speed"
    else:
        feed, feed_from = None, None
    problems = list(sample.problems)
    if speed is None:
        problems.append("spindle speed not read")
    if feed is None and speed is not None and speed > 0:
        problems.append("feed not read")
    doc_mm = programs.get(sample.program) if sample.program else None
    return {
        "time": now,
        "ok": not sample.problems,
        "problem": "; ".join(problems) or None,
        "speed_rpm": _round(speed, 3),
        "feed_mm_rev": _round(feed, 6),
        "feed_from": feed_from,
        "feed_mm_min": _round(sample.feed_mm_min, 3),
        "override_pct": _round(sample.override_pct, 2),
        "cutting": sample.cutting,
        "program": sample.program,
        "doc_mm": doc_mm,
    }


class Bridge:
    """Samples `source` and writes `link_path` until stopped; reconnects with a backoff."""

    def __init__(self, cfg: Any, source: Source, link_path: Path,
                 wall: Callable[[], float], sleep: Callable[[float], bool]) -> None:
        self.cfg = cfg
        self.source = source
        self.link_path = link_path
        self._wall = wall
        self._sleep = sleep  # waits, returns True when asked to stop
        self.connected = False
        self.samples = 0
        self._last_problem: str | None = None
        self.stop = threading.Event()

    def _write(self, doc: dict[str, Any]) -> None:
        try:
            link.write(self.link_path, doc)
        except OSError as exc:
            self._say(f"link file {self.link_path} not written: {exc.strerror}")

    def _say(self, problem: str | None) -> None:
        if problem != self._last_problem:
            if problem:
                log.error("CNC: %s", problem)
            else:
                log.info("CNC: read again")
            self._last_problem = problem

    def step(self) -> None:
        now = self._wall()
        try:
            if not self.connected:
                self.source.connect()
                self.connected = True
            sample = self.source.read()
        except SourceError as exc:
            self.connected = False
            try:
                self.source.close()
            except Exception:  # noqa: BLE001 - closing a dead session
                pass
            problem = str(exc)[:200]
            self._say(problem)
            self._write({"time": now, "ok": False, "problem": problem})
            return
        doc = document(sample, dict(self.cfg.programs), now)
        self._say(None if doc["ok"] else str(doc["problem"]))
        self._write(doc)
        self.samples += 1

    def run(self, for_s: float | None = None) -> None:
        start = self._wall()
        while not self.stop.is_set():
            self.step()
            if for_s is not None and self._wall() - start >= for_s:
                break
            if self._sleep(self.cfg.sample_s):
                break
        try:
            self.source.close()
        except Exception:  # noqa: BLE001
            pass
