"""Under systemd: every log line carries its journald priority (`<N>`, sd-daemon(3)) when
stderr is the journal stream, a repeated line is written once and then summarised, the
watchdog is fed from its own timer whatever the poll period (and stops when a tick stalls),
and STATUS= follows the mode and the active alarms."""

from __future__ import annotations

import io
import logging
import os
import re
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from controller_support import sim_controller_data, toml_dumps
from guidelube.controller.sdnotify import SdNotifier
from guidelube.logsetup import JournalFormatter, SummarisingHandler, configure_logging
from mqtt_helpers import free_port


class FakeClock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


class ListHandler(logging.Handler):
    def __init__(self) -> None:
        super().__init__()
        self.lines: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.lines.append(self.format(record))


def _logger(handler: logging.Handler) -> logging.Logger:
    log = logging.getLogger(f"test.journald.{id(handler)}")
    log.propagate = False
    log.handlers = [handler]
    log.setLevel(logging.DEBUG)
    return log


def test_journal_formatter_prefixes_every_line_with_the_syslog_priority() -> None:
    out = ListHandler()
    out.setFormatter(JournalFormatter("%(levelname)s %(name)s: %(message)s"))
    log = _logger(out)
    log.critical("c")
    log.error("e")
    log.warning("w")
    log.info("i")
    log.debug("d")
    try:
        raise ValueError("boom")
    except ValueError:
        log.exception("failed")
    assert [line[:3] for line in out.lines[:5]] == ["<2>", "<3>", "<4>", "<6>", "<7>"]
    traceback_lines = out.lines[5].splitlines()
    assert len(traceback_lines) > 3  # journald takes each line as its own entry
    assert all(line.startswith("<3>") for line in traceback_lines)


def test_configure_logging_prefixes_only_when_stderr_is_the_journal_stream(
    tmp_path: Path,
) -> None:
    path = tmp_path / "stderr"
    with path.open("w") as stream:
        st = os.fstat(stream.fileno())
        journal = {"JOURNAL_STREAM": f"{st.st_dev}:{st.st_ino}"}
        root = logging.getLogger()
        saved = root.handlers[:], root.level
        try:
            configure_logging(logging.INFO, stream=stream, environ=journal)
            logging.getLogger("guidelube.t").error("to the journal")
            configure_logging(logging.INFO, stream=stream, environ={"JOURNAL_STREAM": "1:2"})
            logging.getLogger("guidelube.t").error("not the journal's stream")
            configure_logging(logging.INFO, stream=stream, environ={})
            logging.getLogger("guidelube.t").warning("no journal")
        finally:
            for h in root.handlers[:]:
                root.removeHandler(h)
            root.handlers[:], root.level = saved
    assert path.read_text().splitlines() == [
        "<3>ERROR guidelube.t: to the journal",
        "ERROR guidelube.t: not the journal's stream",
        "WARNING guidelube.t: no journal",
    ]


def test_a_repeated_error_is_logged_once_then_summarised_per_window() -> None:
    clock = FakeClock()
    out = ListHandler()
    out.setFormatter(logging.Formatter("%(levelname)s %(message)s"))
    handler = SummarisingHandler(out, window_s=60.0, clock=clock)
    log = _logger(handler)
    for _ in range(40 * 59):  # a dead bus: 40 lines a second for a minute
        log.error("bus %s: cannot connect", "cabinet")
        clock.t += 1 / 40
    log.warning("a different line passes")
    assert out.lines == ["ERROR bus cabinet: cannot connect", "WARNING a different line passes"]
    for _ in range(80):  # into the second minute: one summary counting the repeats
        log.error("bus %s: cannot connect", "cabinet")
        clock.t += 1 / 40
    assert out.lines[2] == "ERROR bus cabinet: cannot connect (repeated 2400 times in 60 s)"
    assert len(out.lines) == 3
    # it stops repeating: after a quiet window the timer writes the last summary
    clock.t += 61
    handler.flush_due()
    assert out.lines[3] == "ERROR bus cabinet: cannot connect (repeated 39 times in 62 s)"
    # and the line is news again the next time it comes
    log.error("bus %s: cannot connect", "cabinet")
    assert out.lines[4] == "ERROR bus cabinet: cannot connect"
    handler.close()
    assert len(out.lines) == 5  # nothing pending: no empty summary at close


def test_summaries_pending_at_close_are_written_and_keys_are_bounded() -> None:
    clock = FakeClock()
    out = ListHandler()
    handler = SummarisingHandler(out, window_s=60.0, max_keys=3, clock=clock)
    log = _logger(handler)
    for i in range(5):
        log.error("line %d", i)
        log.error("line %d", i)
    assert out.lines[:2] == ["line 0", "line 1"]
    # the oldest key is evicted (its repeat summarised) to make room
    assert "line 0 (repeated 1 times in 0 s)" in out.lines
    handler.close()
    assert sum("repeated" in line for line in out.lines) == 5


