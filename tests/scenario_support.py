"""Scenario runs: the controller against the simulator's machine model on a SimulatedClock,
with faults switched on and off at given times, checked for the safety invariants.

Two ways to the machine:
- `ModelIO` (default): the simulator's machine model in process, no sockets: its
  engineering values as the adapter's `Reading`s, with the faults as the adapter reports
  them (a device that does not reply, or replies slower than its timeout, is a timeout; an
  open thermocouple `open_circuit`; an NE 43 loop fault `loop_fault`; garbage words
  `out_of_range`, which the real adapter sees only where they leave the valid range: the
  Modbus scenarios read real garbage), and the armed relay module's watchdog (the relay
  drops when the pump module has heard nothing for `watchdog_timeout_s`). A 24-hour shift
  takes seconds.
- `modbus = true`: the real adapter (ModbusIO) against SimServer over TCP loopback, the
  same clock.

The invariants (issue 9), each a list of violations (empty: held):
- relay never ON longer than `max_on_s` plus one poll;
- while the machine works (a job, not idle) or its motion is unknown, no gap between pump
  starts longer than the ordinary cycle plus one poll, except while the pump is in a
  latched, alarmed fault (or cannot be driven: its module does not reply);
- every fault alarmed within its detection time (one poll after it becomes detectable),
  with the alarm output ON at that poll;
- the alarm output ON at every poll while any alarm is active (unless its module does not
  reply);
- oil is what the relay did, at every poll: the recorded oil (the closed cycles' counters,
  plus the open pump phase's confirmed ON time that a restart would record) is the
  simulated pump's relay ON time at its flow within 2 % (and `OIL_SLACK_ML`);
- the counters equal the sum of the cycle records;
- a fault-free run raises no alarm.
"""

from __future__ import annotations

import random
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from controller_support import deep_update, sim_controller_data
from guidelube.clock import SimulatedClock
from guidelube.config import parse_config
from guidelube.controller.loop import Controller
from guidelube.controller.models import ModelSet
from guidelube.core.cycle import Phase
from guidelube.io.quality import Quality, Reading
from guidelube.state import StateStore
from guidelube_tools.sim.schedule import Job, Schedule, job_from_mapping
from guidelube_tools.sim.server import SimServer

START = 1_800_000_000.0
TOP_UP_BELOW_ML = 1200.0  # of the simulator's 4 l reservoir (its switch closes at 400 ml)
SCENARIOS = Path(__file__).parent / "scenarios"
# the oil check's absolute slack besides its 2 %: a relay the module dropped between two
# polls ran up to a poll after the last poll that read it ON, which no record can know
OIL_SLACK_ML = 0.0
# a latched, alarmed pump fault: the pump is kept off (or cannot be trusted) on purpose
PUMP_FAULT_CODES = {"pressure_not_reached", "relay_stuck", "relay_unconfirmed", "max_on_cut"}


