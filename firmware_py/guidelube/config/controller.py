"""Controller sections: [machine], [pump], [supervision], [models], [state], [cutting],
[controller] (owned by the controller part).

Defaults are the source's lathe (OKUMA LB15-II, VERSA III pump unit) where the source gives
a number, and conservative plant values where it does not (idle handling, retries).
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from guidelube.config.base import Section

MODE_NAMES = ("smart", "ordinary", "shadow")
Mode = Literal["smart", "ordinary", "shadow"]


class MachineConfig(Section):
    """Who this box is: it names the MQTT topics and the machine type a model must be for."""

    site: str = Field("site", min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.-]+$")
    """The plant or site: the {site} level of the MQTT topics."""
    machine_id: str = Field("machine", min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.-]+$")
    """This machine's name, unique on the site: the {machine} level of the MQTT topics."""
    machine_type: str = Field("okuma-lb15-ii", min_length=1, max_length=64)
    """The machine type a rolled-out model must be trained for."""


class PumpConfig(Section):
    """What the pump unit's own timer controller (SM-AC) did, now the box's duty.

    max_on_s is the hard limit the relay guard enforces from its own thread, whatever the
    loop asks; it must cover the longest PRI the control law can give (checked in Config).
    """

    max_on_s: float = Field(60.0, gt=0, le=600)
    """Longest the relay may stay ON, s: enforced by the relay guard whatever the loop asks."""
    min_off_s: float = Field(10.0, ge=0, le=3_600)
    """Shortest OFF time between two pump starts, s (enforced by the relay guard)."""
    pressure_alarm_s: float = Field(15.0, gt=0, le=600)
    """The pressure switch must close within this time after the motor starts, s."""
    retries: int = Field(2, ge=0, le=10, description="restarts after a pressure alarm")
    retry_delay_s: float = Field(60.0, ge=0, le=86_400)
    """Wait before restarting the pump after a pressure alarm, s."""
    reservoir_ml: float = Field(4000.0, gt=0, le=1_000_000)
    """Oil in a full reservoir, ml: the reservoir estimate starts here after a refill."""
    low_level_action: Literal["alarm", "stop"] = "alarm"
    """What a confirmed low level does: keep lubricating with an alarm (a dry guideway
    costs more than an empty pump), or stop the pump until refilled."""
    low_level_debounce: int = Field(
        3, ge=1, le=100, description="consecutive polls the low-level switch must agree"
    )
    refill_detect_s: float = Field(300.0, gt=0, le=86_400)
    """The low-level switch open this long after a confirmed low is taken as a refill (the
    estimate starts again at reservoir_ml), s; a shorter opening is oil sloshing or a
    bouncing float and keeps the estimate."""
    reservoir_low_ml: float | None = Field(None, ge=0, le=1_000_000)
    """Oil left when the low-level switch closes, ml (the refill forecast counts the days
    until the estimate reaches it); absent: 10 % of reservoir_ml."""


class SupervisionConfig(Section):
    """Thresholds of the supervisors (guidelube.controller.supervisors)."""

    stale_after_s: float = Field(5.0, gt=0, le=3_600)
    """A reading older than this is not trusted, whatever its quality says, s."""
    healthy_cycles_to_return: int = Field(2, ge=1, le=100)
    """Healthy decisions in a row before returning from ordinary fallback to smart."""
    extrapolation_margin: float = Field(0.1, ge=0, le=10)
    """How far outside a model's trained input range a condition may be (fraction of the
    range) before the prediction is not trusted."""
    model_drift_cuts: int = Field(0, ge=0, le=10_000)
    """Cuts in a row outside the friction model's domain or with IM >= I_dry (R pinned at
    1) that raise the `model_drift` warning (decisions unchanged); as many ordinary cuts
    clear it (at most 3). 0, the default: not watched."""
    over_temperature_c: float | None = Field(
        45.0, gt=-50, le=200, description="Tcr: a guideway above it gets the highest level, °C"
    )
    over_temperature_rise_c: float | None = Field(None, gt=0, le=200)
    """Over-temperature also when a guideway is this far above ambient, °C (the lower of
    the two limits applies when both are set)."""
    over_temperature_hysteresis_c: float = Field(1.0, ge=0, le=50)
    """Over-temperature clears below Tcr minus this, °C."""
    stuck_detect_s: float = Field(5.0, gt=0, le=600)
    """The pressure switch still closed this long after OFF means a stuck relay, s."""
    idle_after_s: float = Field(600.0, gt=0, le=604_800)
    """No motion for this long makes the machine idle: due cycles are skipped, s."""
    dead_current_a: float = Field(0.05, ge=0, le=10)
    """A feed-axis current below this while another current shows work is a dead clamp or
    transducer (`sensor_current`), not an idle axis: a powered axis drive draws more, A."""
    spindle_work_a: float = Field(1.0, gt=0, le=1_000)
    """A spindle current at or above this is evidence the machine works, A."""
    max_gap_s: float = Field(1800.0, gt=0, le=604_800)
    """An idle machine that moved since the last lubrication is lubricated after this, s."""
    lube_on_resume_after_s: float = Field(1800.0, gt=0, le=604_800)
    """Motion resuming after this long without oil runs a cycle at once, s."""
    lube_at_power_on: bool = False
    """Run one pump cycle at start."""
    plausible_ratio_min: float = Field(0.5, ge=0, le=1)
    """R = IM / I_dry below this is implausible (a clamp reading low, or cutting conditions
    that are not the machine's): alarmed, and the decision falls back to ordinary instead
    of dosing less."""
    plausible_ratio_max: float = Field(1.5, ge=1, le=100)
    """IM above I_dry times this is implausible (a clamp reading high, or a job whose
    conditions disagree with what the machine draws): alarmed, ordinary fallback."""


