"""The box's read-only Modbus face for a SCADA or PLC ([scada] modbus_listen): a register
table defined once (registers.py) and a small Modbus TCP server that serves it from the
snapshot the web page uses (server.py)."""
