"""[cnc] section: the CNC bridge (`guidelube cnc`), which reads the spindle speed, the feed,
the feed override, the channel's state and the active NC program from the CNC (OPC UA,
OPC 40502 "CNC Systems", or an MTConnect agent) and hands them to the controller
([cutting] source = "cnc") through a small file beside the state database."""

from __future__ import annotations

from typing import Literal
from urllib.parse import urlsplit

from pydantic import Field, model_validator
from pydantic_core import PydanticCustomError

from guidelube.config.base import Section


def _bad(message: str) -> PydanticCustomError:
    return PydanticCustomError("cnc_config", message)


class CncConfig(Section):
    protocol: Literal["opcua", "mtconnect"]
    """How the CNC is read: an OPC UA server with the OPC 40502 model, or an MTConnect agent."""
    endpoint: str | None = Field(None, max_length=512)
    """OPC UA: the server's endpoint, opc.tcp://host:port[/path]."""
    url: str | None = Field(None, max_length=512)
    """MTConnect: the agent's base URL, http://host:port (its /probe and /current are read)."""
    device: str | None = Field(None, min_length=1, max_length=128)
    """MTConnect: the device's name (or uuid) at the agent; needed when it has several."""
    spindle: str = Field("S1", min_length=1, max_length=128)
    """OPC UA: the CncSpindleList entry of the spindle that cuts."""
    channel: str = Field("Channel1", min_length=1, max_length=128)
    """OPC UA: the CncChannelList entry of the channel that runs the program."""
    nodes: dict[str, str] = Field(default_factory=dict, max_length=16)
    """OPC UA: NodeIds instead of the standard browse paths, by role (speed, feed,
    feed_per_rev, override, status, program_status, program), e.g. "ns=2;s=/Channel/..."."""
    data_items: dict[str, str] = Field(default_factory=dict, max_length=16)
    """MTConnect: dataItemIds by role (speed, feed, feed_per_rev, override, execution,
    program); needed where a role matches several items (a multi-spindle machine)."""
    programs: dict[str, float] = Field(default_factory=dict, max_length=10_000)
    """NC program name -> its depth of cut, mm (no CNC interface carries the DOC)."""
    sample_s: float = Field(0.5, ge=0.05, le=60)
    """How often the bridge reads the CNC, s."""
    timeout_s: float = Field(3.0, gt=0, le=60)
    """A read that takes longer counts as a CNC that is gone, s."""
    link_file: str | None = None
    """Where the bridge writes what it read, for the controller; default: cnc.json beside
    the state database."""
    stale_after_s: float = Field(5.0, gt=0, le=600)
    """The controller takes the bridge's values as unknown when they are older than this, s."""

    @model_validator(mode="after")
    def _consistent(self) -> CncConfig:
        for doc_mm in self.programs.values():
            if not 0 < doc_mm <= 100:
                raise _bad(f"programs: a depth of cut {doc_mm}: must be > 0 and <= 100 mm")
        if self.protocol == "opcua":
            if not self.endpoint or urlsplit(self.endpoint).scheme != "opc.tcp":
                raise _bad('protocol "opcua" needs endpoint = "opc.tcp://host:port"')
        else:
            parts = urlsplit(self.url or "")
            if parts.scheme not in ("http", "https") or not parts.hostname:
                raise _bad('protocol "mtconnect" needs url = "http://host:port"')
        known = {"speed", "feed", "feed_per_rev", "override", "status", "program_status",
                 "program", "execution"}
        for table in (self.nodes, self.data_items):
            for role in table:
                if role not in known:
                    raise _bad(f"unknown role {role!r}; known: {', '.join(sorted(known))}")
        return self