# -- the machine model as MachineIO ----------------------------------------------------------
class ModelIO:
    def __init__(self, sim: SimServer, cfg: Any, clock: SimulatedClock) -> None:
        self.sim, self.clock, self.cfg = sim, clock, cfg
        self.signals = cfg.io.signals
        roles = cfg.controller.signals
        self.pump_relay, self.alarm_output = roles.pump_relay, roles.alarm_output
        self.pump_device = self.signals[self.pump_relay].device
        self.watchdog_s = cfg.io.devices[self.pump_device].watchdog_timeout_s
        self._restarts_seen = 0

    def reachable(self, device: str) -> bool:
        faults = self.sim.faults
        if faults.has("device-offline", device):
            return False
        slow = faults.get("slow-replies", device)
        return slow is None or (slow.seconds or 0.0) < self.cfg.io.devices[device].timeout_s

    def _heard(self, now: float) -> None:
        # the WAGO module's armed watchdog: outputs drop when the master falls silent
        self.sim.machine.relay_deadline = now + self.watchdog_s

    def read_all(self, *, force: bool = False) -> dict[str, Reading]:
        now = self.clock.time()
        self.sim.advance()
        values = self.sim.machine.values()
        faults = self.sim.faults
        if self.reachable(self.pump_device):
            self._heard(now)
        reachable = {d: self.reachable(d) for d in self.cfg.io.devices}
        out = {}
        for name, sig in self.signals.items():
            v = values.get(name)
            if not reachable[sig.device]:
                r = Reading(name, None, "", Quality.timeout, now, "no reply (model)")
            elif faults.has("garbage-values", sig.device):
                r = Reading(name, None, "", Quality.out_of_range, now, "garbage")
            elif faults.has("thermocouple-open", name):
                r = Reading(name, None, "", Quality.open_circuit, now, "open circuit")
            elif faults.get("loop-current", name) is not None:
                r = Reading(name, None, "", Quality.loop_fault, now, "loop current")
            elif v is None:
                r = Reading(name, None, "", Quality.unknown, now, "not simulated")
            else:
                r = Reading(name, v, sig.unit, Quality.good, now)
            # taken now on the monotonic clock too (the pump driver judges a relay read
            # after its ON by it, as it does the adapter's readings)
            out[name] = replace(r, mono=self.clock.monotonic())
        return out

    def watchdog_status(self) -> dict[str, Any]:
        """The relay module's watchdog as the adapter's check sees it: a module restart
        stops it, the next check finds it stopped and arms it again (io.watchdog)."""
        from guidelube.io.watchdog import WatchdogStatus

        restarts = self.sim.module_restarts.get(self.pump_device, 0)
        detail = "armed"
        if restarts != self._restarts_seen:
            self._restarts_seen = restarts
            detail = "found stopped (module restart?); armed again"
        return {self.pump_device: WatchdogStatus(self.pump_device, "model", "armed", detail,
                                                 self.clock.monotonic())}

    def write_coil(self, name: str, on: bool) -> Reading:
        now = self.clock.time()
        if not self.reachable(self.signals[name].device):
            return Reading(name, None, "", Quality.timeout, now, "no reply (model)")
        if name == self.pump_relay:
            self.sim.machine.set_relay(on, now)
            self._heard(now)
        elif name == self.alarm_output:
            self.sim.machine.set_alarm_output(on)
        return Reading(name, on, "", Quality.good, now)

    def close(self) -> None:
        pass


# -- scenarios ---------------------------------------------------------------------------------
@dataclass
class FaultAt:
    spec: str
    at_s: float
    until_s: float | None = None
    alarm: str | None = None  # the alarm it must raise ("a|b": either)
    within_s: float | None = None  # after `at_s` (default: two polls)


@dataclass
class Scenario:
    name: str
    duration_s: float
    schedule: Schedule
    config: dict[str, Any] = field(default_factory=dict)
    faults: list[FaultAt] = field(default_factory=list)
    alarms: list[str] | None = None  # exactly these codes raised (None: not checked)
    should_fail: bool = False
    fail_reason: str = ""
    modbus: bool = False
    mode: str = "smart"
    gap_bound_s: float | None = None  # override of the no-gap bound (SHOULD_FAIL cases)
    initial_film: float = 0.7


def load_scenario(path: Path) -> Scenario:
    doc = tomllib.loads(path.read_text("utf-8"))
    jobs = [job_from_mapping(row, f"{path.name} schedule[{i}]")
            for i, row in enumerate(doc.get("schedule", []))]
    faults = [FaultAt(**f) for f in doc.get("faults", [])]
    expect = doc.get("expect", {})
    return Scenario(
        name=path.stem, duration_s=float(doc["duration_s"]),
        schedule=Schedule(jobs or [Job("cut", 3600.0, 500.0, 1.0, 0.25, 220.0)],
                          repeat=doc.get("repeat", True)),
        config=doc.get("config", {}), faults=faults, alarms=expect.get("alarms"),
        should_fail=bool(doc.get("should_fail", False)),
        fail_reason=str(doc.get("fail_reason", "")), modbus=bool(doc.get("modbus", False)),
        mode=str(doc.get("mode", "smart")), gap_bound_s=expect.get("gap_bound_s"),
    )


