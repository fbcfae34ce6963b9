"""The whole simulated machine: lathe + pump unit + job schedule + faults, on a clock.

Time advances lazily: every reader calls `advance_to(clock.time())` first (the Modbus server
on each request, a background tick for real and scaled clocks), so the same code runs on a
RealClock, a ScaledClock shared with the controller, or a SimulatedClock that a test moves.
Integration steps are at most `max_step_s` and are split where the pump's switch changes by
itself and where the relay module's watchdog drops the relay, so results do not depend on
how often someone asks. Thread-safe: one lock around the state.
"""

from __future__ import annotations

import threading
import zlib
from dataclasses import dataclass
from typing import Any

from guidelube_tools.sim.faults import FaultSet
from guidelube_tools.sim.lathe import Lathe, LatheParams, Signals
from guidelube_tools.sim.pump import PumpParams, PumpUnit
from guidelube_tools.sim.schedule import Job, Schedule, default_schedule

# signals that are switches: a signal-value fault's VALUE is their state
_SWITCHES = frozenset({"pump_relay", "pressure_switch", "low_level_switch", "alarm_output",
                       "cutting"})


@dataclass(frozen=True)
class MachineSnapshot:
    time: float
    job: Job | None
    signals: Signals
    film: float
    temps_c: tuple[float, float, float, float]
    friction_z_n: float


