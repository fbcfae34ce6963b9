"""The CNC bridge: cutting conditions from the CNC (OPC 40502 over OPC UA, or MTConnect),
in a process of its own (`guidelube cnc`), handed to the controller through a link file.

units.py converts what a server declares; link.py is the file both sides share (written
atomically by the bridge, judged for freshness by the controller); bridge.py samples a
source and writes the file; opcua.py and mtconnect.py are the two sources. asyncua (the
`opcua` extra) and defusedxml are imported only by the bridge, never by `guidelube run`."""
