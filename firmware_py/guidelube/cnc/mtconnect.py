"""MTConnect source: an agent's /probe (the device model: data items with type, subType,
units) once and again whenever the agent's instanceId changes, then /current at every
sample.

Data items by type and subType in the device ([cnc] device when the agent has several):
ROTARY_VELOCITY ACTUAL (the spindle speed; SPINDLE_SPEED of older agents), PATH_FEEDRATE
ACTUAL, PATH_FEEDRATE_PER_REVOLUTION, PATH_FEEDRATE_OVERRIDE, EXECUTION, PROGRAM; or by
dataItemId ([cnc] data_items). A role that several items match (a multi-spindle machine
reports several ROTARY_VELOCITY) is refused until a dataItemId names one: never the first
match. Units from the probe's `units` attribute (MTConnect's are REVOLUTION/MINUTE,
MILLIMETER/SECOND, MILLIMETER/REVOLUTION); an unknown unit is a refusal. UNAVAILABLE is
unknown.

The documents come from the network: they are read to at most MAX_BYTES, parsed with
defusedxml (no DTD, no entity expansion, no external references), and their depth is
bounded."""

from __future__ import annotations

import urllib.error
import urllib.request
from typing import Any
from urllib.parse import quote, urlsplit

from guidelube.cnc.bridge import Inventory, Sample, SourceError
from guidelube.cnc.units import FEED, FEED_PER_REV, PERCENT, SPEED, UnitRefused, convert

MAX_BYTES = 4 * 1024 * 1024
MAX_DEPTH = 64

# role -> (types it may be, subTypes accepted (None: any), unit table)
ROLES: dict[str, tuple[tuple[str, ...], tuple[str | None, ...], dict[str, float] | None]] = {
    "speed": (("ROTARY_VELOCITY", "SPINDLE_SPEED"), ("ACTUAL", None), SPEED),
    "feed": (("PATH_FEEDRATE",), ("ACTUAL", None), FEED),
    "feed_per_rev": (("PATH_FEEDRATE_PER_REVOLUTION",), ("ACTUAL", None), FEED_PER_REV),
    "override": (("PATH_FEEDRATE_OVERRIDE",), ("PROGRAMMED", "ACTUAL", None), PERCENT),
    "execution": (("EXECUTION",), (None,), None),
    "program": (("PROGRAM",), (None,), None),
}


def _local(tag: str) -> str:
    return tag.rsplit("}", 1)[-1]


def parse(raw: bytes, what: str) -> Any:
    """An MTConnect document, parsed safely; SourceError for anything else."""
    try:
        from defusedxml import DefusedXmlException
        from defusedxml.ElementTree import fromstring
    except ImportError as exc:
        raise SourceError(f"defusedxml is not installed ({exc})") from None
    if len(raw) > MAX_BYTES:
        raise SourceError(f"MTConnect {what}: larger than {MAX_BYTES} bytes")
    try:
        root = fromstring(raw, forbid_dtd=True)
    except DefusedXmlException as exc:
        raise SourceError(f"MTConnect {what}: refused ({type(exc).__name__}: a DTD or "
                          "entities in a document from the network)") from None
    except Exception as exc:  # ParseError and friends
        raise SourceError(f"MTConnect {what}: not XML ({exc})"[:200]) from None
    stack = [(root, 1)]
    while stack:
        el, depth = stack.pop()
        if depth > MAX_DEPTH:
            raise SourceError(f"MTConnect {what}: nested deeper than {MAX_DEPTH}")
        stack.extend((c, depth + 1) for c in el)
    return root