class Machine:
    def __init__(
        self,
        start_time: float,
        schedule: Schedule | None = None,
        faults: FaultSet | None = None,
        lathe_params: LatheParams | None = None,
        pump_params: PumpParams | None = None,
        initial_film: float | None = None,
        max_step_s: float = 1.0,
    ) -> None:
        self.schedule = schedule or default_schedule()
        self.faults = faults or FaultSet()
        self.lathe = Lathe(lathe_params or LatheParams(), initial_film=initial_film)
        self.pump = PumpUnit(pump_params or PumpParams())
        self.start_time = float(start_time)
        self.t = float(start_time)
        self.max_step_s = max_step_s
        self.alarm_output = False
        # Set by the relay module: the time at which its watchdog drops the relay.
        self.relay_deadline: float | None = None
        # relay-contact-welded: the module's output is OFF, the contact holds the pump ON
        self.contact_welded = False
        self.watchdog_trips = 0
        self.lock = threading.RLock()

    # ---- time ---------------------------------------------------------------------
    def job_at(self, t: float) -> tuple[Job | None, float]:
        found = self.schedule.at(t - self.start_time)
        if found is None:
            return None, 0.0
        return found

    def _apply_faults(self) -> None:
        f = self.faults
        self.pump.never_builds = f.has("pressure-never-builds")
        self.pump.switch_stuck_closed = f.has("pressure-stuck-closed")
        self.pump.force_low_level = f.has("low-level")
        if self.contact_welded and not f.has("relay-contact-welded"):
            self.contact_welded = False  # the weld lets go
            self.pump.set_relay(False)

    def advance_to(self, t: float) -> None:
        with self.lock:
            self._apply_faults()
            while self.t < t - 1e-9:
                dt = min(self.max_step_s, t - self.t)
                ev = self.pump.next_event_s()
                if 0 < ev < dt:
                    dt = ev
                if self.relay_deadline is not None and self.pump.relay_on:
                    until = self.relay_deadline - self.t
                    if until <= 0:
                        self._watchdog_drop()
                        continue
                    dt = min(dt, until)
                # job changes split the step too, so no step mixes two jobs
                elapsed = self.t - self.start_time
                boundary = self.schedule.next_boundary_s(elapsed) - elapsed
                if 0 < boundary < dt:
                    dt = boundary
                mid = self.t + dt / 2
                job, into = self.job_at(mid)
                oil = self.pump.step(dt)
                self.lathe.step(dt, job, into, oil)
                self.t += dt
            if (
                self.relay_deadline is not None
                and self.pump.relay_on
                and self.relay_deadline <= self.t
            ):
                self._watchdog_drop()

    def _watchdog_drop(self) -> None:
        self.relay_off()
        self.watchdog_trips += 1
        self.relay_deadline = None

    # ---- inputs -------------------------------------------------------------------
    def set_relay(self, on: bool, t: float | None = None) -> None:
        with self.lock:
            if t is not None:
                self.advance_to(t)
            self.pump.set_relay(on)

    def relay_off(self) -> None:
        """The relay module's output goes OFF (a write, its watchdog, a restart): the pump
        stops, unless the relay-contact-welded fault holds its contact (SECONDS into the ON
        period or later): then only the output reads OFF."""
        with self.lock:
            f = self.faults.get("relay-contact-welded")
            if (f is not None and self.pump.relay_on
                    and self.pump.run_s >= (f.seconds or 0.0) - 1e-9):
                self.contact_welded = True
            else:
                self.pump.set_relay(False)

    def set_alarm_output(self, on: bool) -> None:
        with self.lock:
            self.alarm_output = on

    def refill(self, ml: float | None = None) -> None:
        with self.lock:
            self.pump.refill(ml)

    # ---- outputs ------------------------------------------------------------------
    def snapshot(self) -> MachineSnapshot:
        with self.lock:
            job, into = self.job_at(self.t)
            temps = self.lathe.state.temps_c
            return MachineSnapshot(
                time=self.t,
                job=job,
                signals=self.lathe.signals(job, into),
                film=self.lathe.state.film,
                temps_c=(temps[0], temps[1], temps[2], temps[3]),
                friction_z_n=self.lathe.friction_z_n(job),
            )

    def values(self) -> dict[str, float | bool]:
        """Engineering values of every signal the controller knows, now (keyed as in
        guidelube.config.io.KNOWN_SIGNALS)."""
        with self.lock:
            s = self.snapshot()
            sig = s.signals
            noise = self.lathe.params.current_noise_a
            return {
                "z_current": max(sig.z_current_a + _noise(noise, s.time, 0), 0.0),
                "x_current": max(sig.x_current_a + _noise(noise, s.time, 1), 0.0),
                "spindle_current": max(sig.spindle_current_a + _noise(noise, s.time, 2), 0.0),
                "temp_ta": s.temps_c[0],
                "temp_tb": s.temps_c[1],
                "temp_tc": s.temps_c[2],
                "temp_td": s.temps_c[3],
                "pump_relay": self.pump.relay_on and not self.contact_welded,
                "pressure_switch": self.pump.pressure_switch,
                "low_level_switch": self.pump.low_level_switch,
                "alarm_output": self.alarm_output,
                "spindle_speed": sig.spindle_speed_rpm,
                "feed": sig.feed_mm_rev,
                "depth_of_cut": sig.doc_mm,
                "cutting": sig.cutting,
                "ambient_temp": self.lathe.params.ambient_c,
                "pump_current": self.pump.motor_current_a,
            } | self._forced()

    def _forced(self) -> dict[str, float | bool]:
        """What signal-value faults make signals read, whatever the machine does (a
        switch's VALUE is its state: nonzero closed)."""
        out: dict[str, float | bool] = {}
        for name, v in self.faults.forced_values().items():
            out[name] = bool(v) if name in _SWITCHES else v
        return out

    def state(self) -> dict[str, Any]:
        """Everything a test or an operator may want to see (JSON-serialisable)."""
        with self.lock:
            s = self.snapshot()
            job = s.job
            return {
                "time": s.time,
                "job": None
                if job is None
                else {
                    "name": job.name,
                    "idle": job.idle,
                    "speed_rpm": job.speed_rpm,
                    "doc_mm": job.doc_mm,
                    "feed_mm_rev": job.feed_mm_rev,
                },
                "zone": s.signals.zone,
                "film": s.film,
                "im_a": s.signals.im_a,
                "friction_z_n": s.friction_z_n,
                "pump_on_time_s": self.pump.on_time_s_total,
                "pump_starts": self.pump.starts,
                "oil_drained_ml": self.pump.oil_drained_ml_total,
                "reservoir_ml": self.pump.reservoir,
                "pressure_mpa": self.pump.pressure_mpa,
                "watchdog_trips": self.watchdog_trips,
                "faults": [f.spec for f in self.faults.active()],
                "values": self.values(),
            }


def _noise(amplitude_a: float, t: float, channel: int) -> float:
    """Uniform noise in [-a, a], a pure function of the millisecond and the channel."""
    if amplitude_a <= 0:
        return 0.0
    h = zlib.crc32(f"{round(t * 1000)}:{channel}".encode())
    return amplitude_a * (2.0 * h / 0xFFFFFFFF - 1.0)
