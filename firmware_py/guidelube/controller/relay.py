"""The pump relay's guarantees, below the decision logic (STYLE.md: every actuator declares
its safe state and its limits).

`RelayGuard` owns the pump output. Safe state OFF. The loop only *requests* ON or OFF; the
guard refuses ON before `min_off_s` has passed since the last OFF, and its own watchdog
thread, apart from the loop, switches the relay OFF when it has been ON for `max_on_s`,
whatever the loop is doing (stalled, blocked on I/O, or asking for more).

What the guard counts, whatever the bus does (docs/controller.md, "The pump relay"):
- ON time runs on the monotonic clock from the *first* ON request of an ON period. A period
  ends only when an OFF is read back: asking ON again, or a write whose read-back failed,
  never restarts the count. An ON write that was not confirmed counts as ON.
- An OFF that does not read back leaves the relay "possibly ON": the watchdog thread
  retries it until it reads back, the status says so (`off_unconfirmed_s`), the controller
  raises `relay_unconfirmed` and drives the alarm output, and it is logged once when it
  starts and once when it ends, not at every retry. Not an OFF written to a relay read back
  OFF and not commanded ON since, unless its read-back reads it ON (`RelayReadOther`):
  nothing but the box switches the relay ON, so a module that does not answer leaves it OFF.
- Oil is what the relay did: `delivered_s()` is the relay's confirmed ON time, from the
  ON's read-back to the OFF's read-back (or to the last poll that read it ON, when a poll
  reads it OFF while the guard has it ON: the module dropped it), summed over every period.
  Polls that could not read it between two reads of ON count as ON when no ON was written
  between them (nothing but the box switches the relay ON); an OFF that was pending ends
  the period at the last read of ON (an OFF write's read-back of ON included), not at the
  read-back of OFF: the module dropped it between (less oil recorded, never more).
  A refused ON (min_off_s, an OFF not read back, a trip) adds nothing; a stall of the loop
  with the relay ON adds at most `max_unseen_s` (the pump module's watchdog timeout) past
  the last read of ON: the stalled box fed no watchdog, so the module dropped the relay. The loop records a phase's ON time and oil from the
  difference of two readings, never from the plan.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass

from guidelube.clock import Clock

log = logging.getLogger(__name__)

# write(on) -> True when the read-back confirms the requested state; raises
# RelayReadOther when the read-back read the relay in the other state
WriteFn = Callable[[bool], bool]


class RelayReadOther(OSError):
    """A write whose read-back read the relay in the other state (a welded relay reads ON
    after its OFF): evidence of the relay's state, unlike a module that did not answer."""


@dataclass(frozen=True)
class RelayStatus:
    on: bool  # what the guard believes the relay is (True also when unconfirmed)
    confirmed: bool  # the last write was read back as asked
    tripped: bool  # the watchdog cut the pump at max_on_s since the last request
    on_since: float | None  # clock.monotonic() of the first ON request of this period
    off_unconfirmed_s: float | None = None  # how long an asked-for OFF has not read back
    problem: str = ""  # the last write failure, while unconfirmed


