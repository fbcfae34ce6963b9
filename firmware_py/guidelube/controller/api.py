"""Contracts between the control loop and the parts around it (MQTT link, web page, fleet).

The loop is single-threaded and owns all decisions. Other threads (paho's network loop, a
web server's) never touch controller state: they put a `Command` on the `CommandQueue` (or
call `CommandQueue.call`, which waits for the reply); the loop drains the queue once per
tick, runs each command between pump decisions through the one command path
(guidelube.controller.commands.run_command) and calls `reply` with the result. Events (lube
cycles, alarms) are written by the loop to the SQLite outbox in the same transaction as the
record they describe (guidelube.state.outbox), so none is lost; the MQTT link only reads the
outbox, publishes in order, and deletes what the broker acknowledged.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

from guidelube.controller.commands import (
    COMMAND_NAMES,
    CommandHandler,
    CommandRefused,
    error_reply,
    parse_args,
)

__all__ = ["COMMAND_NAMES", "Command", "CommandHandler", "CommandQueue", "Link"]


@dataclass
class Command:
    """A validated command. `args` is the payload after validation (commands.parse_args)."""

    name: str
    args: dict[str, Any]
    reply: Callable[[dict[str, Any]], None]
    correlation: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)
    _claimed: bool = field(default=False, repr=False)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def claim(self) -> bool:
        """True for the first caller only: the loop claims a command before running it, a
        caller that stopped waiting claims it to withdraw it, so it runs at most once and
        never after its caller was told it did not."""
        with self._lock:
            if self._claimed:
                return False
            self._claimed = True
            return True


class CommandQueue:
    """Thread-safe hand-over from other threads to the control loop."""

    def __init__(self, maxsize: int = 100) -> None:
        self._q: queue.Queue[Command] = queue.Queue(maxsize=maxsize)

    def put(self, command: Command) -> bool:
        """False when full: the caller replies 'busy' and nothing changes."""
        try:
            self._q.put_nowait(command)
        except queue.Full:
            return False
        return True

    def drain(self) -> list[Command]:
        """The commands waiting, each claimed for the loop (withdrawn ones are left out)."""
        out: list[Command] = []
        while True:
            try:
                c = self._q.get_nowait()
            except queue.Empty:
                return out
            if c.claim():
                out.append(c)

    def call(self, name: str, data: Mapping[str, Any], *, machine: str | None = None,
             timeout_s: float = 5.0) -> dict[str, Any]:
        """Validate, hand over, wait for the loop's reply; for a thread other than the
        loop's (the web page). Returns the reply body (commands' one shape); never raises.
        Not answered within `timeout_s` (the loop is stalled): withdrawn, not run, and
        the reply says so."""
        try:
            args = parse_args(name, data, machine=machine)
        except CommandRefused as exc:
            return error_reply(str(exc))
        done = threading.Event()
        box: list[dict[str, Any]] = []

        def reply(body: dict[str, Any]) -> None:
            box.append(body)
            done.set()

        command = Command(name, args, reply)
        if not self.put(command):
            return error_reply("busy: too many commands waiting; nothing changed")
        if done.wait(timeout_s):
            return box[0]
        if command.claim():
            return error_reply(f"not run: the controller did not take it within "
                               f"{timeout_s:g} s; nothing changed")
        if done.wait(timeout_s):  # the loop took it just now: its reply follows
            return box[0]
        return error_reply(f"taken by the controller but not answered within {timeout_s:g} s")


class Link(Protocol):
    """What the loop calls on the MQTT link (or on nothing, when no broker is configured)."""

    def publish_state(self, state: dict[str, Any]) -> None: ...
    def publish_telemetry(self, telemetry: dict[str, Any]) -> None: ...
    def wake(self) -> None:
        """New rows are in the outbox: publish them soon."""
        ...

    def close(self) -> None: ...
