"""What the journal and a second start see: every fatal line of a command at priority err
under $JOURNAL_STREAM, alarms raised and cleared once each as journal lines, and one
controller per state directory (a second `guidelube run` refuses before it touches any
module)."""

from __future__ import annotations

import logging
import os
import socket
import subprocess
import sys
from pathlib import Path

from controller_support import sim_controller_data, toml_dumps
from guidelube import instance
from guidelube.state import StateStore

GUIDELUBE = [sys.executable, "-m", "guidelube.cli"]


def _journal_run(args: list[str], tmp_path: Path) -> tuple[int, str]:
    """Run a command with stderr a file that $JOURNAL_STREAM names, as systemd does."""
    err = tmp_path / "stderr"
    with err.open("w") as f:
        st = os.fstat(f.fileno())
        env = dict(os.environ, JOURNAL_STREAM=f"{st.st_dev}:{st.st_ino}")
        r = subprocess.run(GUIDELUBE + args, stderr=f, stdout=subprocess.DEVNULL, env=env,
                           timeout=60, cwd=tmp_path)
    return r.returncode, err.read_text()


def test_an_unreadable_config_makes_run_print_its_reason_at_priority_err(tmp_path: Path) -> None:
    cfg = tmp_path / "box.toml"
    cfg.write_text("[machine\n")
    rc, err = _journal_run(["run", "--config", str(cfg)], tmp_path)
    assert rc == 2
    lines = err.splitlines()
    assert lines and all(line.startswith("<3>") for line in lines), err
    assert "box.toml" in err


def test_usage_errors_and_every_commands_fatal_line_are_at_priority_err(tmp_path: Path) -> None:
    rc, err = _journal_run(["run", "--no-such-option"], tmp_path)
    assert rc == 2 and err.startswith("<3>") and len(err.splitlines()) == 1, err
    rc, err = _journal_run(["decide", "--friction", "nan"], tmp_path)
    assert rc != 0 and err.startswith("<3>"), err
    # outside the journal the same line has no prefix
    r = subprocess.run(GUIDELUBE + ["run", "--config", str(tmp_path / "missing.toml")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and r.stderr.startswith("guidelube: "), r.stderr


def test_an_alarm_is_one_journal_line_when_raised_and_one_when_cleared(tmp_path: Path,
                                                                       caplog) -> None:
    store = StateStore(tmp_path / "s.db", reservoir_ml=1000.0, machine="m")
    try:
        with caplog.at_level(logging.INFO, logger="guidelube.state"):
            for _ in range(3):
                store.raise_alarm("pressure_not_reached", "no pressure within 10 s", 1.0)
            for _ in range(2):
                store.clear_alarm("pressure_not_reached", 2.0)
    finally:
        store.close()
    lines = [(r.levelno, r.getMessage()) for r in caplog.records if "alarm" in r.getMessage()]
    assert lines == [
        (logging.ERROR, "alarm raised: pressure_not_reached: no pressure within 10 s"),
        (logging.INFO, "alarm cleared: pressure_not_reached"),
    ]


def test_a_second_run_refuses_before_it_touches_any_module(tmp_path: Path) -> None:
    listener = socket.socket()
    listener.bind(("127.0.0.1", 0))
    listener.listen(8)
    listener.settimeout(0.0)
    port = listener.getsockname()[1]
    data = sim_controller_data(tmp_path, port)
    cfg = tmp_path / "box.toml"
    cfg.write_text(toml_dumps(data))
    held = instance.acquire(Path(data["state"]["db_path"]))  # the running service
    try:
        assert held.held
        r = subprocess.run(GUIDELUBE + ["run", "--config", str(cfg), "--duration", "1"],
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 2, r.stderr
        last = r.stderr.strip().splitlines()[-1]
        assert "another guidelube run" in last and f"pid {os.getpid()}" in last, r.stderr
        try:
            conn, _ = listener.accept()
        except BlockingIOError:
            conn = None
        assert conn is None, "the second run connected to the I/O module"
    finally:
        held.release()
        listener.close()
    # the lock is free again: a new holder gets it
    again = instance.acquire(Path(data["state"]["db_path"]))
    assert again.held
    again.release()


def test_an_unwritable_lock_place_is_not_fatal(tmp_path: Path, caplog) -> None:
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        if os.access(ro, os.W_OK):  # root ignores the mode: a file where the dir should be
            target = tmp_path / "file"
            target.write_text("x")
            db = target / "state.db"
        else:
            db = ro / "state.db"
        with caplog.at_level(logging.WARNING):
            lock = instance.acquire(db)
        assert not lock.held
        assert "no single-instance lock" in caplog.text
    finally:
        ro.chmod(0o700)
