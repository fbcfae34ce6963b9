"""Cutting conditions from the CNC: the bridge (`guidelube cnc`) against an OPC 40502 server
and an MTConnect agent of the tests' own (cnc_servers.py), as processes on loopback, and the
controller deciding with what the bridge read ([cutting] source = "cnc").

The pure parts first (units, the link file's judgement, the feed per revolution, hostile
XML), then the bridge as a process against each server: what `--check` lists and refuses,
the CNC going away, a stalled session, a unit changed at the server, a program change, a
multi-spindle machine; then the whole box: `guidelube run` on the simulator with the bridge
beside it decides with S and f from the CNC, records where each condition came from, and
falls back, announced, when the CNC server stops."""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
from guidelube.cnc import link
from guidelube.cnc.bridge import Sample, SourceError, document
from guidelube.cnc.units import FEED, SPEED, UnitRefused, convert

GUIDELUBE = [sys.executable, "-m", "guidelube.cli"]


def test_units_are_converted_from_what_the_server_declares_and_unknown_ones_refused() -> None:
    assert convert(10.0, "MILLIMETER/SECOND", FEED, "feed") == pytest.approx(600.0)
    assert convert(625.0, "1/min", SPEED, "speed") == pytest.approx(625.0)
    assert convert(625.0, "REVOLUTION/MINUTE", SPEED, "speed") == pytest.approx(625.0)
    with pytest.raises(UnitRefused, match="furlong"):
        convert(1.0, "furlong/fortnight", FEED, "feed")


def test_the_feed_per_revolution_is_the_feedrate_over_the_same_samples_speed() -> None:
    doc = document(Sample(speed_rpm=625.0, feed_mm_min=125.0, program="O1"), {"O1": 1.5}, 1.0)
    assert doc["ok"] and doc["feed_mm_rev"] == pytest.approx(0.2) and doc["doc_mm"] == 1.5
    per_rev = document(Sample(speed_rpm=625.0, feed_mm_min=125.0, feed_mm_rev=0.25), {}, 1.0)
    assert per_rev["feed_mm_rev"] == pytest.approx(0.25) and per_rev["doc_mm"] is None
    stopped = document(Sample(speed_rpm=0.0, feed_mm_min=0.0), {}, 1.0)
    assert stopped["feed_mm_rev"] is None  # never a division by a stopped spindle


def test_the_controller_judges_the_link_file_never_keeping_old_values(tmp_path: Path) -> None:
    p = tmp_path / "cnc.json"
    assert "not running" in (link.read(p, 100.0, 5.0).problem or "")
    link.write(p, {"time": 100.0, "ok": True, "speed_rpm": 625.0, "feed_mm_rev": 0.2,
                   "program": "O1", "doc_mm": 1.5, "cutting": True})
    good = link.read(p, 102.0, 5.0)
    assert good.problem is None and good.speed_rpm == pytest.approx(625.0)
    stale = link.read(p, 106.0, 5.0)
    assert stale.speed_rpm is None and "stale" in (stale.problem or "")
    link.write(p, {"time": 100.0, "ok": False, "problem": "OPC UA: read failed"})
    assert link.read(p, 100.5, 5.0).speed_rpm is None
    p.write_text('{"time": ')
    assert "damaged" in (link.read(p, 100.0, 5.0).problem or "")
    link.write(p, {"time": 100.0, "ok": True, "speed_rpm": 0.0, "feed_mm_rev": None})
    assert link.read(p, 100.0, 5.0).spindle_stopped


def test_a_link_file_stamped_in_the_future_is_not_trusted_for_ever(tmp_path: Path) -> None:
    """A sample stamped ahead of the box's clock (the clock stepped back after the bridge
    wrote it, or a file the bridge did not write) had a negative age: fresh for ever, its
    speed and feed kept in force after the bridge died."""
    p = tmp_path / "cnc.json"
    link.write(p, {"time": 100.0 + 1e6, "ok": True, "speed_rpm": 625.0, "feed_mm_rev": 0.2,
                   "program": "O1", "doc_mm": 1.5, "cutting": True})
    for now in (100.0, 500.0, 100_000.0):
        view = link.read(p, now, 5.0)
        assert view.speed_rpm is None and "future" in (view.problem or ""), view
    # a clock a little behind the bridge's (within the staleness) is still read
    link.write(p, {"time": 103.0, "ok": True, "speed_rpm": 625.0, "feed_mm_rev": 0.2})
    assert link.read(p, 100.0, 5.0).speed_rpm == pytest.approx(625.0)


