"""Cutting windows from the polled Z current (or the PLC's cutting bit), and IM.

The controller needs, per window: when it ran, and IM, the maximum filtered peak-to-peak Z
current during cutting, ignoring the short spikes at the reversals of motion (BRIEF
section 3, 6). The polled value is already a peak-to-peak amplitude (the I/O part converts
the transducer signal); this tracker only decides where a window starts and ends (threshold
with a minimum duration) and leaves the first and last `spike_max_s` of a window out of IM,
which is where the reversal spikes fall. A change of the (complete) cutting conditions in
the middle of a cut ends the window there and starts the next: an IM is measured under one
set of conditions, never across a job change (a late poll that misses the pause between
two jobs' passes would otherwise give the next, heavier job's current to the last one's
conditions). A change is a job change when a condition moves by more than
`CHANGE_REL` of the window's value: a PLC serving a measured speed that wanders by a few
rpm does not cut its windows into pieces too short to count. Pure: values and times in,
windows out.

Why not IM as the level sustained for a spike-rejection time (a rule that needs samples
denser than that, a waveform block): the controller sees one polled value every 0.5-3 s,
where that rule finds no IM at all.
"""

from __future__ import annotations

from dataclasses import dataclass, field

CHANGE_REL = 0.05  # a job change: some condition moved by more than this share


def changed(a: dict[str, float | None], b: dict[str, float | None]) -> bool:
    """Whether complete conditions `b` are another job than complete `a` (CHANGE_REL)."""
    return a.keys() != b.keys() or any(
        abs(vb - va) > CHANGE_REL * max(abs(va), abs(vb))
        for k, va in a.items() if va is not None and (vb := b[k]) is not None)


@dataclass(frozen=True)
class CutWindow:
    started_at: float
    ended_at: float
    im_a: float
    x_current_a: float | None  # maximum over the window (IM of the X axis), when configured
    spindle_current_a: float | None  # mean over the window
    # the complete conditions the window was cut under (None: none were complete in it)
    conditions: dict[str, float | None] | None = None


@dataclass
class CuttingTracker:
    detect_current_a: float
    detect_min_s: float
    spike_max_s: float
    cutting: bool = False
    _samples: list[tuple[float, float, float | None, float | None]] = field(default_factory=list)
    _conditions: dict[str, float | None] | None = None  # the open window's

    def update(
        self,
        now: float,
        z_current_a: float | None,
        *,
        plc_cutting: bool | None = None,
        x_current_a: float | None = None,
        spindle_current_a: float | None = None,
        conditions: dict[str, float | None] | None = None,
    ) -> CutWindow | None:
        """Feed one poll; returns a window when one has just ended. `conditions`: this
        poll's cutting conditions (only complete ones count: an unknown value does not end
        a window, a different known one does)."""
        if plc_cutting is not None:
            active = plc_cutting
        else:
            active = z_current_a is not None and z_current_a >= self.detect_current_a
        complete = (dict(conditions) if conditions is not None
                    and all(v is not None for v in conditions.values()) else None)
        if active and z_current_a is not None:
            self.cutting = True
            closed = None
            if (complete is not None and self._conditions is not None
                    and changed(self._conditions, complete) and self._samples):
                closed = self._close(now)  # the job changed in the middle of the cut
            if complete is not None and self._conditions is None:
                self._conditions = complete
            self._samples.append((now, z_current_a, x_current_a, spindle_current_a))
            return closed
        if active:
            # the PLC says it cuts but the current is unreadable: the machine cuts all the
            # same (motion is not unknown), but IM must come from read values only, so the
            # window read so far ends here
            self.cutting = True
            return self._close(now) if self._samples else None
        if not self.cutting:
            return None
        # an unreadable current ends the window too: IM must come from read values only
        self.cutting = False
        return self._close(now)

    def _close(self, now: float) -> CutWindow | None:
        samples, self._samples = self._samples, []
        conditions, self._conditions = self._conditions, None
        if not samples:
            return None
        start, end = samples[0][0], samples[-1][0]
        if end - start < self.detect_min_s:
            return None
        core = [s for s in samples if start + self.spike_max_s <= s[0] <= end - self.spike_max_s]
        use = core or samples
        xs = [s[2] for s in samples if s[2] is not None]
        sp = [s[3] for s in samples if s[3] is not None]
        return CutWindow(
            started_at=start,
            ended_at=end,
            im_a=max(s[1] for s in use),
            x_current_a=max(xs) if xs else None,
            spindle_current_a=sum(sp) / len(sp) if sp else None,
            conditions=conditions,
        )
