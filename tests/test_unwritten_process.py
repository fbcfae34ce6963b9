"""A stop while the state disk is full (attack finding F4): `guidelube run` as a process on
the simulator, whose state database's writes fail as SQLite fails on a full disk (SQLITE_FULL)
once a trigger file exists. The stop cannot write what it keeps in memory: it exits 1 and
logs each unwritten change as one JSON line; the next start raises `records_lost`."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import textwrap
import time

from safety_process_support import SPEED, Sim, db_rows, wait_for, write_config

# `guidelube run` whose store fails every transaction while FULL exists (the whole process:
# the controller's store; the MQTT link is not configured)
RUN_ON_A_FILLING_DISK = textwrap.dedent("""
    import sqlite3, sys
    from contextlib import contextmanager
    from pathlib import Path
    from guidelube.state.store import StateStore

    FULL = Path(sys.argv[1])
    real = StateStore.transaction

    def transaction(self):
        if FULL.exists():
            @contextmanager
            def failing():
                raise sqlite3.OperationalError("database or disk is full")
                yield
            return failing()
        return real(self)

    StateStore.transaction = transaction
    from guidelube.cli import main
    sys.exit(main(sys.argv[2:]))
""")


def _start(full, cfg, origin):
    return subprocess.Popen(
        [sys.executable, "-c", RUN_ON_A_FILLING_DISK, str(full), "run", "--config", str(cfg),
         "--speed", str(SPEED), "--clock-origin", repr(origin)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _stop(proc):
    proc.send_signal(signal.SIGTERM)
    try:
        _, err = proc.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
        _, err = proc.communicate()
    return proc.returncode, err


def test_a_stop_that_cannot_write_its_kept_changes_exits_1_logs_them_and_the_next_start_knows(
        tmp_path):
    origin = time.time()
    sim = Sim(origin)
    full = tmp_path / "FULL"
    db = tmp_path / "state.db"
    proc = None
    try:
        cfg = write_config(tmp_path, sim.port, controller={"poll_period_s": 1.0,
                                                           "mode": "ordinary"},
                           control={"ordinary_on_s": 10.0, "ordinary_off_s": 10.0},
                           pump={"min_off_s": 5.0})
        proc = _start(full, cfg, origin)
        t0 = wait_for(sim, lambda s: s["values"]["pump_relay"], machine_s=300)["time"]
        wait_for(sim, lambda s: s["time"] - t0 >= 4, machine_s=60)
        full.touch()  # the disk fills 4 s into phase 1: its end, phase 2's start kept
        t2 = wait_for(sim, lambda s: s["pump_starts"] >= 2 and s["values"]["pump_relay"],
                      machine_s=120)["time"]
        wait_for(sim, lambda s: s["time"] - t2 >= 3, machine_s=60)
        rc, err = _stop(proc)  # SIGTERM while still full
        proc = None
        lines = err.splitlines()
        unwritten = [json.loads(line.split(": ", 1)[1]) for line in lines
                     if line.startswith("ERROR") and ': {"unwritten": ' in line]
        assert rc == 1, err[-3000:]
        ended = [u for u in unwritten if u["unwritten"] == "end_cycle"]
        begun = [u for u in unwritten if u["unwritten"] == "begin_cycle"]
        assert [u["end"]["cycle_no"] for u in ended] == [1, 2], unwritten
        assert ended[0]["end"]["status"] == "completed"
        assert ended[0]["end"]["on_s"] >= 9.0  # phase 1 ran its full 10 s
        assert ended[0]["event"]["cycle_no"] == 1 and "on_s" in ended[0]["event"]
        assert [u["cycle_no"] for u in begun] == [2], unwritten
        assert any("could not be written" in line and "records_lost" in line
                   for line in lines if line.startswith("ERROR")), err[-3000:]
        full.unlink()  # space again; the controller restarted
        proc = _start(full, cfg, origin)
        wait_for(sim, lambda s: db_rows(db, "SELECT 1 FROM alarms WHERE code = 'records_lost'"),
                 machine_s=60)
        rc2, err2 = _stop(proc)
        proc = None
        assert rc2 == 0, err2[-3000:]
        (message, details), = db_rows(
            db, "SELECT message, details FROM alarms WHERE code = 'records_lost'")
        lost = json.loads(details)
        assert lost["cycles"] == [1, 2], lost
        assert "journal" in message and "cycles 1, 2" in message, message
        # recorded: the marker is blanked (its room kept), a later start raises nothing
        assert not (tmp_path / "state.db.unwritten").read_bytes().strip()
        # and does not clear it as a cause gone: it waits for an acknowledgement (a second
        # cold attack: the next ordinary restart cleared it within 30 s)
        proc = _start(full, cfg, origin)
        t3 = sim.state()["time"]
        wait_for(sim, lambda s: s["time"] - t3 >= 30, machine_s=60)
        rc3, err3 = _stop(proc)
        proc = None
        assert rc3 == 0, err3[-3000:]
        assert db_rows(db, "SELECT cleared_at FROM alarms WHERE code = 'records_lost'") \
            == [(None,)]
    finally:
        if proc is not None:
            proc.kill()
            proc.communicate()
        sim.stop()


def test_a_marker_rewritten_to_another_size_still_raises_records_lost(tmp_path):
    # a second cold attack: the marker's JSON without its padding (an editor, jq, cp) or
    # garbage was blanked at the store's open before it was read: no records_lost
    from guidelube.state import StateStore, unwritten

    db = tmp_path / "state.db"
    StateStore(db, machine="m1").close()
    marker = unwritten.marker_path(db)
    for text in (b'{"changes": 7, "cycles": [1, 2]}', b"\x00garbage\xff" * 10):
        marker.write_bytes(text)
        StateStore(db, machine="m1").close()  # the open reserves the marker's room
        got = unwritten.read_marker(db)
        assert got is not None, text
        unwritten.clear_marker(db)
        assert unwritten.read_marker(db) is None
        assert marker.stat().st_size == unwritten.MARKER_BYTES
