"""A private PostgreSQL cluster for the fleet store's tests: initdb and pg_ctl from Debian's
packages (/usr/lib/postgresql/*/bin), in a fresh temp directory, on a free port, its Unix
socket in that directory. Never the system's cluster, never a fixed port.

initdb refuses to run as root and the tests do run as root on CI, so the cluster belongs to
the `postgres` user there (runuser); run as anyone else, it belongs to that user. The test
cluster trades durability for speed (fsync off): a test never survives a power cut anyway.
"""

from __future__ import annotations

import atexit
import contextlib
import glob
import os
import pwd
import shutil
import subprocess
import tempfile
import uuid
from pathlib import Path

from mqtt_helpers import free_port


def pg_bin_dir() -> Path | None:
    """The newest installed PostgreSQL's bin directory, or None when there is none."""
    found = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"),
                   key=lambda p: int(Path(p).parent.parent.name))
    return Path(found[-1]).parent if found else None


class PgCluster:
    """initdb + pg_ctl start in __init__'s directory; stop() removes it all. A context
    manager too. `url(db)` is a libpq URL over TCP on 127.0.0.1 (what a user gives)."""

    def __init__(self, *, durable: bool = False) -> None:
        bindir = pg_bin_dir()
        if bindir is None:
            raise RuntimeError("PostgreSQL is not installed (./scripts/test installs it)")
        self.bindir = bindir
        self.root = Path(tempfile.mkdtemp(prefix="guidelube-pg-"))
        self.data = self.root / "data"
        self.port = free_port()
        self.user = "postgres" if os.geteuid() == 0 else pwd.getpwuid(os.geteuid()).pw_name
        self.durable = durable
        self.started = False
        if os.geteuid() == 0:
            pw = pwd.getpwnam("postgres")
            os.chown(self.root, pw.pw_uid, pw.pw_gid)
        self._run("initdb", "-D", str(self.data), "-U", self.user, "-A", "trust",
                  "-E", "UTF8", "--locale=C", "--no-sync")
        self.start()
        atexit.register(self.stop)

    def _run(self, tool: str, *args: str) -> str:
        cmd = [str(self.bindir / tool), *args]
        if os.geteuid() == 0:
            cmd = ["runuser", "-u", "postgres", "--", *cmd]
        done = subprocess.run(cmd, capture_output=True, text=True, cwd=self.root, check=False)
        if done.returncode != 0:
            log = self.root / "server.log"
            tail = log.read_text()[-1500:] if log.exists() else ""
            raise RuntimeError(f"{tool} failed: {done.stderr.strip()[-1500:]}\n{tail}")
        return done.stdout

    def start(self) -> None:
        opts = (f"-p {self.port} -k {self.root} -c listen_addresses=127.0.0.1"
                " -c max_connections=60 -c shared_buffers=64MB")
        if not self.durable:
            opts += " -c fsync=off -c synchronous_commit=off -c full_page_writes=off"
        for _attempt in range(5):
            try:
                self._run("pg_ctl", "-D", str(self.data), "-l", str(self.root / "server.log"),
                          "-o", opts, "-w", "-t", "30", "start")
                self.started = True
                return
            except RuntimeError:
                if "could not bind" not in (self.root / "server.log").read_text():
                    raise
                # lost the race for the port to another suite: take another one
                old, self.port = self.port, free_port()
                opts = opts.replace(f"-p {old} ", f"-p {self.port} ")
        raise RuntimeError("PostgreSQL found no free port")

    def url(self, dbname: str = "postgres") -> str:
        return f"postgresql://{self.user}@127.0.0.1:{self.port}/{dbname}"

    def socket_url(self, dbname: str = "postgres") -> str:
        return f"postgresql:///{dbname}?host={self.root}&port={self.port}&user={self.user}"

    def create_database(self) -> str:
        """A fresh, empty database for one test; its name."""
        import psycopg

        name = f"t_{uuid.uuid4().hex[:12]}"
        with psycopg.connect(self.socket_url(), autocommit=True) as conn:
            conn.execute(f'CREATE DATABASE "{name}"')
        return name

    def drop_database(self, name: str) -> None:
        import psycopg

        with psycopg.connect(self.socket_url(), autocommit=True) as conn:
            conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')

    def stop(self) -> None:
        if self.started:
            self.started = False
            with contextlib.suppress(RuntimeError):
                self._run("pg_ctl", "-D", str(self.data), "-m", "immediate", "-w", "stop")
        shutil.rmtree(self.root, ignore_errors=True)

    def __enter__(self) -> PgCluster:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
