"""A fleet through the real parts: an independent publisher (tests/fleet_load.py, plain
paho) sends the events of 500 machines at-least-once, with duplicates, to a real Mosquitto;
two `guidelube fleet record --db postgresql://...` processes share them; `guidelube fleet oil
--json` then reports per machine per day exactly the oil that was published. The default
run is two days of four cycles per machine (4,000 events, 200 of them sent twice); the 30-day load (4.3 M events) is
the benchmark (benchmarks/fleet_bench.py). And a recorder acknowledges only what it
committed: one whose database refuses a batch exits, and its successor stores that batch."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from decimal import Decimal
from pathlib import Path
from typing import Any

import psycopg
from mqtt_helpers import Broker

TESTS = Path(__file__).resolve().parent
CLI = [sys.executable, "-m", "guidelube.cli"]


def recorder(port: int, url: str, name: str, err: Path, *extra: str) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [*CLI, "fleet", "record", "--broker", f"mqtt://127.0.0.1:{port}", "--db", url,
         "--client-id", name, "--progress", "--json", "--batch-s", "0.2", *extra],
        stdout=subprocess.PIPE, stderr=open(err, "wb"),  # noqa: SIM115 - closed by Popen's owner
    )


def last_counts(err: Path) -> dict[str, int]:
    lines = [ln for ln in err.read_text().splitlines() if ln.startswith("{")]
    return json.loads(lines[-1]) if lines else {"stored": 0, "duplicates": 0}


def wait_until(predicate: Any, what: str, procs: list[subprocess.Popen[bytes]],
               timeout_s: float = 240.0) -> None:
    """Progress, not speed: fails when a recorder died or nothing is left to wait for."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        for p in procs:
            assert p.poll() is None, f"a recorder exited with {p.returncode} before {what}"
        assert time.monotonic() < deadline, f"no {what} in {timeout_s:.0f} s"
        time.sleep(0.1)


def stop_all(procs: list[subprocess.Popen[bytes]]) -> list[dict[str, int]]:
    out = []
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    for p in procs:
        stdout, _ = p.communicate(timeout=60)
        assert p.returncode == 0, p.returncode
        out.append(json.loads(stdout))
    return out


def check_oil_against_truth(url: str, truth: dict[str, Any]) -> None:
    done = subprocess.run([*CLI, "fleet", "oil", "--db", url, "--since", "2026-10-01",
                           "--json"], capture_output=True, text=True, check=False, timeout=120)
    assert done.returncode == 0, done.stderr
    report = {f"{r['machine']} {r['day']}": r for r in json.loads(done.stdout)}
    assert set(report) == set(truth)
    per_cycle = Decimal("54")  # 30 s at 108 ml/min, the default timer cycle
    for key, want in truth.items():
        got = report[key]
        assert got["cycles"] == want["cycles"], key
        # oil in 0.1 ml steps: the report's 3-decimal figures are the exact decimal sums
        assert Decimal(str(got["oil_ml"])) == Decimal(want["oil_ml"]), key
        assert Decimal(str(got["baseline_ml"])) == (
            Decimal(want["baseline_ml"]) + want["no_base"] * per_cycle), key


def test_500_machines_published_at_least_once_are_recorded_once_and_oil_is_exact(
    tmp_path: Path, pg_url: str
) -> None:
    truth_file = tmp_path / "truth.json"
    with Broker(tmp_path / "broker", persist=True) as broker:
        errs = [tmp_path / "rec-a.err", tmp_path / "rec-b.err"]
        procs = [recorder(broker.port, pg_url, f"rec-{i}-{os.getpid()}", errs[i])
                 for i in range(2)]
        try:
            # both subscribed: a recorder's first progress line says so
            wait_until(lambda: all(e.exists() and "{" in e.read_text() for e in errs),
                       "subscriptions", procs, 60)
            pub = subprocess.run(
                [sys.executable, str(TESTS / "fleet_load.py"), "--port", str(broker.port),
                 "--machines", "500", "--days", "2", "--per-day", "4", "--dup-every", "20",
                 "--truth", str(truth_file)],
                capture_output=True, text=True, check=False, timeout=300)
            assert pub.returncode == 0, pub.stderr
            published = json.loads(truth_file.read_text())
            total = published["events"] + published["duplicates"]
            assert published["events"] == 4000 and published["duplicates"] >= 200
            # every message handled, and every event stored (a redelivery can make the
            # first true before the second)
            wait_until(lambda: sum(last_counts(e)["stored"] + last_counts(e)["duplicates"]
                                   for e in errs) >= total
                       and sum(last_counts(e)["stored"] for e in errs) >= published["events"],
                       "every event handled", procs)
            counts = stop_all(procs)
        finally:
            for p in procs:
                if p.poll() is None:
                    p.kill()
                    p.communicate(timeout=10)
    assert sum(c["stored"] for c in counts) == published["events"]
    # at least the publisher's duplicates: the broker may deliver again what a recorder had
    # not acknowledged when its connection dropped (at-least-once), never fewer
    assert sum(c["duplicates"] for c in counts) >= published["duplicates"]
    assert all(c["stored"] > 0 for c in counts), counts  # both recorders took a share
    with psycopg.connect(pg_url) as conn:
        n, machines = conn.execute(
            "SELECT count(*), count(DISTINCT machine) FROM guidelube_events").fetchone()
        cycles = conn.execute("SELECT sum(cycles) FROM guidelube_oil_daily").fetchone()[0]
        tele = conn.execute("SELECT count(*) FROM guidelube_telemetry").fetchone()[0]
        last = conn.execute("SELECT count(*) FROM guidelube_state_last").fetchone()[0]
    assert (n, machines, cycles) == (4000, 500, 4000)
    assert tele > 0 and last == 500
    check_oil_against_truth(pg_url, published["truth"])


