"""The fleet store, measured: ingest, recorders through a real Mosquitto, and the reports.

    .venv/bin/python benchmarks/fleet_bench.py [--machines 500] [--days 30] [--backlog-days 3]
        [--live-rate 3000] [--only-load | --no-load | --only-year]

1. Ingest without the broker, on a private PostgreSQL cluster (durable: fsync on), against
   the recorder's previous store in the same run (one INSERT and commit per event into an
   unpartitioned table with a 700-byte JSON payload column).
2. The load: N machines x D days of the independent publisher's events (tests/fleet_load.py,
   288 lube events per machine-day, one in 20 sent twice, telemetry hourly, state daily)
   through Mosquitto into two `guidelube fleet record --db postgresql://...` processes.
   The first `--backlog-days` are published while the recorders are away (their sessions
   queue them) and timed as they catch up; the rest is published live, paced at
   `--live-rate` events/s (a flat-out publisher would only build a queue at the broker: a
   second catch-up), with the recorders' lag behind it sampled each second. Every count and sum is then checked against what was published.
   The publisher writes MQTT 3.1.1 packets on a raw socket (QoS 1, a window of unacked
   PUBLISHes): paho's own publisher tops out near 1,000 msg/s on this machine, which would
   measure paho, not the recorders.
3. The reports on the loaded store: `guidelube fleet oil --json` as a user runs it (the
   whole command), its query alone, one machine's raw events; then a year: the rollup of
   500 machines x 365 days and a year of raw events of 20 machines, with
   the raw aggregate over all events as the peer the rollup replaces; the year's query
   column-wise (`oil_days`) in turns with schema 3's first way (the same packed bytes made
   into 182,500 row tuples) and schema 2's, and the whole `fleet oil` for the year and its
   last 30 days (--json, and the default table for the 30 days), in turns with the previous
   code's command when `--peer-tree` gives a checkout of it.

Each section carries the load average before and after it (other sessions share the
machine), the load phase the CPU seconds of the recorders and of Mosquitto. Prints JSON;
benchmarks/RESULTS-fleet.md holds a run. Not run by the tests.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import socket
import statistics
import struct
import subprocess
import sys
import tempfile
import time
from array import array
from datetime import UTC, date, datetime, timedelta
from decimal import Decimal
from itertools import repeat
from operator import gt
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))

import psycopg  # noqa: E402
from fleet_load import START, Truth, messages  # noqa: E402
from guidelube_tools.fleet.record import parse_message  # noqa: E402
from guidelube_tools.fleet.store import PG_OIL_ROLLUP, Batch, PostgresStore  # noqa: E402
from mqtt_helpers import Broker  # noqa: E402
from pg_helpers import PgCluster  # noqa: E402

CLI = [sys.executable, "-m", "guidelube.cli"]
DAY = 86400


# -- a raw MQTT 3.1.1 publisher --------------------------------------------------------------
def _varlen(n: int) -> bytes:
    out = bytearray()
    while True:
        n, d = divmod(n, 128)
        out.append(d | (0x80 if n else 0))
        if not n:
            return bytes(out)


def _str(s: bytes) -> bytes:
    return struct.pack("!H", len(s)) + s


class RawPublisher:
    """QoS 1 PUBLISHes pipelined on one socket, at most `window` without their PUBACK."""

    def __init__(self, port: int, client_id: str, window: int = 2000) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port))
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        # keep-alive 0: the publisher waits in silence while the recorders catch up
        body = _str(b"MQTT") + bytes([4, 0x02]) + struct.pack("!H", 0) + _str(client_id.encode())
        self.sock.sendall(b"\x10" + _varlen(len(body)) + body)
        ack = self._read(4)
        assert ack[0] == 0x20 and ack[3] == 0, f"CONNACK {ack!r}"
        self.window, self.unacked, self.next_id = window, 0, 1
        self.buf = bytearray()
        self.out: list[bytes] = []

    def _read(self, n: int) -> bytes:
        data = b""
        while len(data) < n:
            chunk = self.sock.recv(n - len(data))
            assert chunk, "broker closed the connection"
            data += chunk
        return data

    def publish(self, topic: str, payload: bytes, retain: bool = False) -> None:
        pid = self.next_id
        self.next_id = pid % 65535 + 1
        body = _str(topic.encode()) + struct.pack("!H", pid) + payload
        self.out.append(bytes([0x32 | int(retain)]) + _varlen(len(body)) + body)
        self.unacked += 1
        if len(self.out) >= 200:
            self._send()
        while self.unacked >= self.window:
            self._acks(block=True)

    def _send(self) -> None:
        self.sock.sendall(b"".join(self.out))
        self.out.clear()

    def _acks(self, block: bool) -> None:
        self.sock.setblocking(block)
        try:
            data = self.sock.recv(65536)
        except BlockingIOError:
            return
        finally:
            self.sock.setblocking(True)
        assert data, "broker closed the connection"
        self.buf += data
        n = len(self.buf) // 4
        assert all(self.buf[i * 4] == 0x40 for i in range(n)), "not a PUBACK"
        del self.buf[: n * 4]
        self.unacked -= n

    def flush(self) -> None:
        self._send()
        while self.unacked:
            self._acks(block=True)

    def close(self) -> None:
        self.flush()
        self.sock.sendall(b"\xe0\x00")
        self.sock.close()


# -- helpers ---------------------------------------------------------------------------------
def load_now() -> str:
    """The load averages (1, 5, 15 min) and the UTC time: other sessions share the machine."""
    one, five, fifteen = os.getloadavg()
    return f"{datetime.now(UTC):%H:%M:%S} UTC load {one:.2f} {five:.2f} {fifteen:.2f}"


def cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process (all its threads) so far."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def median_ms(fn: Any, n: int) -> float:
    out = []
    for _ in range(n):
        t = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t) * 1000)
    return statistics.median(out)


def recorder(port: int, url: str, name: str, err: Path) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [*CLI, "fleet", "record", "--broker", f"mqtt://127.0.0.1:{port}", "--db", url,
         "--client-id", name, "--progress", "--json"],
        stdout=subprocess.PIPE, stderr=open(err, "wb"))  # noqa: SIM115


def handled(errs: list[Path]) -> int:
    total = 0
    for e in errs:
        lines = [ln for ln in e.read_text().splitlines() if ln.startswith("{")]
        if lines:
            c = json.loads(lines[-1])
            total += c["stored"] + c["duplicates"]
    return total


def stored(errs: list[Path]) -> int:
    total = 0
    for e in errs:
        lines = [ln for ln in e.read_text().splitlines() if ln.startswith("{")]
        total += json.loads(lines[-1])["stored"] if lines else 0
    return total


def wait_handled(errs: list[Path], n: int, procs: list[subprocess.Popen[bytes]],
                 events: int) -> None:
    """Until n messages were handled and `events` stored (a redelivery can make the
    first true before the second)."""
    while handled(errs) < n or stored(errs) < events:
        for p in procs:
            assert p.poll() is None, f"recorder exited {p.returncode}"
        time.sleep(0.05)


def stop(procs: list[subprocess.Popen[bytes]]) -> list[dict[str, int]]:
    for p in procs:
        p.send_signal(signal.SIGTERM)
    return [json.loads(p.communicate(timeout=120)[0]) for p in procs]


# -- 1. ingest -------------------------------------------------------------------------------
def bench_ingest(pg: PgCluster, n_events: int) -> dict[str, float]:
    db = pg.create_database()
    url = pg.url(db)
    msgs = [m for m in messages(500, 1, 288, 0, 7) if m[3] is not None][:n_events]
    rows = [parse_message(t, p, time.time()) for t, p, _r, _b in msgs]
    out: dict[str, float] = {}
    # the rollup with its packed row and covering key (schema 3) against version 2's plain
    # one, alternated on fresh databases: what the packed row costs the recorders
    rates: dict[str, list[float]] = {"batched": [], "batched_v2_rollup": []}
    for name in ["batched_v2_rollup", "batched"] * 2:
        other = pg.create_database()
        PostgresStore(pg.url(other)).close()
        if name == "batched_v2_rollup":
            with psycopg.connect(pg.url(other), autocommit=True) as c:
                c.execute("ALTER TABLE guidelube_oil_daily DROP CONSTRAINT"
                          " guidelube_oil_daily_pkey, DROP COLUMN oil_packed,"
                          " ADD PRIMARY KEY (machine, day)")
        s = PostgresStore(pg.url(other), check=False)
        t = time.perf_counter()
        for i in range(0, len(rows), 1000):
            s.write(Batch(events=rows[i:i + 1000]))  # type: ignore[arg-type]
        rates[name].append(len(rows) / (time.perf_counter() - t))
        s.close()
        pg.drop_database(other)
    out.update({k: statistics.mean(v) for k, v in rates.items()})
    store = PostgresStore(url)
    for i in range(0, len(rows), 1000):
        store.write(Batch(events=rows[i:i + 1000]))  # type: ignore[arg-type]
    t = time.perf_counter()
    for i in range(0, len(rows), 1000):
        store.write(Batch(events=rows[i:i + 1000]))  # type: ignore[arg-type]
    out["redelivered"] = len(rows) / (time.perf_counter() - t)
    with psycopg.connect(url) as c:
        cycles = c.execute("SELECT sum(cycles) FROM guidelube_oil_daily").fetchone()[0]
    assert cycles == len(rows), (cycles, len(rows))  # the redelivery counted nothing
    store.close()
    # the previous store: one INSERT and commit per event, a JSON payload column
    with psycopg.connect(url, autocommit=True) as c:
        c.execute("CREATE TABLE v1_events (event_id TEXT PRIMARY KEY, site TEXT NOT NULL,"
                  " machine TEXT NOT NULL, kind TEXT NOT NULL, seq BIGINT NOT NULL,"
                  " time DOUBLE PRECISION NOT NULL, mode TEXT, oil_ml DOUBLE PRECISION,"
                  " payload TEXT NOT NULL, received_at DOUBLE PRECISION NOT NULL)")
        c.execute("CREATE INDEX ON v1_events (machine, time)")
        few = msgs[:3000]
        t = time.perf_counter()
        for topic, _payload, _r, body in few:
            assert body is not None
            c.execute("INSERT INTO v1_events VALUES (%s, %s, %s, %s, %s, %s, %s, %s, %s, %s)"
                      " ON CONFLICT (event_id) DO NOTHING",
                      (body["event_id"], topic.split("/")[2], body["machine"], "lube",
                       body["seq"], body["time"], body["mode"], body["oil_ml"],
                       json.dumps(body, sort_keys=True), time.time()))
        out["per_event"] = len(few) / (time.perf_counter() - t)
    pg.drop_database(db)
    return out


# -- 2. the load -----------------------------------------------------------------------------
def bench_load(pg: PgCluster, url: str, machines: int, days: int, backlog_days: int,
               tmp: Path, live_rate: float) -> dict[str, Any]:
    truth = Truth()
    published = {"events": 0, "duplicates": 0, "messages": 0}
    gen = messages(machines, days, 288, 20, 1)
    split = START + backlog_days * DAY
    out: dict[str, Any] = {}
    with Broker(tmp / "broker", persist=True) as broker:
        errs = [tmp / "rec-0.err", tmp / "rec-1.err"]
        names = [f"bench-rec-{i}-{os.getpid()}" for i in range(2)]
        # the recorders' sessions exist, then they go away
        procs = [recorder(broker.port, url, n, e) for n, e in zip(names, errs, strict=True)]
        while not all(e.exists() and "{" in e.read_text() for e in errs):
            time.sleep(0.05)
        stop(procs)
        for e in errs:
            e.unlink()
        pub = RawPublisher(broker.port, f"bench-pub-{os.getpid()}")
        held = None

        def send(topic: str, payload: bytes, retain: bool, body: Any) -> None:
            pub.publish(topic, payload, retain)
            published["messages"] += 1
            if body is not None:
                truth.add(body)
                published["events"] += 1
            elif topic.endswith("/event/lube"):
                published["duplicates"] += 1

        t = time.perf_counter()
        for m in gen:
            if m[3] is not None and m[3]["time"] >= split:
                held = m
                break
            send(*m)
        pub.flush()
        out["backlog_publish_s"] = time.perf_counter() - t
        backlog = published["events"] + published["duplicates"]
        out["backlog_events"] = backlog
        out["backlog_messages"] = published["messages"]
        t = time.perf_counter()
        procs = [recorder(broker.port, url, n, e) for n, e in zip(names, errs, strict=True)]
        wait_handled(errs, backlog, procs, published["events"])
        out["catch_up_s"] = time.perf_counter() - t
        out["catch_up_load"] = load_now()
        out["catch_up_recorders_cpu_s"] = sum(cpu_s(p.pid) for p in procs)
        out["catch_up_broker_cpu_s"] = cpu_s(broker.proc.pid)  # type: ignore[union-attr]
        # live: the rest while the recorders run, paced at live_rate events a second (a
        # flat-out publisher only builds a queue at the broker: that is a second catch-up)
        before = published["messages"]
        before_events = published["events"] + published["duplicates"]
        max_lag, next_sample = 0, 0.0
        t = time.perf_counter()
        if held is not None:
            send(*held)
            for m in gen:
                send(*m)
                sent = published["events"] + published["duplicates"] - before_events
                if m[0].endswith("/event/lube") and sent % 500 == 0:
                    pub.flush()
                    now = time.perf_counter()
                    if now >= next_sample:
                        max_lag = max(max_lag, before_events + sent - handled(errs))
                        next_sample = now + 1.0
                    ahead = t + sent / live_rate - time.perf_counter()
                    if ahead > 0:
                        time.sleep(ahead)
        pub.close()
        out["live_rate"] = live_rate
        out["live_max_lag_events"] = max_lag
        out["live_publish_s"] = time.perf_counter() - t
        total = published["events"] + published["duplicates"]
        wait_handled(errs, total, procs, published["events"])
        out["live_s"] = time.perf_counter() - t
        out["live_load"] = load_now()
        out["recorders_cpu_s"] = sum(cpu_s(p.pid) for p in procs)
        out["broker_cpu_s"] = cpu_s(broker.proc.pid)  # type: ignore[union-attr]
        out["live_events"] = total - backlog
        out["live_messages"] = published["messages"] - before
        counts = stop(procs)
    out["published"] = published
    out["counts"] = counts
    out["truth"] = truth
    return out


def check(url: str, truth: Truth, published: dict[str, int], counts: list[dict[str, int]]
          ) -> dict[str, Any]:
    assert sum(c["stored"] for c in counts) == published["events"]
    # at least the publisher's duplicates: the broker may deliver again what a recorder had
    # not acknowledged when its connection dropped (at-least-once), never fewer
    assert sum(c["duplicates"] for c in counts) >= published["duplicates"]
    done = subprocess.run([*CLI, "fleet", "oil", "--db", url, "--since", "2026-10-01",
                           "--json"], capture_output=True, text=True, check=True)
    report = {f"{r['machine']} {r['day']}": r for r in json.loads(done.stdout)}
    assert set(report) == set(truth.days)
    for key, want in truth.days.items():
        got = report[key]
        assert got["cycles"] == want["cycles"], key
        assert Decimal(str(got["oil_ml"])) == want["oil_ml"], key
        assert Decimal(str(got["baseline_ml"])) == want["baseline_ml"] + 54 * want["no_base"]
    return {"machine_days": len(report),
            "oil_ml": str(sum((v["oil_ml"] for v in truth.days.values()), Decimal(0)))}


# -- 3. the reports --------------------------------------------------------------------------
# version 2's `oil_days` (the rollup's eleven columns a row, grouped by machine in Python):
# the peer of the year's query
PREVIOUS_OIL_ROLLUP = (
    "SELECT machine, day::text, cycles, cycles_smart, cycles_ordinary, cycles_shadow,"
    " cycles_other, oil_ul::float8 / 1000, baseline_ul::float8 / 1000, run_ms::float8 / 1000,"
    " cycles_no_baseline FROM guidelube_oil_daily WHERE day >= %(first_full_day)s"
)


def _previous_by_machine_and_day(rows: list[Any]) -> list[Any]:
    groups: dict[str, list[Any]] = {}
    for row in rows:
        group = groups.get(row[0])
        if group is None:
            groups[row[0]] = [row]
        else:
            group.append(row)
    out: list[Any] = []
    for machine in sorted(groups):
        group = groups[machine]
        group.sort()
        out += group
    return out


# schema 3's first `oil_days` (f619bb7): the same packed bytes, cut by array and zipped into
# 182,500 row tuples of 11 values; the peer of the columnar MachineDays
class _DayNames(dict[int, str]):
    def __missing__(self, day: int) -> str:
        name = self[day] = (date(1970, 1, 1) + timedelta(days=day)).isoformat()
        return name


def _schema3_rows(rows: list[Any]) -> list[Any]:
    n = 10
    names = _DayNames()
    out: list[Any] = []
    for machine, packed in sorted(rows):
        ints, floats = array("q", packed), array("d", packed)
        if sys.byteorder == "little":
            ints.byteswap()
            floats.byteswap()
        days = ints[0::n]
        machine_days = zip(repeat(machine, len(days)), map(names.__getitem__, days),
                           ints[1::n], ints[2::n], ints[3::n], ints[4::n], ints[5::n],
                           floats[6::n], floats[7::n], floats[8::n], ints[9::n], strict=True)
        if any(map(gt, days, days[1:])):
            out += sorted(machine_days)
        else:
            out += machine_days
    return out


def command_s(cmd: list[str], n: int, env: dict[str, str] | None = None) -> float:
    """The median wall time of a command run n times, its output read and dropped."""
    walls = []
    for _ in range(n):
        t = time.perf_counter()
        subprocess.run(cmd, capture_output=True, check=True, env=env)
        walls.append(time.perf_counter() - t)
    return statistics.median(walls)


def bench_reports(url: str, days: int) -> dict[str, float]:
    store = PostgresStore(url)
    out: dict[str, float] = {}
    since = START
    out["oil_all_query_ms"] = median_ms(lambda: store.oil_days(since), 9)
    out["oil_one_query_ms"] = median_ms(lambda: store.oil_days(since, "m250"), 21)
    with psycopg.connect(url) as c:
        raw_all = ("SELECT machine, (time AT TIME ZONE 'UTC')::date, count(*), sum(oil_ml)"
                   " FROM guidelube_events WHERE kind = 'lube' AND time >= %s GROUP BY 1, 2")
        out["raw_all_ms"] = median_ms(
            lambda: c.execute(raw_all, (datetime.fromtimestamp(since, UTC),)).fetchall(), 3)
        raw_one = ("SELECT (time AT TIME ZONE 'UTC')::date, count(*), sum(oil_ml),"
                   " sum(baseline_ml) FROM guidelube_events WHERE machine = 'm250'"
                   " AND kind = 'lube' AND time >= %s GROUP BY 1")
        out["raw_one_ms"] = median_ms(
            lambda: c.execute(raw_one, (datetime.fromtimestamp(since, UTC),)).fetchall(), 21)
        size = c.execute("SELECT sum(pg_total_relation_size(c.oid)) FROM pg_inherits i JOIN"
                         " pg_class c ON c.oid = i.inhrelid WHERE i.inhparent ="
                         " 'guidelube_events'::regclass").fetchone()[0]
        out["events_mb"] = float(size) / 2**20
    store.close()
    walls = []
    for _ in range(5):
        t = time.perf_counter()
        subprocess.run([*CLI, "fleet", "oil", "--db", url, "--since", "2026-11-01", "--json"],
                       capture_output=True, check=True)
        walls.append(time.perf_counter() - t)
    out["oil_command_s"] = statistics.median(walls)
    # the floors of the same minutes: the interpreter, the command's imports, its --help
    for name, cmd in (("python_s", [sys.executable, "-c", "pass"]),
                      ("imports_s", [sys.executable, "-c",
                                     "import psycopg, guidelube_tools.fleet.oil"]),
                      ("oil_help_s", [*CLI, "fleet", "oil", "--help"])):
        walls = []
        for _ in range(5):
            t = time.perf_counter()
            subprocess.run(cmd, capture_output=True, check=True)
            walls.append(time.perf_counter() - t)
        out[name] = statistics.median(walls)
    return out


def bench_month(pg: PgCluster) -> dict[str, float]:
    """30 days of 500 machines made in SQL (4.32 M lube events, 288 a machine-day, in the
    November partition) and their rollup built from them by the store's own aggregate:
    `fleet oil` on the size the issue names, without waiting for the broker to carry it."""
    from guidelube_tools.fleet.store import PG_ROLLUP_AGG, ROLLUP_COLUMNS

    db = pg.create_database()
    url = pg.url(db)
    PostgresStore(url).close()
    with psycopg.connect(url, autocommit=True) as c:
        c.execute("CREATE TABLE guidelube_events_p2026_11 PARTITION OF guidelube_events"
                  " FOR VALUES FROM ('2026-11-01+00') TO ('2026-12-01+00')")
        t = time.perf_counter()
        c.execute(
            "INSERT INTO guidelube_events (time, event_id, site, machine, kind, seq, mode,"
            " level, oil_ml, baseline_ml, run_s, payload, received_at)"
            " SELECT %s::timestamptz + (i * 300 + m %% 300) * interval '1 second',"
            " 'm' || m || '-' || i, 'site' || (m %% 4), 'm' || lpad(m::text, 3, '0'), 'lube',"
            " i, CASE WHEN (i + m) %% 5 = 0 THEN 'ordinary' ELSE 'smart' END, 2,"
            " 9 + (i * 7 + m) %% 450 / 10.0, 29.5, 300, NULL, now()"
            " FROM generate_series(0, 8639) i, generate_series(0, 499) m",
            (datetime.fromtimestamp(START, UTC),))
        c.execute("INSERT INTO guidelube_oil_daily (" + ROLLUP_COLUMNS + ") SELECT "
                  + PG_ROLLUP_AGG + " FROM guidelube_events GROUP BY 1, 2")
        load_s = time.perf_counter() - t
        c.execute("VACUUM ANALYZE")
        n = c.execute("SELECT count(*) FROM guidelube_events").fetchone()[0]
    out = {"month_events": float(n), "month_load_s": load_s}
    out.update({f"month_{k}": v for k, v in bench_reports(url, 30).items()})
    pg.drop_database(db)
    return out


def bench_year(pg: PgCluster, raw_machines: int,
               peer_tree: Path | None = None) -> dict[str, Any]:
    """A year: the rollup of 500 machines (182,500 rows) and raw events of a few machines;
    `peer_tree` a checkout of the previous code (its tools/ and firmware_py/), whose `fleet
    oil` is timed in turns with this tree's."""
    peer_env = None
    if peer_tree is not None:
        peer_env = {**os.environ, "PYTHONPATH": os.pathsep.join(
            str(peer_tree / d) for d in ("tools", "firmware_py"))}
    db = pg.create_database()
    url = pg.url(db)
    PostgresStore(url).close()
    start = datetime(2026, 1, 1, tzinfo=UTC)
    with psycopg.connect(url, autocommit=True) as c:
        # no autovacuum until the unvacuumed figures are taken (then VACUUM, below)
        c.execute("ALTER TABLE guidelube_oil_daily SET (autovacuum_enabled = off)")
        # the figures vary by machine and day (a constant row would make the same values
        # 182,500 times); cycles 200-299, a tenth of them ordinary, one in 7 days with a
        # shadow cycle, one in 11 with cycles without a baseline
        c.execute(
            "INSERT INTO guidelube_oil_daily (machine, day, site, cycles, cycles_smart,"
            " cycles_ordinary, cycles_shadow, cycles_other, oil_ul, baseline_ul, run_ms,"
            " cycles_no_baseline) SELECT 'm' || lpad(m::text, 3, '0'), %s::date + d,"
            " 'site' || (m %% 4), n, n - n / 10 - (d %% 7 = 0)::int, n / 10,"
            " (d %% 7 = 0)::int, 0, n * 30100 + (m * 37 + d * 11) %% 9973,"
            " (n - (m %% 11 = d %% 11)::int) * 30000, n * 300000 - m,"
            " (m %% 11 = d %% 11)::int"
            " FROM generate_series(0, 499) m, generate_series(0, 364) d,"
            " LATERAL (SELECT 200 + (m * 7 + d * 3) %% 100 AS n) AS k"
            # in the order the recorders leave the rows: by day (each upsert writes a new row
            # version), the machines in no order within it
            " ORDER BY d, md5(m::text || '-' || d::text)", (start.date(),))
        for month in range(1, 13):
            c.execute(f"CREATE TABLE guidelube_events_p2026_{month:02d} PARTITION OF"
                      f" guidelube_events FOR VALUES FROM ('2026-{month:02d}-01+00') TO"
                      f" ('{2026 + (month == 12)}-{month % 12 + 1:02d}-01+00')")
        # a year of raw events (288 cycles a day) of `raw_machines` machines: one machine's
        # year is read among the others'
        c.execute(
            "INSERT INTO guidelube_events (time, event_id, site, machine, kind, seq, mode,"
            " level, oil_ml, baseline_ml, run_s, payload, received_at)"
            " SELECT %s::timestamptz + (i * 300 + m) * interval '1 second',"
            " 'm' || m || '-' || i, 'site0', 'm' || lpad(m::text, 3, '0'), 'lube', i, 'smart',"
            " 2, 30.1, 30.0, 300, NULL, now() FROM generate_series(0, 105119) i,"
            " generate_series(0, %s) m", (start, raw_machines - 1))
        c.execute("ANALYZE")
        store = PostgresStore(url)
        since = start.timestamp()
        first = {"first_full_day": start.date()}

        def previous() -> list[Any]:
            # unprepared, as the store's query now is (psycopg prepares a query run 5 times:
            # the query of one `fleet oil` command never is)
            return _previous_by_machine_and_day(store.conn.execute(
                PREVIOUS_OIL_ROLLUP, first, binary=True, prepare=False).fetchall())

        def packed_rows() -> list[Any]:
            return _schema3_rows(store.conn.execute(
                PG_OIL_ROLLUP.format(machine=""), first, binary=True,
                prepare=False).fetchall())

        # the same numbers, the same order, three ways
        columnar = [row for days in store.oil_days(since) for row in days.rows()]
        assert columnar == packed_rows() == previous()
        del columnar

        backend = store.conn.execute("SELECT pg_backend_pid()").fetchone()[0]
        ways = {"columnar": lambda: store.oil_days(since), "rows": packed_rows,
                "previous": previous}

        def interleaved(n: int, name: str) -> None:
            # the ways in turns, so that all see the same load; with the CPU each used, this
            # process's and its server backend's (/proc), which the other sessions' load
            # bends less than the wall time
            walls: dict[str, list[float]] = {way: [] for way in ways}
            cpus = {way: [0.0, 0.0] for way in ways}
            for _ in range(n):
                for way, fn in ways.items():
                    client, server = time.process_time(), cpu_s(backend)
                    walls[way].append(median_ms(fn, 1))
                    cpus[way][0] += time.process_time() - client
                    cpus[way][1] += cpu_s(backend) - server
            for way in walls:
                out[f"year_all_{way}{name}_ms"] = statistics.median(walls[way])
                out[f"year_all_{way}{name}_min_ms"] = min(walls[way])
                out[f"year_all_{way}{name}_client_cpu_ms"] = cpus[way][0] / n * 1000
                out[f"year_all_{way}{name}_server_cpu_ms"] = cpus[way][1] / n * 1000
            # (not "load": the run's own start and end are kept under that key)
            out[f"load{name or '_vacuumed'}"] = load_now()

        # as written, before any vacuum: no visibility map, so no index-only scan (the
        # planner reads the heap and sorts)
        out: dict[str, Any] = {}
        interleaved(5, "_unvacuumed")
        # as autovacuum leaves a table (it vacuums on inserts too, PostgreSQL 13+)
        c.execute("ALTER TABLE guidelube_oil_daily RESET (autovacuum_enabled)")
        c.execute("VACUUM ANALYZE guidelube_oil_daily")
        interleaved(11, "")
        # the whole command as a user runs it, for the year and for its last 30 days
        # (15,000 rows), and where --peer-tree gives one, the previous code's command in
        # turns with it
        for key, since_arg, extra in (("year_json", "2026-01-01", ["--json"]),
                                      ("month_json", "2026-12-02", ["--json"]),
                                      ("month_text", "2026-12-02", [])):
            cmd = [*CLI, "fleet", "oil", "--db", url, "--since", since_arg, *extra]
            runs: dict[str, list[float]] = {"": [], "_peer": []}
            for _ in range(5):
                runs[""].append(command_s(cmd, 1))
                if peer_env is not None:
                    runs["_peer"].append(command_s(cmd, 1, peer_env))
            for suffix, walls in runs.items():
                if walls:
                    out[f"command_{key}{suffix}_s"] = statistics.median(walls)
        out["load_commands"] = load_now()
        out["year_one_rollup_ms"] = median_ms(lambda: store.oil_days(since, "m007"), 21)
        plan = c.execute("EXPLAIN (ANALYZE, FORMAT JSON) " + PG_OIL_ROLLUP.format(machine=""),
                         first).fetchone()[0][0]
        out["year_all_server_ms"] = plan["Execution Time"]
        raw_one = ("SELECT (time AT TIME ZONE 'UTC')::date, count(*), sum(oil_ml),"
                   " sum(baseline_ml) FROM guidelube_events WHERE machine = 'm007'"
                   " AND kind = 'lube' AND time >= %s GROUP BY 1")
        out["year_one_raw_ms"] = median_ms(lambda: c.execute(raw_one, (start,)).fetchall(), 9)
        rows = c.execute("SELECT count(*) FROM guidelube_oil_daily").fetchone()[0]
        size = c.execute("SELECT pg_total_relation_size('guidelube_oil_daily')").fetchone()[0]
        out["rollup_rows"] = float(rows)
        out["rollup_mb"] = float(size) / 2**20
        store.close()
    pg.drop_database(db)
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--machines", type=int, default=500)
    p.add_argument("--days", type=int, default=30)
    p.add_argument("--backlog-days", type=int, default=3)
    p.add_argument("--live-rate", type=float, default=3000.0,
                   help="events/s the publisher keeps to after the backlog")
    p.add_argument("--ingest-events", type=int, default=100_000)
    p.add_argument("--year-raw-machines", type=int, default=20)
    p.add_argument("--only-load", action="store_true", help="the broker load and its check only")
    p.add_argument("--no-load", action="store_true", help="ingest, month and year only")
    p.add_argument("--only-year", action="store_true", help="the year's queries only")
    p.add_argument("--peer-tree", type=Path,
                   help="a checkout of the previous code (e.g. `git archive COMMIT tools"
                   " firmware_py | tar -x -C DIR`): its `fleet oil` timed beside this one's")
    a = p.parse_args()
    res: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as tmp, PgCluster(durable=True) as pg:
        if a.only_year:
            before = load_now()
            res["year"] = {**bench_year(pg, a.year_raw_machines, a.peer_tree),
                           "load": [before, load_now()]}
            print(json.dumps(res, indent=1))
            return 0
        if not a.only_load:
            before = load_now()
            res["ingest"] = {**bench_ingest(pg, a.ingest_events), "load": [before, load_now()]}
            print(json.dumps(res["ingest"]), flush=True)
            before = load_now()
            res["month"] = {**bench_month(pg), "load": [before, load_now()]}
            print(json.dumps(res["month"]), flush=True)
            before = load_now()
            res["year"] = {**bench_year(pg, a.year_raw_machines, a.peer_tree),
                           "load": [before, load_now()]}
            print(json.dumps(res["year"]), flush=True)
        if a.no_load:
            print(json.dumps(res, indent=1))
            return 0
        db = pg.create_database()
        url = pg.url(db)
        before = load_now()
        load = bench_load(pg, url, a.machines, a.days, a.backlog_days, Path(tmp),
                          a.live_rate)
        res["load"] = {k: v for k, v in load.items() if k != "truth"}
        res["load"]["load"] = [before, load_now()]
        print(json.dumps(res["load"]), flush=True)
        res["check"] = check(url, load["truth"], load["published"], load["counts"])
        print(json.dumps(res["check"]), flush=True)
        before = load_now()
        res["reports"] = {**bench_reports(url, a.days), "load": [before, load_now()]}
        print(json.dumps(res["reports"]), flush=True)
    res["machine"] = f"{platform.machine()}, {os.cpu_count()} cores, {platform.python_version()}"
    print(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
