"""One idempotent shutdown path, outputs first (STYLE.md, after Klipper's invoke_shutdown).

Handlers registered as outputs (the pump relay, the alarm output) run before every other
handler (state, MQTT, I/O connections); every handler runs even if an earlier one raised;
calling `run` twice runs nothing the second time. Signals (SIGTERM, SIGINT) only set the
stop flag: the loop exits at its next tick and its `finally` runs the path, so the relay
goes OFF on every exit that Python sees.
"""

from __future__ import annotations

import logging
import signal
import threading
from collections.abc import Callable
from types import FrameType

log = logging.getLogger(__name__)


class Shutdown:
    def __init__(self) -> None:
        self._outputs: list[tuple[str, Callable[[], object]]] = []
        self._others: list[tuple[str, Callable[[], object]]] = []
        self._done = False
        self._lock = threading.Lock()
        self.stop_requested = threading.Event()
        self.reason: str | None = None
        self.errors: list[str] = []

    def add(self, name: str, fn: Callable[[], object], *, output: bool = False) -> None:
        (self._outputs if output else self._others).append((name, fn))

    def request(self, reason: str) -> None:
        if self.reason is None:
            self.reason = reason
        self.stop_requested.set()

    def install_signal_handlers(self) -> None:
        def handler(signum: int, _frame: FrameType | None) -> None:
            self.request(signal.Signals(signum).name)

        for sig in STOP_SIGNALS:
            signal.signal(sig, handler)
        # the other signals whose default action ends a process skip the shutdown path
        # (relay OFF first) and leave the pump to the module's watchdog: SIGUSR1 is what
        # log-rotation scripts send to "reopen logs". The box has no log file to reopen:
        # they are said once each and ignored; SIGTERM stops it
        for sig in IGNORED_SIGNALS:
            signal.signal(sig, _ignored)

    def run(self, reason: str = "exit") -> list[str]:
        """Run every handler once: outputs first, then the rest in reverse order of
        registration (what was opened last is closed first). Returns the errors."""
        with self._lock:
            if self._done:
                return []
            self._done = True
        if self.reason is None:
            self.reason = reason
        errors: list[str] = []
        for name, fn in [*self._outputs, *reversed(self._others)]:
            try:
                fn()
            except Exception as exc:
                errors.append(f"{name}: {type(exc).__name__}: {exc}")
                log.error("shutdown handler %s failed: %s", name, exc)
        self.errors = errors
        # one line for every stop (a SIGTERM from systemd included), at the priority it has
        steps = ", ".join(n for n, _ in [*self._outputs, *reversed(self._others)])
        if errors:
            log.warning("stopped (%s) with %d failed shutdown step(s); ran: %s", self.reason,
                        len(errors), steps or "nothing")
        else:
            log.info("stopped (%s): %s off first, then %s", self.reason,
                     ", ".join(n for n, _ in self._outputs) or "no output",
                     ", ".join(n for n, _ in reversed(self._others)) or "nothing else")
        return errors

    @property
    def done(self) -> bool:
        return self._done


# the signals that stop the box through its shutdown path (SIGQUIT too: a stop asked for
# at a terminal, whose default would dump core without switching the relay OFF)
STOP_SIGNALS = tuple(getattr(signal, n) for n in ("SIGTERM", "SIGINT", "SIGHUP", "SIGQUIT")
                     if hasattr(signal, n))
# every other signal whose default action ends the process, but those that report the
# process's own fault (SEGV, BUS, FPE, ILL, ABRT, SYS: not safely ignorable) and the two
# that cannot be caught (KILL, STOP): said once and ignored
IGNORED_SIGNALS = tuple(
    [getattr(signal, n) for n in ("SIGUSR1", "SIGUSR2", "SIGALRM", "SIGVTALRM", "SIGPROF",
                                  "SIGIO", "SIGPWR", "SIGSTKFLT", "SIGXCPU", "SIGXFSZ",
                                  "SIGTRAP") if hasattr(signal, n)]
    + (list(range(signal.SIGRTMIN, signal.SIGRTMAX + 1)) if hasattr(signal, "SIGRTMIN")
       else []))
_said: set[int] = set()


def _ignored(signum: int, _frame: FrameType | None) -> None:
    if signum not in _said:
        _said.add(signum)
        log.warning("signal %s ignored (the box stops on SIGTERM, SIGINT, SIGHUP or SIGQUIT; "
                    "it has no log file to reopen)", _name(signum))


def _name(signum: int) -> str:
    try:
        return signal.Signals(signum).name
    except ValueError:  # a real-time signal without a name of its own
        return f"SIGRTMIN+{signum - signal.SIGRTMIN}"