def test_a_batch_the_database_refuses_is_not_acknowledged_and_the_next_recorder_stores_it(
    tmp_path: Path, pg_url: str, pg_cluster: Any
) -> None:
    # the recorder logs in as a role of its own; the test takes its right to the rollup away
    with psycopg.connect(pg_url, autocommit=True) as admin:
        admin.execute("CREATE ROLE rec_t27 LOGIN")
        admin.execute("GRANT ALL ON SCHEMA public TO rec_t27")
    try:
        _refused_batch(tmp_path, pg_url, pg_cluster)
    finally:
        with psycopg.connect(pg_url, autocommit=True) as admin:
            admin.execute("DROP OWNED BY rec_t27")
            admin.execute("DROP ROLE rec_t27")


def _refused_batch(tmp_path: Path, pg_url: str, pg_cluster: Any) -> None:
    rec_url = pg_url.replace(f"//{pg_cluster.user}@", "//rec_t27@")
    assert subprocess.run([*CLI, "fleet", "db", "init", "--db", rec_url],
                          capture_output=True, check=False).returncode == 0
    truth_file = tmp_path / "truth.json"
    with Broker(tmp_path / "broker", persist=True) as broker:
        err = tmp_path / "rec.err"
        name = f"rec-{os.getpid()}"
        # a session at the broker, then the recorder goes away
        first = recorder(broker.port, rec_url, name, err, "--duration", "0.5")
        assert first.wait(60) == 0
        with psycopg.connect(pg_url, autocommit=True) as admin:
            admin.execute("REVOKE INSERT, UPDATE ON guidelube_oil_daily FROM rec_t27")
        pub = subprocess.run(
            [sys.executable, str(TESTS / "fleet_load.py"), "--port", str(broker.port),
             "--machines", "20", "--days", "1", "--per-day", "10", "--dup-every", "7",
             "--truth", str(truth_file)],
            capture_output=True, text=True, check=False, timeout=120)
        assert pub.returncode == 0, pub.stderr
        published = json.loads(truth_file.read_text())
        refused = recorder(broker.port, rec_url, name, err)
        _out, _ = refused.communicate(timeout=60)
        assert refused.returncode == 2
        message = [ln for ln in err.read_text().splitlines() if ln.startswith("guidelube:")]
        assert len(message) == 1 and "cannot store a batch of" in message[0]
        assert "none acknowledged: the broker delivers them again" in message[0]
        with psycopg.connect(pg_url) as conn:
            # the events of the refused statement were not stored either: one transaction
            assert conn.execute("SELECT count(*) FROM guidelube_events").fetchone() == (0,)
        with psycopg.connect(pg_url, autocommit=True) as admin:
            admin.execute("GRANT INSERT, UPDATE ON guidelube_oil_daily TO rec_t27")
        total = published["events"] + published["duplicates"]
        again = recorder(broker.port, rec_url, name, err)
        try:
            wait_until(lambda: last_counts(err)["stored"] + last_counts(err)["duplicates"]
                       >= total and last_counts(err)["stored"] >= published["events"],
                       "the redelivered events", [again], 120)
            (counts,) = stop_all([again])
        finally:
            if again.poll() is None:
                again.kill()
                again.communicate(timeout=10)
    assert counts["stored"] == published["events"] == 200
    assert counts["duplicates"] >= published["duplicates"]
    check_oil_against_truth(pg_url, published["truth"])
