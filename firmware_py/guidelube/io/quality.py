"""What a read returns: the types live on the ground floor (guidelube.signals), shared by
io, the core and the controller; re-exported here for the adapter and its users."""

from __future__ import annotations

from guidelube.signals import Quality, Reading, unknown

__all__ = ["Quality", "Reading", "unknown"]
