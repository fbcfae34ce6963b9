"""OPC UA source: the OPC 40502 "CNC Systems" model (namespace http://opcfoundation.org/UA/CNC).

Nodes by browse path from the standard names, the instances by their browse names:

    Objects/CncInterface/CncSpindleList/<spindle>/ActSpeed        spindle speed
    Objects/CncInterface/CncChannelList/<channel>/ActFeedrate     path feedrate
    .../<channel>/ActOverride (feed override, %), ActStatus (CncChannelStatus),
    ActProgramStatus (CncChannelProgramStatus), ActMainProgramName

or by NodeId per role ([cnc] nodes). A name that matches several children is refused,
never "the first match". Every analog value's unit is read from its EngineeringUnits
property (mandatory in OPC 40502) at connect and converted (units.py); an unknown unit is
a refusal. Values are read (not subscribed) at every sample: a read that fails or times out
is a CNC that is gone or a session that stalled, judged by the session, not by how old a
value is (a subscription only reports changes, so a steady spindle would look stale and a
dead session would look steady)."""

from __future__ import annotations

import logging
from typing import Any

from guidelube.cnc.bridge import Inventory, Sample, SourceError
from guidelube.cnc.units import FEED, PERCENT, SPEED, UnitRefused, convert

log = logging.getLogger("guidelube.cnc")

CNC_NAMESPACE = "http://opcfoundation.org/UA/CNC"
CHANNEL_ACTIVE = 0  # CncChannelStatus
PROGRAM_RUNNING = 1  # CncChannelProgramStatus

# role -> (list, variable, unit table or None)
ROLES: dict[str, tuple[str, str, dict[str, float] | None]] = {
    "speed": ("spindle", "ActSpeed", SPEED),
    "feed": ("channel", "ActFeedrate", FEED),
    "override": ("channel", "ActOverride", PERCENT),
    "status": ("channel", "ActStatus", None),
    "program_status": ("channel", "ActProgramStatus", None),
    "program": ("channel", "ActMainProgramName", None),
}
REQUIRED = ("speed", "feed")