class MtConnectSource:
    def __init__(self, cfg: Any) -> None:
        self.cfg = cfg
        self.base = cfg.url.rstrip("/")
        self._items: dict[str, dict[str, str]] = {}  # role -> {id, units}
        self._instance: str | None = None

    def _get(self, path: str, what: str) -> Any:
        url = self.base + path
        if urlsplit(url).scheme not in ("http", "https"):
            raise SourceError(f"MTConnect: {url!r} is not http(s)")
        try:
            with urllib.request.urlopen(url, timeout=self.cfg.timeout_s) as resp:  # noqa: S310
                raw = resp.read(MAX_BYTES + 1)
        except (urllib.error.URLError, OSError, ValueError) as exc:
            raise SourceError(f"MTConnect {url}: {getattr(exc, 'reason', exc)}"[:200]) from None
        return parse(raw, what)

    def _device_path(self) -> str:
        return f"/{quote(self.cfg.device, safe='')}" if self.cfg.device else ""

    def connect(self) -> Inventory:
        root = self._get(self._device_path() + "/probe", "probe")
        devices = [el for el in root.iter() if _local(el.tag) == "Device"]
        if self.cfg.device:
            devices = [d for d in devices if self.cfg.device in (d.get("name"), d.get("uuid"))]
        if len(devices) != 1:
            raise SourceError(f"MTConnect probe: {len(devices)} devices"
                              + (f" named {self.cfg.device!r}" if self.cfg.device else
                                 ": name one in [cnc] device"))
        items = [el for el in devices[0].iter() if _local(el.tag) == "DataItem"]
        found = [f"device {devices[0].get('name')}: {len(items)} data items"]
        missing: list[str] = []
        self._items = {}
        for role, (types, subtypes, table) in ROLES.items():
            if role in self.cfg.data_items:
                match = [i for i in items if i.get("id") == self.cfg.data_items[role]]
                if not match:
                    missing.append(f"{role}: no dataItemId {self.cfg.data_items[role]!r}")
                    continue
            else:
                match = [i for i in items if i.get("type") in types
                         and i.get("subType") in subtypes]
                if not match:
                    if role in ("speed",) or (role == "feed" and not any(
                            i.get("type") == "PATH_FEEDRATE_PER_REVOLUTION" for i in items)):
                        missing.append(f"{role}: no {'/'.join(types)} data item")
                    continue
                if len(match) > 1:
                    ids = ", ".join(i.get("id") or "?" for i in match)
                    missing.append(f"{role}: {len(match)} data items ({ids}): name one in "
                                   f"[cnc] data_items")
                    continue
            item = match[0]
            units = item.get("nativeUnits") if role == "speed" and not item.get("units") \
                else item.get("units")
            units = units or ""
            if table is not None:
                try:
                    convert(1.0, units, table, role)
                except UnitRefused as exc:
                    missing.append(str(exc))
                    continue
            self._items[role] = {"id": item.get("id") or "", "units": units}
            found.append(f"{role}: {item.get('id')} {item.get('type')}"
                         f"{('/' + item.get('subType')) if item.get('subType') else ''}"
                         f"{(' [' + units + ']') if units else ''}")
        header = next((el for el in root.iter() if _local(el.tag) == "Header"), None)
        self._instance = header.get("instanceId") if header is not None else None
        if missing:
            raise SourceError("MTConnect: " + "; ".join(missing))
        return Inventory(found, missing)

    def read(self) -> Sample:
        root = self._get(self._device_path() + "/current", "current")
        header = next((el for el in root.iter() if _local(el.tag) == "Header"), None)
        instance = header.get("instanceId") if header is not None else None
        if instance != self._instance:
            # the agent restarted: its device model may have changed
            raise SourceError("MTConnect: agent instance changed; probing again")
        by_id: dict[str, str] = {}
        for el in root.iter():
            ident = el.get("dataItemId")
            if ident is not None:
                by_id[ident] = (el.text or "").strip()
        values: dict[str, str | None] = {}
        for role, item in self._items.items():
            text = by_id.get(item["id"])
            values[role] = None if text in (None, "", "UNAVAILABLE") else text
        s = Sample()
        try:
            for role, attr in (("speed", "speed_rpm"), ("feed", "feed_mm_min"),
                               ("feed_per_rev", "feed_mm_rev"), ("override", "override_pct")):
                text = values.get(role)
                if text is not None:
                    v = convert(float(text), self._items[role]["units"], ROLES[role][2] or {},
                                role)
                    setattr(s, attr, abs(v) if role == "speed" else v)
        except ValueError as exc:
            raise SourceError(f"MTConnect current: {exc}"[:200]) from None
        execution = values.get("execution")
        if execution is not None:
            s.cutting = execution == "ACTIVE"
        s.program = values.get("program")
        if s.program is not None:
            s.program = s.program[:128]
        return s

    def close(self) -> None:
        pass