class RelayGuard:
    def __init__(
        self,
        write: WriteFn,
        clock: Clock,
        *,
        max_on_s: float,
        min_off_s: float,
        watchdog_period_s: float = 0.05,
        max_unseen_s: float | None = None,
    ) -> None:
        if max_on_s <= 0:
            raise ValueError(f"max_on_s = {max_on_s}: must be > 0")
        self._write = write
        self._clock = clock
        self.max_on_s = float(max_on_s)
        self.min_off_s = float(min_off_s)
        self._lock = threading.RLock()
        self._on = True  # unknown at start: assume the worst until OFF is confirmed
        self._confirmed = False
        self._tripped = False
        self._on_since: float | None = None
        self._off_since: float | None = None
        self._off_pending_since: float | None = None  # an OFF asked for, not read back
        self._problem = ""
        self._read_other = False  # the last write's read-back read the other state
        self._stop = threading.Event()
        self._period_s = watchdog_period_s
        self._thread: threading.Thread | None = None
        self.trips = 0
        self.off_retries = 0
        self.reasserts = 0
        self.refusals = 0  # ON requests refused (min_off_s, OFF pending, tripped)
        # the delivery ledger: confirmed ON seconds of closed periods, and the open one's
        # start (the ON's read-back) and the last time a poll read it ON
        self._delivered_s = 0.0
        self._on_confirmed_at: float | None = None
        self._seen_on_at: float | None = None
        # a poll could not read the relay during an ON period (the period was closed at
        # the last ON read, `_unread_from`): a later read of ON, no ON written since, opens
        # it again from that last ON read (nothing but the box switches the relay ON: it
        # was ON throughout)
        self._unread_since: float | None = None
        self._unread_from: float | None = None
        # the longest time after the last read of ON that counts as ON with no read between
        # (the pump module's watchdog timeout): a box that stalled (SIGSTOP, swapping) fed
        # no watchdog, so the module dropped the relay that long after it (None: no bound)
        self._max_unseen_s = max_unseen_s

    # -- lifecycle ----------------------------------------------------------------------
    def start(self) -> bool:
        """Relay OFF first, then the watchdog. Returns whether OFF was confirmed."""
        ok = self.force_off("start")
        if self._thread is None:
            self._thread = threading.Thread(
                target=self._watch, name="relay-watchdog", daemon=True
            )
            self._thread.start()
        return ok

    def close(self) -> None:
        """OFF, then stop the watchdog. Safe to call twice."""
        try:
            self.force_off("shutdown")
        finally:
            self._stop.set()
            t = self._thread
            if t is not None and t is not threading.current_thread():
                t.join(timeout=5)
            self._thread = None

    # -- requests from the loop ---------------------------------------------------------
    def request(self, on: bool) -> bool:
        """Ask for ON or OFF. For OFF: returns whether the relay may still be ON (False
        once an OFF is read back). For ON: whether the guard let it through (written,
        confirmed or not); False when refused (min_off_s, or cut at max_on_s)."""
        with self._lock:
            if not on:
                if not self._on:
                    self._tripped = False
                    return False  # OFF and read back: no write per tick
                self.force_off("request")
                if not self._on:
                    self._tripped = False
                return self._on
            if self._tripped:
                # the loop asked for more than max_on_s: not again until OFF is read back
                self.refusals += 1
                return False
            if self._off_pending_since is not None:
                self.refusals += 1
                return False  # an OFF that has not read back: not ON again until it does
            now = self._clock.monotonic()
            if self._on and self._on_since is not None:
                # already ON (or possibly ON): the period's count goes on; an unconfirmed
                # ON is written again so that it may be confirmed
                if not self._confirmed:
                    self._confirmed = self._safe_write(True)
                    self._note_on_confirmed(now)
                return True
            if self._off_since is not None and now - self._off_since < self.min_off_s:
                self.refusals += 1
                return False
            self._on = True  # even if unconfirmed: may be ON, so the limits apply
            self._on_since = now
            self._confirmed = self._safe_write(True)
            self._note_on_confirmed(now)
            return True

    def ready_in(self) -> float:
        """Seconds until an ON request would be let through (0: now); inf while an OFF has
        not read back or a cut at max_on_s is not yet followed by an OFF request. The
        cycle does not start a pump phase the guard would refuse."""
        with self._lock:
            if self._tripped or self._off_pending_since is not None:
                return float("inf")
            if self._on or self._off_since is None:
                return 0.0
            left = self.min_off_s - (self._clock.monotonic() - self._off_since)
            return max(0.0, left)

    # -- the delivery ledger --------------------------------------------------------------
    def _note_on_confirmed(self, now: float) -> None:
        """After every ON write (`now`: when it was written), read back or not: reads
        that failed before it no longer count as ON once the relay reads ON again."""
        self._unread_since = self._unread_from = None
        if self._confirmed and self._on_confirmed_at is None:
            self._on_confirmed_at = self._seen_on_at = now
        elif self._confirmed and self._seen_on_at is not None:
            self._seen_on_at = max(self._seen_on_at, now)  # its read-back read it ON

    def _credited_end(self, now: float) -> float:
        """Where the open period counts to at `now` with no read of the relay since the
        last read of ON: now, or at most `max_unseen_s` past that read (a stalled box: the
        module's watchdog dropped the relay then; less oil recorded, never more)."""
        if self._max_unseen_s is None or self._seen_on_at is None:
            return now
        return min(now, self._seen_on_at + self._max_unseen_s)

    def _close_period(self, end: float) -> None:
        start = self._on_confirmed_at
        if start is not None:
            self._delivered_s += max(0.0, end - start)
        self._on_confirmed_at = self._seen_on_at = None

    def delivered_s(self) -> float:
        """Confirmed ON seconds of the relay since the guard was made (the open period up
        to now). A phase's delivery is the difference of two readings."""
        with self._lock:
            open_s = 0.0
            if self._on_confirmed_at is not None:
                open_s = max(0.0, self._credited_end(self._clock.monotonic())
                             - self._on_confirmed_at)
            return self._delivered_s + open_s

    def observed(self, on: bool | None, at: float) -> None:
        """A poll's read-back of the relay at monotonic `at` (a reading taken after the
        current ON was written): ON keeps the period open; OFF while the guard has it ON
        means the module dropped it (its watchdog, a restart): the period ends at the last
        poll that read it ON (the oil after it is not counted: less oil recorded, the
        schedule lubricates sooner, never the other way). `on` None (the read failed) ends
        it the same way; a later read of ON with no ON written since opens it again from the
        last read of ON: nothing but the box switches the relay ON, so it was ON throughout
        (a welded relay whose module answers now and then). An ON written meanwhile ends
        that wait (`_note_on_confirmed`): the relay may have been OFF between."""
        with self._lock:
            if (on and self._on_confirmed_at is None and self._unread_since is not None
                    and at > self._unread_since and self._on
                    and (self._confirmed or self._off_pending_since is not None)):
                # read ON again after reads that failed (in an ON period, or while an OFF
                # does not read back: a welded relay runs on), no ON written since: ON
                # throughout, from the last read of ON
                start = self._unread_from if self._unread_from is not None else at
                self._on_confirmed_at, self._seen_on_at = start, at
                self._unread_since = self._unread_from = None
                return
            if self._on_confirmed_at is None or at < self._on_confirmed_at:
                return
            if on:
                self._seen_on_at = max(self._seen_on_at or at, at)
            else:
                # OFF, or not readable (None): unknown is not oil
                end = self._seen_on_at if self._seen_on_at is not None else at
                self._close_period(end)
                if on is None:
                    self._unread_since, self._unread_from = at, end

    def reassert_on(self) -> bool:
        """Write ON again within the current ON period (its max_on_s count goes on): for a
        relay the I/O module dropped after the ON read back (its communication watchdog,
        a power blip), which no request would write again. Returns whether it read back."""
        with self._lock:
            if (not self._on or self._on_since is None or self._tripped
                    or self._off_pending_since is not None):
                return False
            self.reasserts += 1
            self._confirmed = self._safe_write(True)
            self._note_on_confirmed(self._clock.monotonic())
            return self._confirmed

    def force_off(self, why: str) -> bool:
        with self._lock:
            ok = self._safe_write(False)
            now = self._clock.monotonic()
            if ok:
                # an OFF pending until now: the relay went OFF after its last read of ON
                # (the module's watchdog, the weld letting go), not at this read-back
                pending = self._off_pending_since is not None
                self._close_period(self._seen_on_at if pending and self._seen_on_at is not None
                                   else self._credited_end(now))
                if self._on or self._off_since is None:
                    self._off_since = now
                if self._off_pending_since is not None:
                    log.warning("pump relay OFF read back after %.1f s (%d retries)",
                                now - self._off_pending_since, self.off_retries)
                self._on = False
                self._on_since = None
                self._confirmed = True
                self._off_pending_since = None
                self._problem = ""
                self.off_retries = 0
            elif not self._on and not self._read_other:
                # read back OFF before and not commanded ON since, and this write did not
                # read it ON (the module did not answer): nothing but the box switches the
                # relay ON, so it is still OFF (a stop with the module gone is clean)
                self._problem = ""
            else:
                if self._read_other and self._on_confirmed_at is not None:
                    self._seen_on_at = now  # its read-back read it ON: ON until now
                elif self._read_other:
                    # read ON with no period open: after reads that failed, ON throughout
                    # from the last read of ON (as `observed`: no ON written since); with
                    # none (a box started on a relay a killed run left welded ON), from
                    # this read: what it reads from now on is oil
                    start = self._unread_from if self._unread_from is not None else now
                    self._on_confirmed_at, self._seen_on_at = start, now
                    self._unread_since = self._unread_from = None
                self._on = True  # not read back: possibly ON
                self._confirmed = False
                if self._off_pending_since is None:
                    self._off_pending_since = now
                    log.error("pump relay OFF (%s) not confirmed by read-back%s; retrying "
                              "until it is", why, f": {self._problem}" if self._problem else "")
                else:
                    self.off_retries += 1
            return ok

    def check(self) -> bool:
        """Enforce max_on_s now (the watchdog thread calls this; the loop may too).
        Returns True when it tripped just now."""
        with self._lock:
            if not self._on:
                return False
            since = self._on_since
            if since is None:  # possibly on, unknown since when (start-up): cut it now
                self.force_off("unknown")
                return False
            if self._clock.monotonic() - since < self.max_on_s:
                return False
            if self._tripped:
                if self._off_pending_since is not None:
                    self.force_off("retry")
                return False
            log.error("pump relay ON for %.1f s: cut at max_on_s", self.max_on_s)
            self._tripped = True
            self.trips += 1
            self.force_off("max_on_s")
            return True

    @property
    def status(self) -> RelayStatus:
        with self._lock:
            pending = self._off_pending_since
            return RelayStatus(
                self._on, self._confirmed, self._tripped, self._on_since,
                None if pending is None else self._clock.monotonic() - pending,
                self._problem if not self._confirmed else "",
            )

    @property
    def off_since(self) -> float | None:
        """clock.monotonic() of the last confirmed OFF; None while ON or unknown."""
        with self._lock:
            return None if self._on else self._off_since

    @property
    def read_on(self) -> bool:
        """An OFF is pending and the last write's read-back read the relay ON: it did not
        go OFF (welded, or a module that acknowledges OFF and does not apply it)."""
        with self._lock:
            return self._off_pending_since is not None and self._read_other

    @property
    def is_on(self) -> bool:
        return self.status.on

    def _safe_write(self, on: bool) -> bool:
        self._read_other = False
        try:
            ok = bool(self._write(on))
            if not ok:
                self._problem = f"write {'ON' if on else 'OFF'} not read back"
            return ok
        except Exception as exc:  # the I/O layer failed: never let that skip the guard
            self._read_other = isinstance(exc, RelayReadOther)
            self._problem = f"write {'ON' if on else 'OFF'} failed: {exc}"
            return False

    def _watch(self) -> None:
        while not self._stop.wait(self._period_s):
            try:
                self.check()
                # an OFF that was not confirmed is retried until it is
                with self._lock:
                    if self._off_pending_since is not None and not self._tripped:
                        self.force_off("retry")
            except Exception:  # the watchdog must outlive any single failure
                log.exception("relay watchdog")
