"""Issue 21's promises attacked cold, with faults the issue did not name, as processes:
`guidelube sim` and `guidelube run` on one scaled clock, Modbus over loopback
(tests/safety_process_support.py). Each test is one fault and the promise it must keep."""

from __future__ import annotations

import time

import pytest
from safety_process_support import Run, Sim, wait_for, wait_machine, write_config

pytest.importorskip("guidelube_tools.sim.server")


@pytest.fixture
def origin() -> float:
    return time.time()


def test_a_state_file_deleted_while_running_drives_the_alarm_output(tmp_path, origin):
    """The state database unlinked under a running controller (a cleanup script, an
    operator): SQLite keeps writing to the deleted file, so every cycle recorded from then
    on is lost at the next restart. That is storage the box can no longer trust: it must say
    so (`storage_error` on the alarm output) within a few polls, not record into a void."""
    db = tmp_path / "state.db"
    sim = Sim(origin)
    run = None
    try:
        cfg = write_config(tmp_path, sim.port, control={"ordinary_on_s": 10.0,
                                                        "ordinary_off_s": 60.0})
        run = Run(cfg, origin)
        wait_for(sim, lambda s: s["pump_starts"] >= 1, machine_s=600.0, run=run)
        st = wait_machine(sim, 5.0)
        assert st["values"]["alarm_output"] is False, "an alarm before the fault"
        for p in (db, db.with_name("state.db-wal"), db.with_name("state.db-shm")):
            p.unlink(missing_ok=True)
        st = wait_for(sim, lambda s: s["values"]["alarm_output"], machine_s=30.0, run=run)
        assert run.proc.poll() is None, "the controller exited"
        rc, err = run.stop()
    finally:
        if run is not None:
            run.stop()
        sim.stop()
    assert rc == 0, err[-2000:]
    assert "Traceback" not in err
    assert "storage_error" in err, err[-2000:]
