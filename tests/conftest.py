"""Shared fixtures: paths to the source's data, and a check that no test leaks threads
(daemon or not), open files or sockets, or child processes (pymodbus system_health_check,
zigpy verify_cleanup style). The check costs a test little unless it left something: the
garbage collector runs only when the first look finds a leak, and /proc is scanned for
children only after a process was started (an audit hook counts the starts)."""

from __future__ import annotations

import gc
import os
import sys
import threading
import time
from pathlib import Path

import pytest
from hypothesis import settings

# scripts/property-seeds: each seed's draw alone, without the examples saved by earlier runs
settings.register_profile("no-database", database=None)

REPO = Path(__file__).resolve().parent.parent
SOURCE_DATA = REPO / "tools" / "guidelube_tools" / "sim" / "data"
LEAK_GRACE_S = 2.0  # what a test closed may take this long to finish (a thread's join)


@pytest.fixture(scope="session")
def source_data() -> Path:
    if not SOURCE_DATA.is_dir():
        pytest.fail(f"the source's data is not at {SOURCE_DATA}")
    return SOURCE_DATA


def _fds() -> dict[str, str]:
    """This process's open file descriptors: fd -> what it is (a path, socket:[n], pipe:[n])."""
    out = {}
    for fd in os.listdir("/proc/self/fd"):
        try:
            out[fd] = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:  # closed while listing (the listing's own fd among them)
            continue
    return out


# Process starts seen by this interpreter (PEP 578 audit events): subprocess, asyncio's
# subprocesses, os.fork/forkpty/posix_spawn/spawn*/system/exec*. No start since the last
# scan of /proc means no new child, so the scan (tens of ms on a busy machine) is skipped.
SPAWN_EVENTS = frozenset({"subprocess.Popen", "os.fork", "os.forkpty", "os.posix_spawn",
                          "os.spawn", "os.system", "os.exec"})
_spawns = [0]


def _count_spawns(event: str, args: tuple[object, ...]) -> None:
    if event in SPAWN_EVENTS:
        _spawns[0] += 1


sys.addaudithook(_count_spawns)
_children_seen: dict[str, object] = {"spawns": -1, "children": {}}


def _children_now(fresh: bool = False) -> dict[int, str]:
    """_children(), from the last scan when no process was started since (a child that
    exited meanwhile may still be listed: it is then only in a before-set, never reported);
    `fresh` scans anyway (waiting for a child listed to go)."""
    if fresh or _children_seen["spawns"] != _spawns[0]:
        spawns = _spawns[0]
        _children_seen["children"] = _children()
        _children_seen["spawns"] = spawns
    return dict(_children_seen["children"])  # type: ignore[call-overload]


def _children() -> dict[int, str]:
    """Live child processes of this process: pid -> command line (zombies are reaped by
    the next subprocess call and are not counted)."""
    me = os.getpid()
    out = {}
    for pid in os.listdir("/proc"):
        if not pid.isdigit():
            continue
        try:
            with open(f"/proc/{pid}/stat", "rb") as f:
                stat = f.read().decode(errors="replace")
            fields = stat[stat.rindex(")") + 2:].split()
            if int(fields[1]) != me or fields[0] == "Z":
                continue
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                out[int(pid)] = f.read().replace(b"\0", b" ").decode(errors="replace")[:120]
        except (OSError, ValueError, IndexError):
            continue
    return out


def _inet_socket_inodes() -> set[str]:
    inodes = set()
    for table in ("tcp", "tcp6", "udp", "udp6"):
        try:
            lines = Path(f"/proc/net/{table}").read_text().splitlines()[1:]
        except OSError:
            continue
        inodes.update(line.split()[9] for line in lines if len(line.split()) > 9)
    return inodes


# library data a library opens once and keeps (matplotlib's font cache) is not a test's
LIBRARY_DIRS = tuple({sys.prefix, sys.base_prefix})


def _leaked_fds(before: dict[str, str]) -> list[str]:
    """New open files, pipes and TCP/UDP sockets. Not counted: /dev/* (urandom, null, pts),
    anon inodes (a selector's epoll), files under the interpreter's prefix (a library's
    cached data), and Unix socket pairs (the wake-up pairs paho and asyncio keep with an
    object a test may still hold); a Modbus or MQTT connection left open is TCP."""
    now = _fds()
    inet = None
    out = []
    for fd, target in now.items():
        if before.get(fd) == target or target.startswith(("/dev/", "anon_inode:", "/proc/")):
            continue
        if target.startswith(LIBRARY_DIRS):
            continue
        if target.startswith("socket:["):
            inet = _inet_socket_inodes() if inet is None else inet
            if target[len("socket:["):-1] not in inet:
                continue
        out.append(target)
    return sorted(out)


@pytest.fixture(autouse=True)
def no_leaks(request: pytest.FixtureRequest):
    """Fail a test that leaves a thread (daemon or not), an open file or socket, or a child
    process behind. Runs after the test's own fixtures are torn down; a leaked child is
    killed so that it cannot disturb the next tests."""
    threads_before = set(threading.enumerate())
    fds_before = _fds()
    children_before = set(_children_now())
    yield
    # brokers and subscribers (tests/mqtt_helpers.py) a test left running: stopped here, so
    # that a fixture whose set-up failed after starting one does not leave it to the next
    helpers = sys.modules.get("mqtt_helpers")
    left = list(getattr(helpers, "RUNNING", ()))
    for thing in left:
        try:
            thing.stop()
        except Exception:  # already half gone: the leak is reported below anyway
            pass
    end = time.monotonic() + LEAK_GRACE_S
    first = True
    while True:
        if not first:
            # what only a cycle still holds (a dropped client with its socket) is closed by
            # a collection; a full one costs 0.3 s in a grown test process, so it runs only
            # when the first look found something
            gc.collect()
        threads = [t for t in threading.enumerate()
                   if t not in threads_before and t.is_alive()]
        fds = _leaked_fds(fds_before)
        children = {p: c for p, c in _children_now(fresh=not first).items()
                    if p not in children_before}
        if not (threads or fds or children) or time.monotonic() > end:
            break
        if not first:
            time.sleep(0.05)
        first = False
    for pid in children:
        try:
            os.kill(pid, 9)
            os.waitpid(pid, 0)
        except OSError:
            pass
    problems = []
    if left:
        problems.append(f"running {[type(t).__name__ for t in left]} (stopped now)")
    if threads:
        problems.append(f"threads {[t.name + (' (daemon)' if t.daemon else '') for t in threads]}")
    if fds:
        problems.append(f"open files {fds}")
    if children:
        problems.append(f"child processes {sorted(children.values())}")
    assert not problems, "test leaked " + "; ".join(problems)


@pytest.fixture(scope="session")
def pg_cluster():
    """A private PostgreSQL cluster for this test process (one per pytest-xdist worker),
    started on first use and removed at the end (tests/pg_helpers.py)."""
    from pg_helpers import PgCluster

    cluster = PgCluster()
    yield cluster
    cluster.stop()


@pytest.fixture()
def pg_url(pg_cluster):
    """A fresh empty database in the private cluster, dropped after the test: its URL."""
    name = pg_cluster.create_database()
    yield pg_cluster.url(name)
    pg_cluster.drop_database(name)
