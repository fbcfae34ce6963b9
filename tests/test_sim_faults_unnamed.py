"""Issue 21's fault kinds in the simulator, on the wire (a raw pymodbus client, not our
adapter): `signal-value:SIGNAL:VALUE` makes a signal read VALUE with good quality whatever
the machine does; `module-restart:DEVICE` is a module coming back from a power dip, its
outputs at 0 and its watchdog stopped and cleared. Simulated clock, no sleeps."""

from __future__ import annotations

import tomllib
from importlib import resources

import pytest
from guidelube.clock import SimulatedClock
from guidelube.config.io import IoConfig
from guidelube.errors import InputError
from guidelube_tools.sim.faults import parse_fault
from guidelube_tools.sim.server import SimServer
from pymodbus.client import ModbusTcpClient

WD_TIME, WD_MASK, WD_STATUS = 0x1000, 0x1001, 0x1006


def _io() -> IoConfig:
    text = (resources.files("guidelube_tools.sim") / "sim_io.toml").read_text("utf-8")
    return IoConfig.model_validate(tomllib.loads(text)["io"])


@pytest.mark.parametrize(("spec", "message"), [
    ("signal-value:z_current", "give signal-value:SIGNAL:VALUE"),
    ("signal-value:z_current:lots", "VALUE must be a number"),
    ("signal-value:z_current:nan", "VALUE must be a finite number"),
    ("module-restart", "give module-restart:DEVICE"),
])
def test_bad_specs_of_the_new_faults_are_one_line_errors(spec, message):
    with pytest.raises(InputError, match=message):
        parse_fault(spec)


def test_a_signal_value_fault_serves_that_value_whatever_the_machine_does():
    clock = SimulatedClock(start=1_800_000_000.0)
    with SimServer(_io(), clock=clock) as sim:
        clock.advance(120.0)  # the default schedule works: the Z axis draws its current
        assert sim.served()["z_current"] > 0.2
        sim.inject("signal-value:z_current:0")
        clock.advance(5.0)
        assert sim.served()["z_current"] < 0.01  # 0 A, as the wire quantises it
        assert sim.served()["spindle_current"] > 0.5  # the rest of the machine works on
        sim.inject("signal-value:pressure_switch:1")
        assert sim.served()["pressure_switch"] is True
        assert sim.clear("signal-value:z_current:0")
        clock.advance(5.0)
        assert sim.served()["z_current"] > 0.2
        with pytest.raises(InputError, match="no signal 'nothing' is served"):
            sim.inject("signal-value:nothing:1")


def test_a_module_restart_drops_its_outputs_and_stops_its_watchdog():
    clock = SimulatedClock(start=1_800_000_000.0)
    with SimServer(_io(), clock=clock) as sim:
        c = ModbusTcpClient("127.0.0.1", port=sim.port, timeout=1.0, retries=0)
        assert c.connect()
        try:
            c.write_register(WD_TIME, 100, device_id=3)
            c.write_register(WD_MASK, 0xFFFF, device_id=3)
            c.write_register(0x1003, 1, device_id=3)  # WD_TRIGGER: a new value starts it
            assert c.read_holding_registers(WD_STATUS, count=1, device_id=3).registers == [1]
            c.write_coil(0, True, device_id=3)
            c.write_coil(1, True, device_id=3)
            clock.advance(2.0)
            assert sim.state()["values"]["pump_relay"] is True
            sim.inject("module-restart:pump")
            st = sim.state()
            assert st["values"]["pump_relay"] is False and st["values"]["alarm_output"] is False
            assert st["watchdogs"]["pump"]["state"] == "off"
            assert sim.module_restarts == {"pump": 1}
            assert "module-restart:pump" not in st["faults"]  # an event, not a state
            assert c.read_holding_registers(WD_STATUS, count=1, device_id=3).registers == [0]
            assert not c.read_coils(0, count=2, device_id=3).bits[:2] == [True, True]
            # a write after the restart is taken (the module is up again)
            c.write_coil(0, True, device_id=3)
            assert sim.state()["values"]["pump_relay"] is True
        finally:
            c.close()
