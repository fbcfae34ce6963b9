"""What `guidelube run` logs at start and stop, read as an operator reads the journal:
`guidelube sim` and `guidelube run` as processes. Each I/O watchdog is one short line (not
a 500-character dict); a watchdog that ran out because the previous run stopped is
expected, said at INFO; every stop, a SIGTERM from systemd included, is one line."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import pytest
from controller_support import sim_controller_data, toml_dumps

pytest.importorskip("guidelube_tools.sim.server")


@pytest.mark.timeout(240)
def test_start_and_stop_log_one_readable_line_each(tmp_path):
    clock = ["--speed", "10", "--clock-origin", repr(time.time())]
    sim = subprocess.Popen([sys.executable, "-m", "guidelube.cli", "sim", "--port", "0",
                            *clock], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                           bufsize=1)
    try:
        assert sim.stdout is not None
        ready = sim.stdout.readline()
        sim.stdout.readline()
        port = int(ready.strip().rsplit(":", 1)[1])
        cfg = tmp_path / "lathe.toml"
        cfg.write_text(toml_dumps(sim_controller_data(tmp_path, port)))
        run = [sys.executable, "-m", "guidelube.cli", "run", "--config", str(cfg), *clock]
        first = subprocess.run([*run, "--duration", "20"], capture_output=True, text=True,
                               timeout=120)
        assert first.returncode == 0, first.stderr
        # 3 s of wall time is 30 s of machine time: past the 10 s watchdog, which runs out
        time.sleep(3.0)
        second = subprocess.Popen(run, stderr=subprocess.PIPE, text=True)
        time.sleep(6.0)
        second.send_signal(signal.SIGTERM)
        _, err = second.communicate(timeout=60)
        assert second.returncode == 0, err
    finally:
        sim.terminate()
        sim.wait(10)
    for log in (first.stderr, err):
        watchdog = [ln for ln in log.splitlines() if "I/O watchdog" in ln]
        assert len(watchdog) == 1 and len(watchdog[0]) < 200, watchdog
        assert "{" not in watchdog[0] and watchdog[0].startswith("INFO ")
    assert "I/O watchdog pump (wago-750-352-lube): armed, timeout 10 s set" in first.stderr
    assert "armed, had run out after the last stop (expected), cleared, timeout 10 s" in err
    assert "WARNING" not in err and "WARNING" not in first.stderr, err
    assert "stopped (close): relay off first" in first.stderr
    stops = [ln for ln in err.splitlines() if "stopped (SIGTERM)" in ln]
    assert len(stops) == 1 and stops[0].startswith("INFO "), err