class OpcUaSource:
    def __init__(self, cfg: Any) -> None:
        try:
            from asyncua import ua
            from asyncua.sync import Client
        except ImportError as exc:
            raise SourceError(f"asyncua is not installed ({exc}): pip install "
                              "'guidelube[opcua]'") from None
        self.cfg = cfg
        self._ua = ua
        self._Client = Client
        self._client: Any = None
        self._nodes: dict[str, Any] = {}
        self._units: dict[str, str] = {}
        self._eu_nodes: dict[str, Any] = {}

    # -- connect and resolve ----------------------------------------------------------
    def connect(self) -> Inventory:
        self.close()
        client = self._Client(self.cfg.endpoint, timeout=self.cfg.timeout_s)
        try:
            client.connect()
        except Exception as exc:
            # the client runs its own event-loop thread from its creation: a connect that
            # failed must end it too, or every refused connect leaves a thread that keeps
            # the process from exiting (a SIGTERM then waits for systemd's kill)
            _release(client)
            raise SourceError(f"OPC UA {self.cfg.endpoint}: cannot connect: "
                              f"{type(exc).__name__}: {exc}"[:200]) from None
        self._client = client
        try:
            return self._resolve()
        except SourceError as exc:
            self.close()
            text = str(exc)
            raise SourceError(text if text.startswith("OPC UA") else f"OPC UA: {text}") \
                from None
        except Exception as exc:
            self.close()
            raise SourceError(f"OPC UA: browsing failed: {type(exc).__name__}: {exc}"[:200]) \
                from None

    def _child(self, node: Any, name: str, where: str) -> Any:
        found = [c for c in node.get_children() if c.read_browse_name().Name == name]
        if not found:
            raise SourceError(f"no {name} under {where}")
        if len(found) > 1:
            raise SourceError(f"{len(found)} nodes named {name} under {where}: name "
                              "one by NodeId in [cnc] nodes")
        return found[0]

    def _resolve(self) -> Inventory:
        client = self._client
        found, missing = [], []
        nodes: dict[str, Any] = {}
        base: dict[str, Any] = {}
        if set(ROLES) - set(self.cfg.nodes):
            objects = client.nodes.objects
            iface = self._child(objects, "CncInterface", "Objects")
            spindles = self._child(iface, "CncSpindleList", "CncInterface")
            channels = self._child(iface, "CncChannelList", "CncInterface")
            found.append("spindles: " + ", ".join(
                c.read_browse_name().Name for c in spindles.get_children()))
            found.append("channels: " + ", ".join(
                c.read_browse_name().Name for c in channels.get_children()))
            try:
                base["spindle"] = self._child(spindles, self.cfg.spindle, "CncSpindleList")
            except SourceError as exc:
                missing.append(str(exc))
            try:
                base["channel"] = self._child(channels, self.cfg.channel, "CncChannelList")
            except SourceError as exc:
                missing.append(str(exc))
        for role, (where, name, _units) in ROLES.items():
            if role in self.cfg.nodes:
                nodes[role] = client.get_node(self.cfg.nodes[role])
                continue
            if where not in base:
                continue
            try:
                nodes[role] = self._child(base[where], name, getattr(self.cfg, where))
            except SourceError as exc:
                (missing if role in REQUIRED else found).append(
                    str(exc) if role in REQUIRED else f"{role}: not offered")
        self._units = {}
        self._eu_nodes = {}
        for role, node in nodes.items():
            table = ROLES[role][2]
            if table is None:
                continue
            try:
                eu_node = self._child(node, "EngineeringUnits", role)
                eu = eu_node.read_value()
                unit = eu.DisplayName.Text or ""
                self._eu_nodes[role] = eu_node
            except SourceError:
                if role == "override":
                    unit = "%"
                else:
                    missing.append(f"{role}: no EngineeringUnits (mandatory in OPC 40502)")
                    continue
            try:
                convert(1.0, unit, table, role)
            except UnitRefused as exc:
                missing.append(str(exc))
                continue
            self._units[role] = unit
            found.append(f"{role}: {node.nodeid.to_string()} [{unit}]")
        self._nodes = nodes
        absent = [r for r in REQUIRED if r not in nodes or r not in self._units]
        if absent or missing:
            raise SourceError("OPC UA: " + "; ".join(missing or [f"{r} missing" for r in absent]))
        return Inventory(found, missing)

    # -- read -------------------------------------------------------------------------
    def read(self) -> Sample:
        if self._client is None:
            raise SourceError("OPC UA: not connected")
        roles = list(self._nodes)
        eu_roles = list(self._eu_nodes)
        try:
            # the units with the values, in one request: a unit changed at the server is
            # seen at the sample it changed in
            values = self._client.read_values([self._nodes[r] for r in roles]
                                              + [self._eu_nodes[r] for r in eu_roles])
        except Exception as exc:
            raise SourceError(f"OPC UA {self.cfg.endpoint}: read failed "
                              f"({type(exc).__name__}): session lost or stalled") from None
        got = dict(zip(roles, values[:len(roles)], strict=True))
        for role, eu in zip(eu_roles, values[len(roles):], strict=True):
            unit = getattr(getattr(eu, "DisplayName", None), "Text", None) or ""
            if unit != self._units.get(role):
                try:
                    convert(1.0, unit, ROLES[role][2] or {}, role)
                except UnitRefused as exc:
                    raise SourceError(f"OPC UA: {exc}") from None
                log.warning("CNC: %s unit changed at the server: %s -> %s", role,
                            self._units.get(role), unit)
                self._units[role] = unit
        s = Sample()
        try:
            if got.get("speed") is not None:
                s.speed_rpm = abs(convert(float(got["speed"]), self._units["speed"], SPEED,
                                          "speed"))
            if got.get("feed") is not None:
                s.feed_mm_min = convert(float(got["feed"]), self._units["feed"], FEED, "feed")
            if got.get("override") is not None:
                s.override_pct = float(got["override"])
        except (TypeError, ValueError) as exc:
            raise SourceError(f"OPC UA: a value is not a number: {exc}") from None
        status, prog_status = got.get("status"), got.get("program_status")
        if prog_status is not None:
            s.cutting = int(prog_status) == PROGRAM_RUNNING and (
                status is None or int(status) == CHANNEL_ACTIVE)
        program = got.get("program")
        s.program = str(program)[:128] if program not in (None, "") else None
        return s

    def close(self) -> None:
        client, self._client = self._client, None
        if client is not None:
            _release(client)


def _release(client: Any) -> None:
    """Disconnect a sync client and end its event-loop thread whatever the session's state
    (asyncua's disconnect stops the thread in a finally; a client that never connected
    may fail before it, so the thread is stopped here as well)."""
    try:
        client.disconnect()
    except Exception:  # noqa: BLE001 - a dead or never-opened session
        pass
    tloop = getattr(client, "tloop", None)
    if tloop is not None and getattr(client, "close_tloop", False) and tloop.is_alive():
        try:
            tloop.stop()
        except Exception:  # noqa: BLE001 - already stopping
            pass
