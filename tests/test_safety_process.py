"""Issue 21 as processes: `guidelube sim` and `guidelube run` on one scaled clock, Modbus
over loopback (tests/safety_process_support.py). Each test is one of the issue's findings,
reproduced as the user met it, and the rule that now holds for it."""

from __future__ import annotations

import random
import time

import pytest
from safety_process_support import Run, Sim, wait_for, write_config

pytest.importorskip("guidelube_tools.sim.server")


@pytest.fixture
def origin() -> float:
    return time.time()


@pytest.mark.parametrize("damage", ["garbage", "truncated"])
def test_run_on_a_damaged_state_file_keeps_running_on_the_timer_with_the_alarm_on(
        tmp_path, origin, damage):
    """Finding 2: `run` exited 2 on a state file it could not open, for ever under
    Restart=always. Now: the damaged file is moved aside (kept), the controller runs on an
    in-memory state, lubricates on the maker's timer and holds the alarm output ON."""
    db = tmp_path / "state.db"
    if damage == "garbage":
        db.write_bytes(random.Random(21).randbytes(48 * 1024))
    else:
        from guidelube.state import StateStore

        s = StateStore(db)
        for k in range(300):
            s.raise_alarm(f"a{k}", "x" * 200, float(k))
        s.conn.execute("PRAGMA wal_checkpoint(TRUNCATE)")
        s.close()
        with db.open("r+b") as f:
            f.truncate(db.stat().st_size // 2)
    original = db.read_bytes()
    sim = Sim(origin)
    run = None
    try:
        cfg = write_config(tmp_path, sim.port, control={"ordinary_on_s": 10.0,
                                                        "ordinary_off_s": 60.0})
        run = Run(cfg, origin)
        # the alarm output comes on at the first polls, the pump runs on the timer
        st = wait_for(sim, lambda s: s["values"]["alarm_output"], machine_s=600.0, run=run)
        st = wait_for(sim, lambda s: s["pump_starts"] >= 2, machine_s=200.0, run=run)
        assert st["values"]["alarm_output"] is True
        assert st["pump_on_time_s"] >= 8.0  # one timer phase of 10 s (jitter of the x20 clock)
        assert run.proc.poll() is None, "the controller exited"
        rc, err = run.stop()
    finally:
        if run is not None:
            run.stop()
        sim.stop()
    assert rc == 0, err[-2000:]
    assert "Traceback" not in err
    assert "storage_error" in err or "in-memory state" in err, err[-2000:]
    aside = [p for p in tmp_path.glob("state.db.damaged-*")
             if not p.name.endswith(("-wal", "-shm"))]
    assert len(aside) == 1 and aside[0].read_bytes() == original