@dataclass
class Result:
    violations: list[str]
    cycles: list[dict[str, Any]]
    raised: set[str]
    polls: int
    worst_oil_ml: float = 0.0  # the records' largest gap from the pump at any poll


def run_scenario(sc: Scenario, tmp: Path) -> Result:
    data = sim_controller_data(tmp, 1)
    # the relay module's watchdog covers three polls of the scenario's poll period
    base = {"controller": {"poll_period_s": 5.0},
            "io": {"devices": {"pump": {"watchdog_timeout_s": 30.0},
                               **{d: {"timeout_s": 0.05, "retries": 0}
                                  for d in ("ai", "tc", "plc")}}}}
    deep_update(data, base)
    deep_update(data, sc.config)
    cfg = parse_config(data)
    clock = SimulatedClock(START)
    sim = SimServer(cfg.io, clock=clock, schedule=sc.schedule, initial_film=sc.initial_film)
    io: Any
    if sc.modbus:
        from guidelube.inputs import open_inputs

        sim.start()
        data["io"]["buses"]["sim"]["port"] = sim.port
        cfg = parse_config(data)
        io = open_inputs(cfg.io, clock, wire_clock=clock)
        io.open()
        io.arm_watchdog()
    else:
        io = ModelIO(sim, cfg, clock)
    store = StateStore(cfg.state.db_path, machine="lathe-1")
    ctl = Controller(cfg, io, clock, store, ModelSet.load(cfg.models), mode=sc.mode)
    try:
        ctl.start()
        return _run(sc, cfg, clock, sim, ctl, store)
    finally:
        ctl.close()
        if sc.modbus:
            sim.stop()


