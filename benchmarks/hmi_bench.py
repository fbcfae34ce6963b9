"""The web page's footprint and pace.

Footprint: resident memory and CPU of `guidelube run` with [hmi] (and a client on its
pages) against the same controller without [hmi], in one run, side by side, each with its
own simulator (the relay is each controller's alone).

Pace (issue 29): 10 keep-alive clients on GET /api/state as fast as they can, first
against the controller's page, then against the floor, in the same run: a standard-library
ThreadingHTTPServer (HTTP/1.1 keep-alive, TCP_NODELAY) in its own process serving the same
bytes (the page's /api/state body, fetched once). Requests/s, answers other than 200,
latency percentiles, the controller's CPU over the load, and the poll timing during it
(the `time` of every snapshot the clients saw: the loop's polls, as the page showed them).
The clients are raw sockets in 2 processes (5 connections each), so the client's own
interpreter is not the bottleneck.

    .venv/bin/python benchmarks/hmi_bench.py [--seconds 60] [--load-seconds 20]

The client logs in once, then every second fetches the Now page, its live fragment,
/api/state and the History page (the SVG chart and the database reads): an operator's
tablet left open, a little busier than one. Memory: VmRSS and VmHWM from
/proc/PID/status after the run. CPU: utime + stime from /proc/PID/stat over the run.
"""

from __future__ import annotations

