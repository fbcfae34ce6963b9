"""One controller per state directory: `guidelube run` holds an exclusive lock on a file
beside its state database for as long as it runs, taken before it touches any I/O module.

A second `run` started by hand beside the service (or a second unit pointed at the same
config) would otherwise arm the relay module's watchdog, write the pump coil and fight the
first over the state file. It refuses in one line, naming the holder's pid, before it opens
a bus. The lock is an fcntl lock: the kernel releases it when the holder dies, however it
dies, so a crash never leaves a stale lock behind.

Storage that cannot hold a lock file (a read-only remount of the state directory, a full
disk) is not a reason to stop the box: the controller then runs without the guard, and says
so; the state store reports the storage fault itself."""

from __future__ import annotations

import fcntl
import logging
import os
from pathlib import Path

from guidelube.errors import GuidelubeError

log = logging.getLogger(__name__)


class AlreadyRunning(GuidelubeError):
    """Another controller holds this state directory's lock."""


class InstanceLock:
    """The held lock; `release()` (idempotent) or process exit frees it."""

    def __init__(self, path: Path, fd: int | None) -> None:
        self.path = path
        self._fd = fd

    @property
    def held(self) -> bool:
        return self._fd is not None

    def release(self) -> None:
        fd, self._fd = self._fd, None
        if fd is not None:
            os.close(fd)


def lock_path(db: Path) -> Path:
    return db.with_name(db.name + ".lock")


def acquire(db: Path) -> InstanceLock:
    """Lock the state database's directory for this process; AlreadyRunning if another
    process holds it. An unwritable place gives an unheld lock and a warning."""
    path = lock_path(db)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
    except OSError as exc:
        log.warning("no single-instance lock (%s: %s): make sure only one guidelube run "
                    "uses %s", path, exc.strerror or exc, db)
        return InstanceLock(path, None)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = _read_pid(fd)
        os.close(fd)
        raise AlreadyRunning(
            f"another guidelube run{f' (pid {holder})' if holder else ''} is using {db} "
            f"(lock {path}): stop it first (systemctl stop guidelube)") from None
    except OSError as exc:
        os.close(fd)
        log.warning("no single-instance lock (%s: %s)", path, exc.strerror or exc)
        return InstanceLock(path, None)
    try:
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
    except OSError:
        pass  # the lock holds without the pid in it
    return InstanceLock(path, fd)


def _read_pid(fd: int) -> int | None:
    try:
        text = os.pread(fd, 32, 0).decode("ascii", "replace").strip()
    except OSError:
        return None
    return int(text) if text.isdigit() else None