def _run(sc: Scenario, cfg: Any, clock: SimulatedClock, sim: SimServer, ctl: Controller,
         store: StateStore) -> Result:
    poll = cfg.controller.poll_period_s
    pump_dev = cfg.io.signals[cfg.controller.signals.pump_relay].device
    bound = sc.gap_bound_s if sc.gap_bound_s is not None else \
        cfg.control.ordinary_on_s + cfg.control.ordinary_off_s + poll
    max_on = cfg.pump.max_on_s + poll
    out: list[str] = []
    raised: set[str] = set()
    active_faults: set[str] = set()
    on_since: float | None = None
    last_start: float | None = None
    must_since: float | None = None
    detect: dict[int, float] = {}  # fault index -> when it was seen alarmed
    flow_ml_s = cfg.control.pump_flow_ml_min / 60.0
    worst_oil = 0.0  # the largest gap seen between the records and the pump (ml)
    oil_reports = 0
    over_start = -1  # the pump start already reported as running past max_on_s + poll
    polls = 0
    while clock.time() < START + sc.duration_s:
        now = clock.time()
        t = now - START
        for i, f in enumerate(sc.faults):
            if f.at_s <= t and i not in detect and f.spec not in active_faults and \
                    (f.until_s is None or t < f.until_s):
                sim.inject(f.spec)
                active_faults.add(f.spec)
            if f.until_s is not None and t >= f.until_s and f.spec in active_faults:
                sim.clear(f.spec)
                active_faults.discard(f.spec)
                ctl.handle_command("alarm-ack", {})  # repaired: the operator acknowledges
        if sim.machine.pump.reservoir < TOP_UP_BELOW_ML and not sim.faults.has("low-level"):
            # the operator tops the reservoir up in a break, before its low-level switch
            sim.machine.refill()
            ctl.handle_command("reservoir-refilled", {})
        ctl.step()
        polls += 1
        codes = set(store.active_codes())
        raised |= codes
        relay = bool(sim.machine.pump.relay_on)
        pump_reachable = not sim.faults.has("device-offline", pump_dev)
        # relay ON time
        if relay and on_since is None:
            on_since = now
            last_start = now
        elif not relay:
            on_since = None
        if on_since is not None and now - on_since > max_on:
            out.append(f"t={t:.0f}: relay ON for {now - on_since:.0f} s > max_on_s + poll")
            on_since = now  # one report per excess
        # and as the pump itself counts it (its run since the relay last went ON, whoever
        # switched it): never past max_on_s + one poll
        pump = sim.machine.pump
        if pump.relay_on and pump.run_s > max_on + 1e-6 and pump.starts != over_start:
            over_start = pump.starts
            out.append(f"t={t:.0f}: the pump has run {pump.run_s:.0f} s > max_on_s + poll")
        # no dry gap while working or motion unknown, except in a latched pump fault
        job, _ = sim.machine.job_at(now)
        working = job is not None and not job.idle
        must = working or ctl.idle.motion_unknown
        exempt = ctl.cycle.state.phase is Phase.FAULT or not pump_reachable or \
            bool(codes & PUMP_FAULT_CODES)
        if must and not exempt:
            if must_since is None:
                must_since = now
            since = max(must_since, last_start) if last_start is not None else must_since
            if now - since > bound:
                out.append(f"t={t:.0f}: no pump start for {now - since:.0f} s while "
                           f"{'working' if working else 'motion unknown'} (bound {bound:g} s)")
                must_since = now
        else:
            must_since = None
        # alarm output
        if codes and cfg.controller.signals.alarm_output and pump_reachable and \
                not sim.machine.alarm_output:
            out.append(f"t={t:.0f}: alarm output OFF while {sorted(codes)} active")
        # detection, with the alarm output ON at that poll
        for i, f in enumerate(sc.faults):
            if (f.alarm and i not in detect and f.at_s <= t
                    and set(f.alarm.split("|")) & codes):
                detect[i] = t
                if cfg.controller.signals.alarm_output and pump_reachable and \
                        not sim.machine.alarm_output:
                    out.append(f"t={t:.0f}: {f.alarm} raised with the alarm output OFF")
        # oil is what the relay did: the records (and the open phase's confirmed ON time)
        # against the pump's relay ON time, at every poll
        recorded = float(store.conn.execute(
            "SELECT COALESCE(SUM(oil_ml), 0) FROM counters WHERE scope = 'total'"
        ).fetchone()[0])
        recorded += (ctl.phase_delivered_s(ctl.cycle.state) or 0.0) * flow_ml_s
        pumped = sim.machine.pump.on_time_s_total * flow_ml_s
        worst_oil = max(worst_oil, abs(recorded - pumped))
        if abs(recorded - pumped) > 0.02 * pumped + OIL_SLACK_ML + 1e-6 and oil_reports < 5:
            oil_reports += 1
            out.append(f"t={t:.0f}: recorded {recorded:.1f} ml, the pump delivered "
                       f"{pumped:.1f} ml (more than 2 % apart)")
        clock.advance(poll)
    for i, f in enumerate(sc.faults):
        if f.alarm is None:
            continue
        within = f.within_s if f.within_s is not None else 2 * poll
        if i not in detect:
            out.append(f"fault {f.spec} at {f.at_s:g} s: alarm {f.alarm} never raised")
        elif detect[i] - f.at_s > within:
            out.append(f"fault {f.spec} at {f.at_s:g} s: alarm {f.alarm} after "
                       f"{detect[i] - f.at_s:g} s > {within:g} s")
    if sc.alarms is not None and raised != set(sc.alarms):
        out.append(f"alarms raised {sorted(raised)}, expected {sorted(sc.alarms)}")
    cycles = list(reversed(store.cycles(limit=100_000)))
    # oil is what the relay did: the relay guard's ledger (its confirmed ON time, what a
    # record must come from) is the simulated pump's relay ON time within 2 %
    known_ml = ctl.relay.delivered_s() * cfg.control.pump_flow_ml_min / 60.0
    pumped_ml = sim.machine.pump.on_time_s_total * cfg.control.pump_flow_ml_min / 60.0
    if abs(known_ml - pumped_ml) > 0.02 * max(pumped_ml, 1.0):
        out.append(f"the relay guard counts {known_ml:.1f} ml, the pump delivered "
                   f"{pumped_ml:.1f} ml (more than 2 % apart)")
    c = store.counters()["total"]["all"]
    oil = sum(x["oil_ml"] or 0.0 for x in cycles if x["status"] != "pumping")
    if abs(c["oil_ml"] - oil) > 1e-6 or c["cycles"] != sum(
            1 for x in cycles if x["status"] != "pumping"):
        out.append(f"counters {c} != sum of cycles ({oil} ml, {len(cycles)} cycles)")
    return Result(out, cycles, raised, polls, worst_oil)