import argparse
import http.server
import json
import os
import platform
import re
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import urllib.error
import urllib.parse
import urllib.request
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "tests"))
from controller_support import sim_controller_data, toml_dumps  # noqa: E402
from procstat import cpu_s, mem_kib  # noqa: E402


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def start(tmp: Path, name: str, hmi_port: int | None) -> tuple[subprocess.Popen, subprocess.Popen]:
    sim = subprocess.Popen([sys.executable, "-m", "guidelube.cli", "sim", "--port", "0"],
                           stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    assert sim.stdout is not None
    port = int(sim.stdout.readline().strip().rsplit(":", 1)[1])
    d = tmp / name
    d.mkdir()
    extra = {}
    if hmi_port is not None:
        (d / "pw").write_text("bench\n")
        extra["hmi"] = {"listen": f"127.0.0.1:{hmi_port}", "password_file": str(d / "pw")}
    data = sim_controller_data(d, port, controller={"poll_period_s": 0.5}, **extra)
    cfg = d / "controller.toml"
    cfg.write_text(toml_dumps(data))
    notify = str(d / "notify.sock")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(notify)
    sock.settimeout(30)
    run = subprocess.Popen([sys.executable, "-m", "guidelube.cli", "run", "--config", str(cfg),
                            "--log-level", "warning"], env=dict(os.environ, NOTIFY_SOCKET=notify))
    while not sock.recv(4096).startswith(b"READY=1"):
        pass
    sock.close()
    return sim, run


class Client:
    def __init__(self, port: int) -> None:
        self.base = f"http://127.0.0.1:{port}"
        self.cookie = ""
        self.latency_ms: list[float] = []

    def get(self, path: str) -> bytes:
        req = urllib.request.Request(self.base + path, headers={"Cookie": self.cookie})
        t0 = time.perf_counter()
        with urllib.request.urlopen(req, timeout=10) as r:
            body = r.read()
        if path == "/api/state":
            self.latency_ms.append((time.perf_counter() - t0) * 1000)
        return body

    def login(self) -> None:
        page = self.get("/login").decode()
        token = re.search(r'name=token value="([^"]+)"', page).group(1)  # type: ignore[union-attr]
        body = urllib.parse.urlencode({"token": token, "password": "bench"}).encode()

        class NoRedirect(urllib.request.HTTPRedirectHandler):
            def redirect_request(self, *a: object, **k: object) -> None:
                return None

        opener = urllib.request.build_opener(NoRedirect)
        try:
            opener.open(urllib.request.Request(self.base + "/login", data=body), timeout=10)
        except urllib.error.HTTPError as exc:  # the 303 itself
            self.cookie = exc.headers["Set-Cookie"].split(";")[0]


REQUEST = b"GET /api/state HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n"


def client_main(port: int, connections: int, seconds: float, rate: float = 0.0) -> None:
    """One load process: `connections` keep-alive sockets, one request in flight each,
    selectors-driven; prints one JSON line of what it saw. `rate` > 0: each socket asks at
    most that many times a second (paced: the next request at its slot, not at the
    answer), else as fast as it is answered."""
    import selectors

    sel = selectors.DefaultSelector()
    state: dict[socket.socket, dict[str, object]] = {}
    latencies: list[float] = []
    statuses: dict[int, int] = {}
    times: set[float] = set()
    errors = 0
    for _ in range(connections):
        s = socket.create_connection(("127.0.0.1", port))
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        s.setblocking(False)
        sel.register(s, selectors.EVENT_READ)
        state[s] = {"buf": b"", "t0": time.perf_counter()}
        s.send(REQUEST)
    end = time.perf_counter() + seconds
    waiting: dict[socket.socket, float] = {}  # paced: the socket's next slot
    while time.perf_counter() < end:
        if waiting:
            now = time.perf_counter()
            for s, due in list(waiting.items()):
                if due <= now:
                    del waiting[s]
                    state[s]["t0"] = now
                    s.send(REQUEST)
        timeout = 0.5 if not waiting else max(0.0, min(waiting.values()) - time.perf_counter())
        for key, _ in sel.select(timeout):
            s = key.fileobj  # type: ignore[assignment]
            st = state[s]
            try:
                data = s.recv(262144)
            except (BlockingIOError, InterruptedError):
                continue
            except OSError:
                data = b""
            if not data:  # closed by the server: count it, connect again
                errors += 1
                sel.unregister(s)
                s.close()
                del state[s]
                s = socket.create_connection(("127.0.0.1", port))
                s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                s.setblocking(False)
                sel.register(s, selectors.EVENT_READ)
                state[s] = {"buf": b"", "t0": time.perf_counter()}
                s.send(REQUEST)
                continue
            buf = st["buf"] + data  # type: ignore[operator]
            while True:
                end_head = buf.find(b"\r\n\r\n")
                if end_head < 0:
                    break
                head = buf[:end_head] + b"\r\n"
                i = head.lower().find(b"content-length:")
                length = int(head[i + 15:head.find(b"\r\n", i)]) if i >= 0 else 0
                if len(buf) < end_head + 4 + length:
                    break
                body = buf[end_head + 4:end_head + 4 + length]
                status = int(head[9:12])
                statuses[status] = statuses.get(status, 0) + 1
                now = time.perf_counter()
                latencies.append(now - st["t0"])  # type: ignore[operator]
                if status == 200:
                    j = body.find(b'"time": ')
                    if j >= 0:
                        times.add(float(body[j + 8:body.find(b",", j)]))
                buf = buf[end_head + 4 + length:]
                if rate > 0:
                    slot = float(st.get("slot", now)) + 1.0 / rate  # type: ignore[arg-type]
                    st["slot"] = slot = max(slot, now - 1.0 / rate)
                    waiting[s] = slot
                    break
                st["t0"] = now
                s.send(REQUEST)
            st["buf"] = buf
    for s in state:
        s.close()
    latencies.sort()
    print(json.dumps({"statuses": statuses, "closed": errors, "n": len(latencies),
                      "lat_ms": [x * 1000 for x in latencies[:: max(1, len(latencies) // 5000)]],
                      "times": sorted(times)}))


def floor_main(body_file: str, port_file: str) -> None:
    """The floor: ThreadingHTTPServer, HTTP/1.1 keep-alive, TCP_NODELAY, the same bytes."""
    body = Path(body_file).read_bytes()

    class Handler(http.server.BaseHTTPRequestHandler):
        protocol_version = "HTTP/1.1"

        def setup(self) -> None:
            super().setup()
            self.connection.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

        def do_GET(self) -> None:  # noqa: N802 - stdlib name
            self.send_response(200)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *args: object) -> None:
            pass

    class Server(http.server.ThreadingHTTPServer):
        daemon_threads = True

        def handle_error(self, request: object, client_address: object) -> None:
            pass  # a client closing at the end of its run: not a result

    server = Server(("127.0.0.1", 0), Handler)
    Path(port_file).write_text(str(server.server_address[1]))
    server.serve_forever()


def load(port: int, seconds: float, pid: int | None, rate: float = 0.0) -> dict[str, object]:
    """10 keep-alive clients (2 processes x 5) on /api/state for `seconds` (`rate`: each at
    most that many requests a second)."""
    c0 = cpu_s(pid) if pid else 0.0
    t0 = time.monotonic()
    procs = [subprocess.Popen([sys.executable, __file__, "--client", str(port), "5",
                               str(seconds), str(rate)], stdout=subprocess.PIPE, text=True)
             for _ in range(2)]
    outs = [json.loads(p.communicate()[0]) for p in procs]
    window = time.monotonic() - t0
    cpu = (cpu_s(pid) - c0) / window * 100 if pid else None
    statuses: dict[str, int] = {}
    lat: list[float] = []
    times: set[float] = set()
    for o in outs:
        for k, v in o["statuses"].items():
            statuses[k] = statuses.get(k, 0) + v
        lat += o["lat_ms"]
        times.update(o["times"])
    lat.sort()
    n = sum(o["n"] for o in outs)
    ts = sorted(times)
    gaps = [b - a for a, b in zip(ts, ts[1:], strict=False)]
    return {"rps": n / seconds, "n": n, "statuses": statuses,
            "closed": sum(o["closed"] for o in outs),
            "p50": lat[len(lat) // 2], "p99": lat[int(len(lat) * 0.99)], "max": lat[-1],
            "cpu": cpu, "polls": len(ts), "max_gap": max(gaps) if gaps else None}


def calm(port: int, seconds: float, pid: int) -> dict[str, object]:
    """The poll timing without load: one keep-alive client asking 20 times a second."""
    import http.client

    c0, t0 = cpu_s(pid), time.monotonic()
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    times, lat, statuses = set(), [], {}
    while time.monotonic() - t0 < seconds:
        t1 = time.perf_counter()
        conn.request("GET", "/api/state")
        r = conn.getresponse()
        body = r.read()
        lat.append((time.perf_counter() - t1) * 1000)
        statuses[str(r.status)] = statuses.get(str(r.status), 0) + 1
        if r.status == 200:
            times.add(json.loads(body)["time"])
        time.sleep(0.05)
    conn.close()
    window = time.monotonic() - t0
    ts = sorted(times)
    gaps = [b - a for a, b in zip(ts, ts[1:], strict=False)]
    lat.sort()
    return {"rps": len(lat) / window, "n": len(lat), "statuses": statuses, "closed": 0,
            "p50": lat[len(lat) // 2], "p99": lat[int(len(lat) * 0.99)], "max": lat[-1],
            "cpu": (cpu_s(pid) - c0) / window * 100, "polls": len(ts),
            "max_gap": max(gaps) if gaps else None}


def publish_cost_us(ticks: int = 2000) -> tuple[float, float]:
    """The loop's side: one SnapshotBox.publish against one tick of the loop itself, in
    process (the tests' scripted machine with the base config: 5 signals, SimulatedClock)."""
    from controller_support import ScriptedMachine, base_config
    from guidelube.clock import SimulatedClock
    from guidelube.controller.loop import Controller
    from guidelube.controller.models import ModelSet
    from guidelube.hmi.snapshot import SnapshotBox
    from guidelube.state import StateStore

    tmp = Path(tempfile.mkdtemp(prefix="hmi-bench-publish-"))
    cfg = base_config(tmp)
    clock = SimulatedClock(1_800_000_000.0)
    ctl = Controller(cfg, ScriptedMachine(clock), clock, StateStore(cfg.state.db_path),
                     ModelSet.load(cfg.models))
    ctl.start()
    try:
        for _ in range(100):
            ctl.step()
            clock.advance(1.0)
        box = SnapshotBox()
        t0 = time.perf_counter()
        for _ in range(ticks):
            box.publish(ctl)
        publish = (time.perf_counter() - t0) / ticks
        t0 = time.perf_counter()
        for _ in range(ticks):
            ctl.step()
            clock.advance(1.0)
        tick = (time.perf_counter() - t0) / ticks
    finally:
        ctl.close()
    return publish * 1e6, tick * 1e6


def main() -> int:
    if len(sys.argv) > 1 and sys.argv[1] == "--client":
        client_main(int(sys.argv[2]), int(sys.argv[3]), float(sys.argv[4]),
                    float(sys.argv[5]) if len(sys.argv) > 5 else 0.0)
        return 0
    if len(sys.argv) > 1 and sys.argv[1] == "--floor":
        floor_main(sys.argv[2], sys.argv[3])
        return 0
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--load-seconds", type=float, default=20.0)
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="hmi-bench-"))
    hmi_port = free_port()
    procs = []
    try:
        sim_a, bare = start(tmp, "bare", None)
        sim_b, with_hmi = start(tmp, "hmi", hmi_port)
        procs = [bare, with_hmi, sim_a, sim_b]
        client = Client(hmi_port)
        for _ in range(100):  # READY comes before the first poll's snapshot
            try:
                client.get("/api/state")
                break
            except urllib.error.HTTPError:
                time.sleep(0.1)
        client.latency_ms.clear()
        client.login()
        c0 = {p.pid: cpu_s(p.pid) for p in (bare, with_hmi)}
        t0 = time.monotonic()
        pages = 0
        while time.monotonic() - t0 < args.seconds:
            for path in ("/", "/now/fragment", "/api/state", "/history", "/actions"):
                client.get(path)
                pages += 1
            time.sleep(max(0.0, 1.0 - (time.monotonic() - t0) % 1.0))
        window = time.monotonic() - t0
        cpu = {p.pid: (cpu_s(p.pid) - c0[p.pid]) / window * 100 for p in (bare, with_hmi)}
        mem = {p.pid: mem_kib(p.pid) for p in (bare, with_hmi)}
        pace = {}
        if args.load_seconds > 0:
            bare.terminate()  # the pace runs alone with its simulator
            bare.wait(15)
            body = tmp / "state.json"
            body.write_bytes(client.get("/api/state"))
            port_file = tmp / "floor.port"
            floor = subprocess.Popen([sys.executable, __file__, "--floor", str(body),
                                      str(port_file)])
            procs.append(floor)
            while not port_file.exists() or not port_file.read_text():
                time.sleep(0.05)
            floor_port = int(port_file.read_text())
            pace["page, calm (1 client, 20 req/s)"] = calm(hmi_port, args.load_seconds / 2,
                                                           with_hmi.pid)
            pace["page"] = load(hmi_port, args.load_seconds, with_hmi.pid)
            # the polls while the floor is loaded: the same machine load, the page idle
            beside: dict[str, dict[str, object]] = {}
            sampler = threading.Thread(target=lambda: beside.update(
                r=calm(hmi_port, args.load_seconds, with_hmi.pid)))
            sampler.start()
            pace["floor"] = load(floor_port, args.load_seconds, floor.pid)
            sampler.join()
            pace["page beside the floor's load (1 client, 20 req/s)"] = beside["r"]
            pace["page again"] = load(hmi_port, args.load_seconds, with_hmi.pid)
            # the target's pace (issue 29: 2,000 requests/s, the controller under 20 % of
            # a core): 10 clients at 200 a second each, and the floor at the same pace
            pace["page at 2,000 requests/s (10 x 200/s)"] = load(
                hmi_port, args.load_seconds, with_hmi.pid, rate=200.0)
            pace["floor at 2,000 requests/s (10 x 200/s)"] = load(
                floor_port, args.load_seconds, floor.pid, rate=200.0)
    finally:
        for p in procs:  # the controllers first: their relay OFF needs their simulator
            if p.poll() is None:
                p.terminate()
                p.wait(15)
    a, b = mem[bare.pid], mem[with_hmi.pid]
    lat = sorted(client.latency_ms)
    print(f"machine: {platform.node()} {platform.machine()} {os.cpu_count()} CPUs, "
          f"Python {platform.python_version()}, load {os.getloadavg()[0]:.1f}")
    print(f"run: {window:.0f} s, {pages} page requests to the [hmi] controller")
    print("| measure | without [hmi] | with [hmi] + client | difference | ratio |")
    print("|---|---:|---:|---:|---:|")
    for key, label in (("VmRSS", "resident memory at the end (VmRSS)"),
                       ("VmHWM", "peak resident memory (VmHWM)")):
        print(f"| {label} | {a[key] / 1024:.1f} MiB | {b[key] / 1024:.1f} MiB | "
              f"{(b[key] - a[key]) / 1024:+.1f} MiB | {b[key] / a[key]:.2f} |")
    print(f"| CPU over the run | {cpu[bare.pid]:.2f} % | {cpu[with_hmi.pid]:.2f} % | "
          f"{cpu[with_hmi.pid] - cpu[bare.pid]:+.2f} points | "
          f"{cpu[with_hmi.pid] / max(cpu[bare.pid], 1e-9):.2f} |")
    print(f"/api/state latency: median {statistics.median(lat):.1f} ms, "
          f"max {lat[-1]:.1f} ms over {len(lat)} requests")
    if pace:
        print(f"pace: 10 keep-alive clients on GET /api/state, {args.load_seconds:.0f} s each, "
              f"body {len(body.read_bytes())} bytes")
        print("| server | requests/s | answers | closed | p50 ms | p99 ms | max ms | "
              "server CPU (% of a core) | CPU per request | polls seen | largest poll gap |")
        print("|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|")
        for name, r in pace.items():
            cpu_text = f"{r['cpu']:.0f} %" if r["cpu"] is not None else "-"
            gap = f"{r['max_gap']:.3f} s" if r["max_gap"] is not None else "-"
            per = f"{r['cpu'] * 1e4 / r['rps']:.0f} us" if r["cpu"] is not None else "-"
            print(f"| {name} | {r['rps']:.0f} | {r['statuses']} | {r['closed']} | "
                  f"{r['p50']:.2f} | {r['p99']:.2f} | {r['max']:.1f} | {cpu_text} | {per} | "
                  f"{r['polls']} | {gap} |")
        best = max(pace["page"]["rps"], pace["page again"]["rps"])  # type: ignore[type-var]
        print(f"ratio page / floor: {pace['page']['rps'] / pace['floor']['rps']:.2f} and "
              f"{pace['page again']['rps'] / pace['floor']['rps']:.2f} (best {best:.0f} req/s)")
    publish, tick = publish_cost_us()
    print(f"snapshot publish: {publish:.0f} us per tick, against {tick:.0f} us for the tick "
          f"itself (scripted machine, no Modbus; ratio {publish / tick:.2f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
