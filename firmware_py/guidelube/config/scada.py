"""[scada] section: the box as a read-only Modbus TCP server for a SCADA or a PLC that speaks
only Modbus (guidelube.scada). Off unless `modbus_listen` is set."""

from __future__ import annotations

from pydantic import Field, field_validator

from guidelube.config.base import Section
from guidelube.config.hmi import split_listen


class ScadaConfig(Section):
    modbus_listen: str | None = None
    """Address and port of the read-only Modbus TCP server, e.g. "0.0.0.0:5020" (502 needs
    root or CAP_NET_BIND_SERVICE, which the unit does not grant). Absent: no server."""
    unit_id: int = Field(1, ge=0, le=255)
    """The unit identifier the box answers to (0 and 255 are answered as well: many
    clients send them to a TCP device)."""
    max_clients: int = Field(4, ge=1, le=32)
    """Connections served at once; a further one closes the quietest (one that has had no
    request answered first, then the one answered longest ago) to make room."""
    idle_timeout_s: float = Field(60.0, gt=0, le=3600)
    """A connection that sends no request for this long is closed, s."""

    @field_validator("modbus_listen")
    @classmethod
    def _listen(cls, v: str | None) -> str | None:
        if v is not None:
            split_listen(v)
        return v