def test_watchdog_heartbeat_stops_only_when_a_tick_stalls() -> None:
    clock = FakeClock()
    n = SdNotifier({"NOTIFY_SOCKET": "/nonexistent/notify", "WATCHDOG_USEC": "10000000"},
                   clock=clock)
    assert n.watchdog_interval_s == 10.0 and n.stall_after_s == 5.0
    assert n.loop_alive()  # between ticks (sleeping for the poll period) the loop is alive
    n.tick_started()
    clock.t += 4.9
    assert n.loop_alive()
    clock.t += 0.2
    assert not n.loop_alive() and not n.heartbeat()  # stalled: systemd will restart us
    n.tick_done()
    assert n.loop_alive()


def test_watchdog_pid_of_another_process_disables_the_heartbeat() -> None:
    n = SdNotifier({"NOTIFY_SOCKET": "/x", "WATCHDOG_USEC": "10000000",
                    "WATCHDOG_PID": str(os.getpid() + 1)})
    assert n.watchdog_interval_s is None and not n.heartbeat()


def test_status_is_sent_only_when_it_changes_and_at_most_once_a_second(tmp_path: Path) -> None:
    path = str(tmp_path / "notify.sock")
    server = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    server.bind(path)
    server.settimeout(2)
    clock = FakeClock()
    try:
        n = SdNotifier({"NOTIFY_SOCKET": path}, clock=clock)
        n.ready("smart")
        assert server.recv(200) == b"READY=1\nSTATUS=smart"
        assert not n.status("smart")
        assert n.status("smart (lubricating ordinary); alarms: sensor_fault")
        assert server.recv(200) == b"STATUS=smart (lubricating ordinary); alarms: sensor_fault"
        clock.t += 0.2
        assert not n.status("smart; no alarms")  # a flicker within the second waits
        clock.t += 1.0
        assert n.status("smart; no alarms")  # the loop's next call sends the latest
        assert server.recv(200) == b"STATUS=smart; no alarms"
        n.close()
    finally:
        server.close()


def _datagrams(sock: socket.socket, proc: subprocess.Popen[bytes], until, timeout_s: float):
    got: list[str] = []
    end = time.monotonic() + timeout_s
    while time.monotonic() < end and not until(got):
        if proc.poll() is not None:
            break
        try:
            got.append(sock.recv(4096).decode())
        except TimeoutError:
            continue
    return got


@pytest.mark.timeout(60)
def test_run_under_systemd_dead_bus_journal_priorities_watchdog_and_status(
    tmp_path: Path,
) -> None:
    # a bus nobody answers on, a poll period (20 s) far beyond the watchdog's interval: the
    # heartbeat used to come once per tick, so systemd would have killed the box
    # (the relay module's watchdog must cover three such polls and stay within [pump]
    # max_on_s, or run refuses the config)
    data = sim_controller_data(tmp_path, free_port(), controller={"poll_period_s": 20.0},
                               io={"devices": {"pump": {"watchdog_timeout_s": 60.0}}})
    cfg = tmp_path / "box.toml"
    cfg.write_text(toml_dumps(data))
    notify = str(tmp_path / "notify.sock")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(notify)
    sock.settimeout(0.1)
    stderr_path = tmp_path / "stderr"
    with stderr_path.open("w") as stderr:
        st = os.fstat(stderr.fileno())
        env = dict(os.environ, NOTIFY_SOCKET=notify, WATCHDOG_USEC="400000",
                   JOURNAL_STREAM=f"{st.st_dev}:{st.st_ino}")
        proc = subprocess.Popen([sys.executable, "-m", "guidelube.cli", "run", "--config",
                                 str(cfg)], stdout=subprocess.DEVNULL, stderr=stderr, env=env)
        try:
            got = _datagrams(sock, proc, lambda g: sum(m == "WATCHDOG=1" for m in g) >= 6,
                             timeout_s=30)
        finally:
            proc.kill()  # the relay here is no one's: no need for the shutdown path
            proc.wait(timeout=20)
            sock.close()
    ready = [m for m in got if m.startswith("READY=1")]
    assert ready and "STATUS=" in ready[0]
    assert sum(m == "WATCHDOG=1" for m in got) >= 6, got  # within one 20 s tick
    lines = stderr_path.read_text().splitlines()
    assert lines, "nothing logged"
    assert all(re.match(r"<[0-7]>", line) for line in lines), lines
    assert any(line.startswith("<3>") for line in lines)  # journalctl -p err shows them
    texts = [line for line in lines if "repeated" not in line]
    assert len(texts) == len(set(texts)), "a line repeated instead of being summarised"


def test_plain_lines_without_the_journal(tmp_path: Path) -> None:
    stream = io.StringIO()
    root = logging.getLogger()
    saved = root.handlers[:], root.level
    try:
        configure_logging(logging.INFO, stream=stream, environ={"JOURNAL_STREAM": "0:0"})
        logging.getLogger("guidelube.x").info("hello")
    finally:
        for h in root.handlers[:]:
            root.removeHandler(h)
        root.handlers[:], root.level = saved
    assert stream.getvalue() == "INFO guidelube.x: hello\n"
