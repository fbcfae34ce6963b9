"""The state writes kept in memory while storage fails (a full disk, an I/O error).

`KeptWrites` owns them, in order, and why writing failed: a write that fails is kept with
every write after it, and `flush()` writes them when storage works again. Nothing is lost
unless the process dies before the flush (docs/controller.md, "Durable state").
"""

from __future__ import annotations

import logging
import sqlite3
from collections.abc import Callable
from pathlib import Path
from typing import Any

log = logging.getLogger("guidelube.state.store")

# writes kept while storage fails; past this the oldest cutting windows are dropped first
PENDING_LIMIT = 10_000


class KeptWrites:
    def __init__(self, path: Path, start_problem: str | None) -> None:
        self.path = path
        # why the store runs in memory (its file could not be used at start), or None:
        # nothing then reaches the file, for the whole run
        self.start_problem = start_problem
        self.pending: list[tuple[str, Callable[[], Any]]] = []
        self.error: str | None = None  # why writes are being kept, while they are

    @property
    def write_error(self) -> str | None:
        """Why changes are not reaching the state file: a write failing now, or (for the
        whole run) the reason the file could not be used at start."""
        return self.error if self.error is not None else self.start_problem

    def write(self, what: str, run: Callable[[], Any]) -> tuple[bool, Any]:
        """(True, result) when written now; (False, None) when kept for flush(): storage
        failed now, or earlier writes are still waiting (the order is kept)."""
        if self.pending:
            self._keep(what, run)
            self.flush()
            return False, None
        try:
            return True, run()
        except sqlite3.IntegrityError:
            raise  # a constraint broken is a bug in the caller, not the disk
        except (sqlite3.DatabaseError, OSError) as exc:
            self._failed(what, exc)
            self._keep(what, run)
            return False, None

    def _keep(self, what: str, run: Callable[[], Any]) -> None:
        if (what == "save_cycle_state" and self.pending
                and self.pending[-1][0] == "save_cycle_state"):
            self.pending[-1] = (what, run)  # only the newest state matters
            return
        self.pending.append((what, run))
        if len(self.pending) > PENDING_LIMIT:
            for i, (w, _) in enumerate(self.pending):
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
        if self.start_problem is not None:
            return False
        while self.pending:
            what, run = self.pending[0]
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