# -- a seeded 24-hour mixed shift ----------------------------------------------------------
SHIFT = [
    Job("setup", 1800.0, idle=True),
    Job("finish", 5400.0, 1000.0, 0.5, 0.1, 147.5),
    Job("medium", 5400.0, 500.0, 1.0, 0.25, 220.0),
    Job("lunch", 2700.0, idle=True),
    Job("rough", 7200.0, 250.0, 1.5, 0.5, 220.0),
    Job("level 4", 5400.0, 500.0, 1.5, 0.4, 220.0),
    Job("setup", 1200.0, idle=True),
    Job("level 2", 5400.0, 750.0, 0.5, 0.25, 147.5),
    Job("night idle", 14400.0, idle=True),
    Job("night job", 14400.0, 500.0, 1.0, 0.25, 220.0),
    Job("end", 18000.0, idle=True),
]

# every kind of fault the simulator has, with the alarm it must raise and how long after
# its start it may take to become detectable (poll: the scenario's poll period)
FAULT_KINDS: list[tuple[str, str | None, str]] = [
    ("device-offline:ai", "sensor_z_current", "poll"),
    ("device-offline:tc", "sensor_temperature", "poll"),
    ("thermocouple-open:temp_tc", "sensor_temperature", "poll"),
    ("slow-replies:ai:2.0", "sensor_z_current", "poll"),
    ("garbage-values:tc", "sensor_temperature", "poll"),
    ("low-level", "low_level", "debounce"),
    ("pressure-never-builds", "pressure_not_reached", "cycle"),
    # closed at the next pump start, or (closed in a pause) the pump seen running after
    # the relay's OFF: relay_stuck, which keeps the pump OFF until acknowledged
    ("pressure-stuck-closed", "pressure_before_start|relay_stuck", "cycle"),
    # issue 21: a Z clamp fallen off reads 0 A, good quality, while the spindle works
    ("signal-value:z_current:0", "sensor_current", "poll"),
    # a relay module restart: its outputs drop, its watchdog is armed again at the next
    # check; no alarm unless a pump phase was running (then pump_relay_dropped)
    ("module-restart:pump", None, ""),
]


def random_shift(seed: int, poll_s: float = 5.0) -> Scenario:
    """24 h of the mixed shift with one fault of every kind, at seeded random times (while
    the machine works) and for seeded random lengths, one at a time."""
    rng = random.Random(seed)
    kinds = list(FAULT_KINDS)
    rng.shuffle(kinds)
    schedule = Schedule(SHIFT, repeat=False)
    faults = []
    t = 1800.0
    for spec, alarm, latency in kinds:
        start = t + rng.uniform(300, 1800)
        found = schedule.at(start)
        while found is not None and found[0].idle:  # faults start while the machine works
            start = schedule.next_boundary_s(start) + 60.0
            found = schedule.at(start)
        length = rng.uniform(900, 2400)
        # a fault the next poll can see is alarmed at that poll: within one poll of its start
        within = {"poll": poll_s, "debounce": 4 * poll_s,
                  "cycle": 330.0 + 8.0 + 2 * poll_s, "": None}[latency]
        faults.append(FaultAt(spec, start, start + length, alarm, within))
        t = start + length + rng.uniform(1800, 3600)  # cleared, acknowledged, recovered
    return Scenario(name=f"shift-24h-seed{seed}", duration_s=86_400.0,
                    schedule=schedule, faults=faults,
                    config={"pump": {"retries": 1, "retry_delay_s": 60.0},
                            "supervision": {"idle_after_s": 600.0, "max_gap_s": 1800.0,
                                            "lube_on_resume_after_s": 900.0}})
