"""The state file's integrity check (issue 21: damage no query of the start reaches, a bad
block in pages only old records use, is found only by reading every page).

`check_pages` is the check: `PRAGMA quick_check`, every page once (about 1.4 s on a year's
file). The controller's store defers it (`DeferredCheck`): READY and the first poll do not
wait for it; it runs after the first poll on a reader connection of its own in a thread
(sqlite3 releases the GIL while it reads). A file it finds damaged is the store's write
error for the rest of the run (`storage_error`, the maker's timer), and the marker beside
it (`check_failed_marker`) makes the next start check at once and move it aside
(docs/controller.md, "Durable state").
"""

from __future__ import annotations

import logging
import sqlite3
import threading
from collections.abc import Callable
from pathlib import Path

from guidelube.state.kept import KeptWrites

log = logging.getLogger("guidelube.state.store")


def check_pages(conn: sqlite3.Connection) -> None:
    """A file SQLite opens may still be damaged where no query of the start reaches (a
    file truncated to half): a quick check reads every page once."""
    row = conn.execute("PRAGMA quick_check(1)").fetchone()
    if row is None or str(row[0]).lower() != "ok":
        raise sqlite3.DatabaseError(
            f"database disk image is malformed ({row[0] if row else 'no answer'})")


def check_failed_marker(path: Path) -> Path:
    """The file a deferred check that found `path` damaged leaves beside it: the next
    start checks at once (and moves the file aside)."""
    return path.with_name(path.name + ".check-failed")


class DeferredCheck:
    """The store's check of every page, after the open. `state`: "checked" at the open,
    "deferred" until `start`, then "running", "ok" or "damaged"; "none" for a reader or an
    in-memory store (nothing to check)."""

    def __init__(self, path: Path, kept: KeptWrites,
                 connect: Callable[[], sqlite3.Connection]) -> None:
        self.path = path
        self._kept = kept
        self._connect = connect
        self.state = "none"
        self._detail = ""
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        """Start the deferred check in its thread; once, and nothing when not deferred."""
        if self.state != "deferred":
            return
        self.state = "running"
        self._thread = threading.Thread(target=self._run, name="state-quick-check",
                                        daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            conn = self._connect()
            try:
                check_pages(conn)
            finally:
                conn.close()
        except (sqlite3.DatabaseError, OSError) as exc:
            self._detail = str(exc)
            self.state = "damaged"
        else:
            self.state = "ok"

    def wait(self, timeout_s: float) -> str:
        """Wait for a running check (tests, a benchmark); its state."""
        t = self._thread
        if t is not None:
            t.join(timeout_s)
        return self.state

    def problem(self) -> str | None:
        """Why the check found the file damaged, or None (not found, or not yet). The
        first time: it becomes the store's write error for the rest of the run, and the
        marker is written beside the file (the next start checks at once)."""
        if self.state != "damaged":
            return None
        if self._kept.detached is None:
            problem = (f"{self.path}: quick_check found the state database damaged "
                       f"({self._detail}); the next start moves it aside (kept) and begins "
                       "a new one")
            try:
                check_failed_marker(self.path).write_text(problem + "\n", "utf-8")
            except OSError as exc:
                problem += f" (its marker not written: {exc.strerror})"
            log.error("%s", problem)
            self._kept.detached = problem
        return self._kept.detached