class ModelsConfig(Section):
    """The fuzzy models: a path to a FIS file, or "faithful"/"default" for the shipped ones.

    A relative path is relative to the config file. X-axis models are optional; when both
    are given, the X axis is controlled too and the longer PRI wins.
    """

    # "default", not "faithful": the source's [4 3 4] set-up swings between grid points
    friction_z: str | None = "default"
    """Friction model of the Z axis (FIS file, "default" or "faithful")."""
    current_z: str | None = "default"
    """Dry-current model of the Z axis (FIS file, "default" or "faithful")."""
    friction_x: str | None = None
    """Friction model of the X axis (optional, with current_x)."""
    current_x: str | None = None
    """Dry-current model of the X axis (optional, with friction_x)."""

    @model_validator(mode="after")
    def _pairs(self) -> ModelsConfig:
        if (self.friction_x is None) != (self.current_x is None):
            raise ValueError("friction_x and current_x must be given together")
        return self


class StateConfig(Section):
    db_path: str = "/var/lib/guidelube/state.db"
    """The SQLite file of the durable state (counters, cycle state, outbox)."""
    keep_cycles_days: int = Field(365, ge=1, le=36_500)
    """Cycle records older than this are deleted, days; counters are kept for ever."""


class CuttingConfig(Section):
    """Where the cutting conditions come from, and the default when nothing says.

    source = "plc": the signals plc_speed/plc_doc/plc_feed; "command": the last `job`
    command; "cnc": the CNC bridge (`guidelube cnc`, [cnc]) for the speed and the feed, the
    depth of cut from [cnc] programs for the active program, else the job command, else
    doc_mm below; "default": the values below. With no known conditions the controller
    cannot trust a prediction and lubricates in ordinary mode.
    """

    source: Literal["plc", "command", "cnc", "default"] = "default"
    """Where the cutting conditions come from: PLC signals, the job command, the CNC
    bridge, or below."""
    speed_rpm: float | None = Field(None, gt=0, le=100_000)
    """Default spindle speed, rpm."""
    doc_mm: float | None = Field(None, gt=0, le=100)
    """Default depth of cut, mm."""
    feed_mm_rev: float | None = Field(None, gt=0, le=100)
    """Default feed, mm/rev."""
    detect_current_a: float = Field(1.2, gt=0, le=1_000)
    """Z current above this marks cutting, A (about 0.3 A before, 2.45 A during a cut)."""
    detect_min_s: float = Field(2.0, ge=0, le=3_600)
    """A cut must last this long to count, s."""
    motion_current_a: float = Field(0.2, gt=0, le=1_000)
    """Z current above this means the axis moves, A (approach ~0.3 A, standstill ~0)."""
    spike_max_s: float = Field(0.5, ge=0, le=60)
    """Spikes at a reversal of motion are shorter than this and are left out of IM, s."""


class SignalNames(Section):
    """Which signal of [io] plays which role. Optional roles may be empty strings."""

    z_current: str = "z_current"
    """Signal of the Z axis motor current (IM), A."""
    x_current: str = ""
    """Signal of the X axis motor current, A (optional)."""
    spindle_current: str = ""
    """Signal of the spindle motor current, A (optional)."""
    temperatures: tuple[str, ...] = ()
    """Signals of the guideway temperatures, °C (over-temperature supervision)."""
    ambient_temperature: str = ""
    """Signal of the ambient temperature, °C (optional)."""
    pump_relay: str = "pump_relay"
    """The coil that switches the pump motor."""
    pressure_switch: str = ""
    """The pump unit's pressure switch (optional)."""
    low_level: str = ""
    """The reservoir's low-level switch (optional)."""
    alarm_output: str = ""
    """The coil driven by every active alarm (optional; never the pump relay)."""
    plc_speed: str = ""
    """PLC signal of the spindle speed, rpm ([cutting] source = "plc")."""
    plc_doc: str = ""
    """PLC signal of the depth of cut, mm ([cutting] source = "plc")."""
    plc_feed: str = ""
    """PLC signal of the feed, mm/rev ([cutting] source = "plc")."""
    plc_cutting: str = ""
    """PLC bit that says the machine cuts (optional)."""


class ControllerConfig(Section):
    mode: Mode = "smart"
    """Start-up mode: smart (friction-aware), ordinary (maker's timer) or shadow (timer,
    with the smart decision recorded beside it)."""
    poll_period_s: float = Field(0.5, gt=0, le=60)
    """Period of the control loop's poll of the signals, s."""
    telemetry_period_s: float = Field(10.0, gt=0, le=3_600)
    """Period of the MQTT telemetry message, s."""
    signals: SignalNames = Field(default_factory=SignalNames)
    """Which signal of [io] plays which role."""
