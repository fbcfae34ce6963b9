"""The state writes kept in memory while storage fails (a full disk, an I/O error).

`KeptWrites` owns them, in order, and why writing failed: a write that fails is kept with
every write after it, and `flush()` writes them when storage works again. Nothing is lost
unless the process dies before the flush, or stops while storage still fails: then
`lost_at_stop` says what was lost (state/unwritten.py; docs/controller.md, "Durable state").
"""

from __future__ import annotations

import logging
import os
import sqlite3
from collections.abc import Callable
from pathlib import Path
from typing import Any

from guidelube.state import unwritten

log = logging.getLogger("guidelube.state.store")

Describe = Callable[[], dict[str, Any]]

# writes kept while storage fails; past this the oldest cutting windows are dropped first
PENDING_LIMIT = 10_000


class KeptWrites:
    def __init__(self, path: Path, start_problem: str | None) -> None:
        self.path = path
        # why the store runs in memory (its file could not be used at start), or None:
        # nothing then reaches the file, for the whole run
        self.start_problem = start_problem
        # (what, the write, its record as the journal line of a stop that loses it)
        self.pending: list[tuple[str, Callable[[], Any], Describe]] = []
        self.lost = 0  # changes a stop could not write (lost_at_stop)
        self.error: str | None = None  # why writes are being kept, while they are
        # (st_dev, st_ino) of the file the store opened, and why the path stopped being it
        # (deleted or replaced while running: SQLite goes on writing to the old file, which
        # no restart will read); sticky for the run
        self.file_id: tuple[int, int] | None = None
        self.detached: str | None = None

    @property
    def write_error(self) -> str | None:
        """Why changes are not reaching the state file: a write failing now, or (for the
        whole run) the reason the file could not be used at start."""
        if self.error is not None:
            return self.error
        return self.start_problem if self.start_problem is not None else self.detached

    def opened(self) -> None:
        """Note which file the store opened (check_file compares the path with it)."""
        try:
            st = os.stat(self.path)
        except OSError:
            return
        self.file_id = (st.st_dev, st.st_ino)

    def check_file(self) -> str | None:
        """Why the file at `path` is no longer the one the store writes (deleted, or
        replaced by another file), or None while it is. Sticky: once the path has left the
        open file, what this run records reaches no file a restart reads."""
        if self.detached is not None or self.file_id is None or self.start_problem:
            return self.detached
        try:
            st = os.stat(self.path)
        except FileNotFoundError:
            self.detached = (f"{self.path} was deleted while running: changes since reach "
                             "no file a restart reads")
        except OSError as exc:
            self.detached = f"{self.path} cannot be checked ({exc})"
        else:
            if (st.st_dev, st.st_ino) != self.file_id:
                self.detached = (f"{self.path} was replaced by another file while running: "
                                 "changes since reach no file a restart reads")
        if self.detached is not None:
            log.error("%s", self.detached)
        return self.detached

    def write(self, what: str, run: Callable[[], Any],
              describe: Describe | None = None) -> tuple[bool, Any]:
        """(True, result) when written now; (False, None) when kept for flush(): storage
        failed now, or earlier writes are still waiting (the order is kept). `describe`
        gives the change as a record, for the journal of a stop that cannot write it."""
        entry = (what, run, describe or (lambda: {"unwritten": what}))
        if self.pending:
            self._keep(entry)
            self.flush()
            return False, None
        try:
            return True, run()
        except sqlite3.IntegrityError:
            raise  # a constraint broken is a bug in the caller, not the disk
        except (sqlite3.DatabaseError, OSError) as exc:
            self._failed(what, exc)
            self._keep(entry)
            return False, None

    def _keep(self, entry: tuple[str, Callable[[], Any], Describe]) -> None:
        what = entry[0]
        if (what == "save_cycle_state" and self.pending
                and self.pending[-1][0] == "save_cycle_state"):
            self.pending[-1] = entry  # only the newest state matters
            return
        self.pending.append(entry)
        if len(self.pending) > PENDING_LIMIT:
            for i, (w, _, _) in enumerate(self.pending):
                if w == "record_cut":
                    del self.pending[i]
                    log.warning("state storage failing: a cutting window was dropped")
                    break

    def _failed(self, what: str, exc: BaseException) -> None:
        message = f"{what}: {exc}"
        if self.error is None:
            log.error("%s: state database write failed (%s); keeping changes in memory "
                      "until it works again", self.path, message)
        self.error = message

    def flush(self) -> bool:
        """Write what was kept while storage failed, in order. True when nothing is left
        and the state reaches its file (an in-memory store never does)."""
        if self.start_problem is not None or self.detached is not None:
            return False
        while self.pending:
            what, run, _ = self.pending[0]
            try:
                run()
            except sqlite3.IntegrityError as exc:
                log.error("%s: kept write %s refused (%s): dropped", self.path, what, exc)
            except (sqlite3.DatabaseError, OSError) as exc:
                self.error = f"{what}: {exc}"
                return False
            self.pending.pop(0)
        if self.error is not None:
            log.warning("%s: state database writes work again; kept changes written",
                        self.path)
        self.error = None
        return True

    def lost_at_stop(self) -> int:
        """At a stop whose storage still fails: each kept change as one journal line of
        JSON at err, and a marker for the next start (records_lost). How many were lost."""
        records = [describe() for _, _, describe in self.pending]
        self.lost = len(records)
        cycles = unwritten.cycles_of(records)
        log.error("%s: %d state changes could not be written (%s): lost at this stop, each "
                  "follows as one JSON line%s; the next start raises records_lost",
                  self.path, len(records), self.write_error,
                  f" (cycles {', '.join(map(str, cycles))})" if cycles else "")
        for record in records:
            log.error("%s", unwritten.line(record))
        unwritten.write_marker(self.path, {"changes": len(records), "cycles": cycles,
                                           "error": self.write_error})
        return self.lost