@pytest.mark.parametrize("kind", ["entity", "deep", "huge", "garbage"])
def test_hostile_mtconnect_documents_are_refused_in_one_line(kind: str) -> None:
    from cnc_servers import hostile_doc
    from guidelube.cnc.mtconnect import parse

    with pytest.raises(SourceError) as exc:
        parse(hostile_doc(kind), "current")
    assert "\n" not in str(exc.value) and len(str(exc.value)) < 250


# -- the bridge as a process ----------------------------------------------------------
pytest.importorskip("defusedxml")


def _config(tmp: Path, protocol: str, endpoint: str, **cnc: Any) -> Path:
    from controller_support import toml_dumps

    key = "endpoint" if protocol == "opcua" else "url"
    data = {"state": {"db_path": str(tmp / "state.db")},
            "cnc": {"protocol": protocol, key: endpoint, "sample_s": 0.2, "timeout_s": 2.0,
                    "programs": {"O1234": 1.5, "O5678": 0.5}, **cnc}}
    path = tmp / f"{protocol}.toml"
    path.write_text(toml_dumps(data))
    return path


def _wait_link(path: Path, predicate: Any, timeout_s: float = 120.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    doc: dict[str, Any] = {}
    while time.monotonic() < deadline:
        try:
            doc = json.loads(path.read_text())
            if predicate(doc):
                return doc
        except (OSError, ValueError):
            pass
        time.sleep(0.1)
    raise AssertionError(f"link file never matched; last: {doc}")


def _bridge(cfg: Path, tmp: Path, *extra: str) -> subprocess.Popen[bytes]:
    log = (tmp / "bridge.log").open("w")
    return subprocess.Popen(GUIDELUBE + ["cnc", "--config", str(cfg), *extra], stdout=log,
                            stderr=subprocess.STDOUT)


def _stop(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)


@pytest.mark.timeout(600)
def test_mtconnect_bridge_reads_the_agent_and_refuses_what_it_cannot_trust(
        tmp_path: Path) -> None:
    from cnc_servers import ServerProcess

    agent = ServerProcess("mtconnect", tmp_path)
    cfg = _config(tmp_path, "mtconnect", agent.endpoint)
    out = tmp_path / "cnc.json"
    try:
        r = subprocess.run(GUIDELUBE + ["cnc", "--config", str(cfg), "--check"],
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stderr
        assert "ROTARY_VELOCITY/ACTUAL [REVOLUTION/MINUTE]" in r.stdout
        assert "feed_mm_rev: 0.2" in r.stdout and "doc_mm: 1.5" in r.stdout
        bridge = _bridge(cfg, tmp_path)
        try:
            doc = _wait_link(out, lambda d: d.get("ok"))
            assert doc["speed_rpm"] == pytest.approx(625.0)
            assert doc["feed_mm_rev"] == pytest.approx(0.2)
            assert doc["program"] == "O1234" and doc["doc_mm"] == 1.5 and doc["cutting"]
            # a program change mid-run: the DOC of the new program
            agent.set(program="O5678", feed=100.0)
            doc = _wait_link(out, lambda d: d.get("program") == "O5678")
            assert doc["doc_mm"] == 0.5 and doc["feed_mm_rev"] == pytest.approx(0.16)
            # hostile documents: refused, unknown, the bridge keeps running
            agent.set(hostile="entity")
            doc = _wait_link(out, lambda d: d.get("ok") is False)
            assert "refused" in doc["problem"] or "DTD" in doc["problem"]
            agent.set(hostile=None)
            _wait_link(out, lambda d: d.get("ok") is True)
            # a second spindle: never the first match
            agent.set(spindles=["S1", "S2"], instance=2)
            doc = _wait_link(out, lambda d: d.get("ok") is False and "data_items" in
                             (d.get("problem") or ""))
            assert "S1speed" in doc["problem"] and "S2speed" in doc["problem"]
            agent.set(spindles=["S1"], instance=3)
            _wait_link(out, lambda d: d.get("ok") is True)
            # the agent gone: unknown at the next sample
            agent.stop()
            doc = _wait_link(out, lambda d: d.get("ok") is False)
            assert "MTConnect" in doc["problem"]
            assert bridge.poll() is None
        finally:
            _stop(bridge)
        # a stopped bridge leaves the conditions unknown at once
        assert json.loads(out.read_text())["problem"] == "CNC bridge stopped"
    finally:
        agent.stop()


pytest.importorskip("asyncua")


@pytest.mark.timeout(600)  # asyncua's server and client start take seconds of CPU each
def test_opcua_check_lists_what_it_found_and_names_what_is_missing(tmp_path: Path) -> None:
    from cnc_servers import ServerProcess

    server = ServerProcess("opcua", tmp_path)
    try:
        ok = subprocess.run(GUIDELUBE + ["cnc", "--config",
                                         str(_config(tmp_path, "opcua", server.endpoint)),
                                         "--check", "--json"],
                            capture_output=True, text=True, timeout=120)
        assert ok.returncode == 0, ok.stderr
        doc = json.loads(ok.stdout)
        assert "spindles: S1" in doc["found"] and "channels: Channel1" in doc["found"]
        assert any("[rpm]" in line for line in doc["found"])
        assert doc["values"]["speed_rpm"] == pytest.approx(625.0)
        bad = subprocess.run(GUIDELUBE + ["cnc", "--config",
                                          str(_config(tmp_path, "opcua", server.endpoint,
                                                      spindle="S9")), "--check"],
                             capture_output=True, text=True, timeout=120)
        assert bad.returncode != 0
        assert "S9" in bad.stderr and len(bad.stderr.strip().splitlines()) == 1, bad.stderr
    finally:
        server.stop()


@pytest.mark.timeout(120)
def test_a_bridge_whose_cnc_is_gone_stops_within_seconds_of_sigterm(tmp_path: Path) -> None:
    """Each failed OPC UA connect left its client's event-loop thread running: the process
    could not exit, and systemd (or a test) waited for its kill time-out."""
    from mqtt_helpers import free_port

    pytest.importorskip("asyncua")
    cfg = _config(tmp_path, "opcua", f"opc.tcp://127.0.0.1:{free_port()}", timeout_s=0.5,
                  sample_s=0.1)
    bridge = _bridge(cfg, tmp_path)
    try:
        out = link.default_path(tmp_path / "state.db")
        # several refused connects, each with its own client
        _wait_link(out, lambda d: "cannot connect" in (d.get("problem") or ""), timeout_s=60)
        time.sleep(1.0)
        bridge.terminate()
        t0 = time.monotonic()
        bridge.wait(timeout=60)
        assert time.monotonic() - t0 < 10.0
        assert bridge.returncode == 0
    finally:
        _stop(bridge)


def _cycles(db: Path) -> list[dict[str, Any]]:
    try:
        conn = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=5)
    except sqlite3.Error:
        return []
    try:
        rows = conn.execute("SELECT cycle_no, status, mode, inputs, reasons FROM cycles "
                            "ORDER BY cycle_no").fetchall()
    except sqlite3.Error:
        return []
    finally:
        conn.close()
    return [{"cycle_no": r[0], "status": r[1], "mode": r[2],
             "inputs": json.loads(r[3] or "{}"), "reasons": json.loads(r[4] or "[]")}
            for r in rows]


def _wait_cycle(db: Path, predicate: Any, timeout_s: float = 180.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for c in reversed(_cycles(db)):
            if predicate(c):
                return c
        time.sleep(0.3)
    raise AssertionError(f"no such cycle; last: {_cycles(db)[-3:]}")


@pytest.mark.timeout(900)
def test_the_controller_decides_with_the_cncs_speed_and_feed_and_falls_back_without(
        tmp_path: Path) -> None:
    pytest.importorskip("guidelube_tools.sim.server")
    from cnc_servers import ServerProcess
    from process_box import SPEED, ProcessBox

    server = ServerProcess("opcua", tmp_path)
    box = ProcessBox(tmp_path, cutting={"source": "cnc", "doc_mm": 1.0},
                     cnc={"protocol": "opcua", "endpoint": server.endpoint, "sample_s": 0.5,
                          "timeout_s": 2.0, "stale_after_s": 10.0,
                          "programs": {"O1234": 1.5}})
    bridge = subprocess.Popen(GUIDELUBE + ["cnc", "--config", str(box.config), "--speed",
                                           str(SPEED), "--clock-origin", repr(box.origin)],
                              stdout=(tmp_path / "bridge.log").open("w"),
                              stderr=subprocess.STDOUT)
    out = link.default_path(box.db)
    try:
        _wait_link(out, lambda d: d.get("ok") is True, timeout_s=240)
        box.start()
        c = _wait_cycle(box.db, lambda c: c["status"] != "pumping" and
                        (c["inputs"].get("sources") or {}).get("speed_rpm") == "cnc" and
                        c["inputs"]["conditions"].get("speed_rpm") is not None)
        cond, sources = c["inputs"]["conditions"], c["inputs"]["sources"]
        assert cond["speed_rpm"] == pytest.approx(625.0, abs=10)
        assert cond["feed_mm_rev"] == pytest.approx(0.20, abs=0.01)
        assert cond["doc_mm"] == pytest.approx(1.5)
        assert sources == {"speed_rpm": "cnc", "feed_mm_rev": "cnc", "doc_mm": "program O1234"}
        # a stalled session (the server process stopped): unknown within the timeout
        os.kill(server.proc.pid, signal.SIGSTOP)
        try:
            doc = _wait_link(out, lambda d: d.get("ok") is False, timeout_s=60)
            assert "OPC UA" in doc["problem"]
        finally:
            os.kill(server.proc.pid, signal.SIGCONT)
        _wait_link(out, lambda d: d.get("ok") is True, timeout_s=120)
        # a unit the bridge does not know: refused, not guessed
        server.set(speed_unit="furlong/fortnight")
        doc = _wait_link(out, lambda d: "furlong" in (d.get("problem") or ""), timeout_s=60)
        assert doc["ok"] is False
        server.set(speed_unit="1/min")
        _wait_link(out, lambda d: d.get("ok") is True, timeout_s=120)
        # the CNC gone: the next decision falls back, and says why
        n = max(x["cycle_no"] for x in _cycles(box.db))
        server.stop()
        fallback = _wait_cycle(box.db, lambda c: c["cycle_no"] > n + 1 and
                               c["status"] != "pumping")
        assert fallback["inputs"]["conditions"]["speed_rpm"] is None
        assert any(r.startswith("CNC: ") for r in fallback["reasons"]), fallback["reasons"]
        assert fallback["mode"] == "ordinary"
    finally:
        _stop(bridge)
        box.stop()
        server.stop()


def test_the_commissioning_page_shows_the_cnc_link_and_why_it_is_unknown() -> None:
    from guidelube.hmi import pages

    snap = {"time": 1.0, "signals": {}, "relay": {}, "phase": "idle",
            "cnc": {"speed_rpm": 625.0, "feed_mm_rev": 0.2, "doc_mm": 1.5, "program": "O1234",
                    "cutting": True, "spindle_stopped": False, "problem": None}}
    good = pages.io_fragment(snap)
    assert "CNC link: good" in good and "625 rpm" in good and "O1234" in good
    snap["cnc"] = {"problem": "CNC bridge stale (12 s since its last sample)"}
    bad = pages.io_fragment(snap)
    assert "CNC link: unknown" in bad and "stale" in bad
    snap["cnc"] = None
    assert "CNC link" not in pages.io_fragment(snap)  # another source: no CNC strip
