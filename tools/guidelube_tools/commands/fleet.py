"""`guidelube fleet`: keygen, status, watch, record, oil, export, db, push-fis (the fleet
owner's tool).

Registration is argparse only; each handler imports what it needs (paho, rich, psycopg,
matplotlib), so a missing extra is a one-line message naming it.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

from guidelube.errors import GuidelubeError, InputError, MissingExtraError


def _broker_args(p: Any) -> None:
    # here, not in fleet.connection: registration must not import paho
    g = p.add_argument_group("broker")
    g.add_argument(
        "--broker", default="mqtt://127.0.0.1:1883", help="mqtt://HOST:PORT or mqtts://HOST:PORT"
    )
    g.add_argument("--username", help="broker user name")
    g.add_argument("--password", help="broker password (prefer --password-file)")
    g.add_argument("--password-file", help="file whose first line is the password")
    g.add_argument("--ca-file", help="CA certificate for TLS")
    g.add_argument("--cert-file", help="client certificate for TLS")
    g.add_argument("--key-file", help="client key for TLS")


def register(sub: Any) -> None:
    fleet = sub.add_parser(
        "fleet",
        help="fleet status, events, oil reports, model roll-out (tools)",
        description="The fleet owner's view of the boxes through the MQTT broker.",
    )
    fs = fleet.add_subparsers(dest="fleet_command", metavar="SUBCOMMAND")
    fs.required = True

    k = fs.add_parser("keygen", help="make an Ed25519 signing key pair for model updates")
    k.add_argument("--dir", required=True, help="directory for NAME.key and NAME.pem")
    k.add_argument("--name", required=True, help="key name (e.g. signing-2026)")
    k.add_argument("--json", action="store_true", help="machine-readable output")
    k.set_defaults(func=run_keygen)

    s = fs.add_parser("status", help="every machine from its retained state")
    _broker_args(s)
    s.add_argument("--site", default="+", help="one site only (default: all)")
    s.add_argument("--wait", type=float, default=1.5, help="seconds to collect (1.5)")
    s.add_argument("--db", help="fleet store (postgresql:// URL or SQLite file): the last "
                   "recorded state when the broker cannot be reached")
    s.add_argument("--json", action="store_true", help="machine-readable output")
    s.set_defaults(func=run_status)

    w = fs.add_parser("watch", help="print live events")
    _broker_args(w)
    w.add_argument("--site", default="+")
    w.add_argument("--machine", default="+")
    w.add_argument("--kind", default="#", help="lube, alarm, rollout (default: all events)")
    w.add_argument("--count", type=int, help="stop after N events")
    w.add_argument("--duration", type=float, help="stop after N seconds")
    w.add_argument("--json", action="store_true", help="one JSON object per line")
    w.set_defaults(func=run_watch)

    r = fs.add_parser("record", help="store events, telemetry and state in the fleet store")
    _broker_args(r)
    r.add_argument("--db", required=True, help="a postgresql:// URL, or an SQLite file")
    r.add_argument("--group", default="guidelube-recorders", help="shared-subscription group")
    r.add_argument("--site", default="+")
    r.add_argument("--no-share", action="store_true", help="plain subscription (one recorder)")
    r.add_argument(
        "--client-id",
        help="MQTT client id (default: per group and host; give one "
        "to each recorder when several run on one host)",
    )
    r.add_argument("--batch-size", type=int, default=1000,
                   help="commit after this many messages (1000)")
    r.add_argument("--batch-s", type=float, default=0.5,
                   help="or when the batch's first message is this old, s (0.5)")
    r.add_argument("--count", type=int, help="stop after N events")
    r.add_argument("--duration", type=float, help="stop after N seconds")
    r.add_argument("--progress", action="store_true",
                   help="JSON lines of the running counts on stderr: one when subscribed, "
                   "then one per committed batch")
    r.add_argument("--json", action="store_true", help="print the counts as JSON at the end")
    r.set_defaults(func=run_record)

    d = fs.add_parser("db", help="make, migrate and tune the fleet store")
    ds = d.add_subparsers(dest="db_command", metavar="ACTION")
    ds.required = True
    for name, text in (("init", "make the schema (idempotent)"),
                       ("migrate", "bring the schema to this version (idempotent)"),
                       ("info", "schema version, settings, row counts, partitions"),
                       ("prune", "drop what is past its retention now")):
        a = ds.add_parser(name, help=text)
        a.add_argument("--db", required=True, help="a postgresql:// URL, or an SQLite file")
        if name in ("init", "migrate"):
            a.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                           help="a store setting: telemetry_every_s, state_every_s, "
                           "keep_events_days, keep_telemetry_days, keep_state_days, payload")
        a.add_argument("--json", action="store_true", help="machine-readable output")
        a.set_defaults(func=run_db)

    x = fs.add_parser("export", help="recorded events as CSV")
    x.add_argument("--db", required=True, help="the fleet store: postgresql:// URL or SQLite file")
    x.add_argument("--since", default="7d", help="7d, 12h, or an ISO date (default 7d)")
    x.add_argument("--until", help="an ISO date/time (default: now)")
    x.add_argument("--machine", help="one machine only")
    x.add_argument("--kind", choices=("lube", "alarm", "rollout"), help="one kind only")
    x.add_argument("--output", "-o", help="CSV file (default: standard output)")
    x.set_defaults(func=run_export)

    o = fs.add_parser("oil", help="oil per machine per day against the ordinary baseline")
    o.add_argument("--db", required=True, help="the recorder's SQLite file or postgresql:// URL")
    o.add_argument("--since", default="7d", help="7d, 12h, or an ISO date (default 7d)")
    o.add_argument("--machine", help="one machine only")
    o.add_argument("--ordinary-on-s", type=float, default=30.0, help="ordinary ON time (30)")
    o.add_argument("--flow-ml-min", type=float, default=108.0, help="pump flow (108)")
    o.add_argument("--plot", metavar="FILE.png", help="also draw a bar chart")
    o.add_argument("--json", action="store_true", help="machine-readable output")
    o.set_defaults(func=run_oil)

    p = fs.add_parser("push-fis", help="sign a model and roll it out, machine by machine")
    _broker_args(p)
    p.add_argument("model", help="FIS JSON file, or a signed envelope (with --envelope)")
    p.add_argument("--envelope", action="store_true", help="MODEL is an already signed envelope")
    p.add_argument("--key", help="Ed25519 private key (PEM) to sign with")
    p.add_argument("--version", type=int, help="model version (must grow)")
    p.add_argument("--machine-type", help="the machine type it is for")
    p.add_argument("--model-id", help="model id (default: the file's name)")
    p.add_argument("--expires-days", type=float, default=30.0)
    p.add_argument("--machine", action="append", default=[], help="a machine id (repeatable)")
    p.add_argument("--machines", help="comma-separated machine ids")
    p.add_argument("--pattern", help="shell pattern over known machine ids, e.g. 'lathe-*'")
    p.add_argument("--site", default="+")
    p.add_argument("--canary", help="push to this machine first, alone")
    p.add_argument("--timeout", type=float, default=30.0, help="seconds to wait per reply")
    g = p.add_argument_group(
        "validation gate",
        "refuse to push a model that fails on held-out data (as `guidelube fis check --data`)",
    )
    g.add_argument("--gate-data", metavar="CSV", help="held-out data the model must pass")
    g.add_argument("--gate-target", metavar="COL", help="the CSV column of the measured output")
    g.add_argument("--gate-inputs", metavar="A,B,C", help="the CSV columns of the model's inputs")
    g.add_argument("--gate-config", metavar="FILE",
                   help="levels and margin from this config's [control] (default: built-in)")
    g.add_argument("--max-mape", type=float, metavar="PCT", help="refuse above this MAPE, %%")
    g.add_argument("--max-too-low", type=int, metavar="N",
                   help="refuse a friction model with more than N rows a level too low")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=run_push)


def _opts(args: argparse.Namespace) -> Any:
    from guidelube_tools.fleet.connection import BrokerOptions

    return BrokerOptions.from_args(args)


def run_keygen(args: argparse.Namespace) -> int:
    from guidelube.signing import generate_keypair, key_id, load_public_key

    private, public = generate_keypair(args.dir, args.name)
    kid = key_id(load_public_key(public))
    if args.json:
        print(json.dumps({"private_key": str(private), "public_key": str(public), "key_id": kid}))
    else:
        print(
            f"wrote {private} (keep secret) and {public} (copy to the boxes' trust store); key id {kid}"
        )
    return 0


def run_status(args: argparse.Namespace) -> int:
    from guidelube_tools.fleet.status import collect_states, status_rows, to_json

    try:
        states = collect_states(_opts(args), site=args.site, wait_s=args.wait)
        source = "broker"
    except GuidelubeError as exc:
        if not args.db:
            raise
        from guidelube_tools.fleet.status import stored_states

        states = stored_states(args.db, site=args.site)
        source = "store"
        print(f"guidelube: {exc}; the last recorded state from {_redacted(args.db)} follows",
              file=sys.stderr)
    rows = status_rows(states)
    for r in rows:
        r["source"] = source
    if args.json:
        print(to_json(rows))
        return 0
    try:
        from rich.console import Console
    except ImportError:
        raise MissingExtraError("fleet status", "rich") from None
    Console().print(status_table(rows))
    return 0


def status_table(rows: list[dict[str, Any]]) -> Any:
    """The fleet status as a rich Table. The models column holds one model a line and is
    never narrower than its longest line: at 80 columns the other columns wrap, and a
    model's version (what the column is for) is never cut to `current…`."""
    from rich.table import Table

    table = Table(title=f"{len(rows)} machine(s)")
    cells = []
    for r in rows:
        cells.append("\n".join(
            f"{k} {v[2]}{' (trial)' if v[1] == 'trial' else ''}" for k, v in r["models"].items()
        ) or "-")
    widest = max((len(line) for c in cells for line in c.splitlines()), default=6)
    for col in ("site", "machine", "online", "mode", "models", "alarms", "oil today",
                "refill in"):
        if col == "models":
            table.add_column(col, min_width=min(widest, 40), overflow="fold")
        else:
            table.add_column(col, overflow="fold")
    for r, models in zip(rows, cells, strict=True):
        oil = r["oil_today_ml"]
        refill = r.get("refill_days")
        table.add_row(
            r["site"],
            r["machine"],
            "yes" if r["online"] else "[red]no[/red]",
            str(r["mode"] or "-")
            + (
                f" ({r['effective_mode']})"
                if r["effective_mode"] and r["effective_mode"] != r["mode"]
                else ""
            ),
            models,
            ", ".join(r["alarms"]) or "-",
            f"{oil:.1f} ml" if isinstance(oil, int | float) else "-",
            f"{refill:.1f} d" if isinstance(refill, int | float) else "-",
        )
    return table


def run_watch(args: argparse.Namespace) -> int:
    import queue

    from guidelube.mqtt import topics

    from guidelube_tools.fleet.connection import FleetClient

    inbox: queue.Queue[tuple[str, bytes]] = queue.Queue()
    client = FleetClient(_opts(args), lambda m: inbox.put((m.topic, bytes(m.payload))))
    seen = 0
    try:
        client.subscribe(f"{topics.ROOT}/{args.site}/{args.machine}/event/{args.kind}")
        end = time.monotonic() + args.duration if args.duration else None
        while args.count is None or seen < args.count:
            if end is not None and time.monotonic() >= end:
                break
            try:
                topic, payload = inbox.get(timeout=0.1)
            except queue.Empty:
                continue
            seen += 1
            try:
                body = json.loads(payload)
            except ValueError:
                body = {"unparsed": payload[:200].decode("utf-8", "replace")}
            parsed = topics.parse(topic)
            kind = parsed.name if parsed else "?"
            if args.json:
                print(json.dumps({"topic": topic, "kind": kind, "event": body}), flush=True)
            else:
                print(_one_line(topic, kind, body), flush=True)
    finally:
        client.close()
    return 0


def _one_line(topic: str, kind: str | None, body: Any) -> str:
    if not isinstance(body, dict):
        return f"{topic} {body!r}"
    t = body.get("time")
    when = time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime(t)) if isinstance(t, int | float) else "?"
    head = f"{when} {body.get('machine', '?')} #{body.get('seq', '?')} {kind}"
    if kind == "lube":
        return f"{head} mode={body.get('mode')} level={body.get('level')} pri_s={body.get('pri_s')} oil_ml={body.get('oil_ml')}"
    if kind == "alarm":
        return f"{head} {body.get('code')} {body.get('state')}: {body.get('message', '')}"
    if kind == "rollout":
        return f"{head} {body.get('action')} {body.get('slot')} v{body.get('version')} {body.get('reason') or ''}".rstrip()
    return f"{head} {json.dumps(body)}"


def run_record(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from guidelube_tools.fleet.record import open_store, record

    if args.batch_size < 1 or not args.batch_s > 0:
        raise InputError("--batch-size must be >= 1 and --batch-s > 0")
    opts = _opts(args)
    if args.client_id:
        opts = replace(opts, client_id=args.client_id)
    store = open_store(args.db)
    # SIGTERM (systemd stop) and Ctrl-C end the loop between messages: the batch in hand is
    # committed and acknowledged, never half-written
    import signal
    import threading

    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_a: stop.set())
                for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        counts = record(
            opts,
            store,
            stop=stop,
            group=args.group,
            site=args.site,
            shared=not args.no_share,
            max_events=args.count,
            duration_s=args.duration,
            batch_size=args.batch_size,
            batch_s=args.batch_s,
            on_counts=(lambda c: print(json.dumps(c), file=sys.stderr, flush=True))
            if args.progress else None,
        )
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        store.close()
    if args.json:
        print(json.dumps(counts))
    else:
        print(
            f"stored {counts['stored']} event(s), {counts['duplicates']} duplicate(s), "
            f"{counts['ignored']} ignored; {counts['telemetry']} telemetry and "
            f"{counts['states']} state sample(s); {counts['batches']} batch(es)"
        )
    return 0


def _redacted(db: str) -> str:
    from guidelube_tools.fleet.store import redact

    return redact(db)


def _open_existing(db: str) -> Any:
    """The store for a report: an SQLite file must exist, a schema must be there."""
    from guidelube_tools.fleet.store import is_postgres, open_store

    if not is_postgres(db) and not Path(db).exists():
        raise InputError(f"--db {db}: no such file (run `guidelube fleet record` first)")
    return open_store(db, create=False)


def run_db(args: argparse.Namespace) -> int:
    from guidelube_tools.fleet.store import open_store, parse_setting

    values: dict[str, str] = {}
    for item in getattr(args, "set", []):
        name, sep, value = item.partition("=")
        if not sep:
            raise InputError(f"--set {item!r}: give NAME=VALUE")
        values[name.strip()] = parse_setting(name.strip(), value.strip())
    if args.db_command in ("init", "migrate"):
        store = open_store(args.db, create=False, check=False)
        try:
            before = store.version()
            if args.db_command == "init":
                after = store.init()
            else:
                before, after = store.migrate()
            if values:
                store.set_settings(values)
            out: dict[str, Any] = {"schema_before": before, "schema": after,
                                   "settings": store.read_settings()}
        finally:
            store.close()
        if args.json:
            print(json.dumps(out))
        else:
            what = ("already at" if before == after else
                    "made" if before == 0 else f"migrated from {before} to")
            print(f"{_redacted(args.db)}: fleet store {what} schema version {after}")
        return 0
    store = _open_existing(args.db)
    try:
        if args.db_command == "prune":
            dropped = store.prune(time.time())
            out = {"dropped": dropped}
        else:
            out = {"schema": store.version(), "settings": store.settings,
                   "rows": store.counts()}
            if hasattr(store, "partitions"):
                out["partitions"] = [p for _t, p in store.partitions()]
    finally:
        store.close()
    if args.json:
        print(json.dumps(out))
    elif args.db_command == "prune":
        print("dropped: " + (", ".join(out["dropped"]) or "nothing"))
    else:
        for k, v in out.items():
            print(f"{k}: {v}")
    return 0


def run_export(args: argparse.Namespace) -> int:
    import csv

    from guidelube_tools.fleet.oil import parse_since

    now = time.time()
    since = parse_since(args.since, now)
    until = parse_since(args.until, now) if args.until else None
    store = _open_existing(args.db)
    header = ["time_utc", "time", "site", "machine", "kind", "seq", "event_id", "mode",
              "level", "oil_ml", "baseline_ml", "run_s", "payload"]
    try:
        out = open(args.output, "w", newline="", encoding="utf-8") if args.output else sys.stdout  # noqa: SIM115
    except OSError as exc:
        store.close()
        raise InputError(f"--output {args.output}: {exc.strerror}") from None
    n = 0
    try:
        w = csv.writer(out)
        w.writerow(header)
        for row in store.events(since, until, args.machine, args.kind):
            t = float(row[0])
            w.writerow([time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(t))
                        + f".{int(round((t % 1) * 1000)) % 1000:03d}Z", repr(t),
                        *["" if v is None else v for v in row[1:]]])
            n += 1
    finally:
        store.close()
        if args.output:
            out.close()
    if args.output:
        print(f"wrote {n} event(s) to {args.output}", file=sys.stderr)
    return 0


def run_oil(args: argparse.Namespace) -> int:
    from guidelube_tools.fleet.oil import oil_report, parse_since, plot

    if args.ordinary_on_s <= 0 or args.flow_ml_min <= 0:
        raise InputError("--ordinary-on-s and --flow-ml-min must be > 0")
    since = parse_since(args.since, time.time())
    store = _open_existing(args.db)
    try:
        rows = oil_report(
            store,
            since,
            ordinary_on_s=args.ordinary_on_s,
            flow_ml_min=args.flow_ml_min,
            machine=args.machine,
        )
    finally:
        store.close()
    if args.plot:
        plot(rows, args.plot)
    if args.json:
        # one row a line, by the C encoder: indent= takes json's pure-Python encoder, which
        # was most of the command's own time for 30 days of 500 machines (15,000 rows)
        encode = json.JSONEncoder().encode
        sys.stdout.write("[\n" + ",\n".join(map(encode, rows)) + "\n]\n" if rows else "[]\n")
        return 0
    try:
        from rich.console import Console
        from rich.table import Table
    except ImportError:
        raise MissingExtraError("fleet oil", "rich") from None
    table = Table(title="Oil per machine per day (UTC) against ordinary mode")
    for col in ("machine", "day", "modes", "oil ml", "ordinary ml", "saved ml", "saved %"):
        table.add_column(col, justify="left" if col in ("machine", "day", "modes")
                         else "right")
    for r in rows:
        table.add_row(
            r["machine"],
            r["day"],
            ", ".join(f"{k} {n}" for k, n in sorted(r["modes"].items())),
            f"{r['oil_ml']:.1f}",
            f"{r['baseline_ml']:.1f}",
            f"{r['saved_ml']:.1f}",
            f"{r['saved_pct']:.1f}",
        )
    Console().print(table)
    # below the table, one line each: a table this wide wraps on an 80-column terminal
    shadow = [r for r in rows if r["shadow_saving_pct"] is not None]
    if shadow:
        print("shadow mode (the timer pumped; what smart would have saved):")
    for r in shadow:
        print(f"  {r['machine']} {r['day']}: {r['shadow_saving_ml']:.1f} ml of "
              f"{r['shadow_pumped_ml']:.1f} ml ({r['shadow_saving_pct']:.1f} % less) in "
              f"{r['shadow_cycles']} decided shadow cycles")
    if args.plot:
        print(f"plot written to {args.plot}")
    return 0


def run_push(args: argparse.Namespace) -> int:
    from guidelube_tools.fleet.push import known_machines, push_envelope, resolve_targets

    _gate_options(args)
    envelope = _envelope_for(args)
    _gate(args, envelope)
    opts = _opts(args)
    machines = list(args.machine) + [
        m.strip() for m in (args.machines or "").split(",") if m.strip()
    ]
    targets = resolve_targets(known_machines(opts, site=args.site), machines, args.pattern)
    if args.json:
        results = push_envelope(opts, envelope, targets, canary=args.canary, timeout_s=args.timeout)
    else:
        try:
            from rich.progress import Progress
        except ImportError:
            raise MissingExtraError("fleet push-fis", "rich") from None
        with Progress(transient=False) as progress:
            task = progress.add_task("pushing", total=len(targets))

            def step(r: Any) -> None:
                progress.update(
                    task, advance=1, description=f"{r.machine}: {'ok' if r.ok else 'FAILED'}"
                )

            results = push_envelope(
                opts, envelope, targets, canary=args.canary, timeout_s=args.timeout, progress=step
            )
    failed = [r for r in results if not r.ok]
    skipped = len(targets) - len(results)
    if args.json:
        print(
            json.dumps(
                {"ok": not failed, "results": [r.to_dict() for r in results], "skipped": skipped}
            )
        )
    else:
        for r in results:
            print(f"{r.site}/{r.machine}: {'ok' if r.ok else 'FAILED'}: {r.detail}")
        if skipped:
            print(f"{skipped} machine(s) not attempted after the failure")
    if failed:
        f = failed[0]
        print(f"guidelube: push stopped: {f.site}/{f.machine}: {f.detail}", file=sys.stderr)
        return 1
    return 0


def _envelope_for(args: argparse.Namespace) -> dict[str, Any]:
    path = Path(args.model)
    try:
        body = path.read_bytes()
    except OSError as exc:
        raise InputError(f"{path}: cannot read: {exc.strerror}") from None
    if args.envelope:
        try:
            env: dict[str, Any] = json.loads(body)
        except ValueError:
            raise InputError(f"{path}: not a JSON envelope") from None
        return env
    missing = [
        o
        for o, v in (
            ("--key", args.key),
            ("--version", args.version),
            ("--machine-type", args.machine_type),
        )
        if v is None
    ]
    if missing:
        raise InputError(
            f"signing needs {', '.join(missing)} (or give a signed envelope with --envelope)"
        )
    from datetime import UTC, datetime, timedelta

    from guidelube.fis import parse_fis_bytes
    from guidelube.rollout import check_fis_model
    from guidelube.signing import Manifest, load_private_key, sha256_hex, sign_envelope

    model = parse_fis_bytes(body, str(path))
    if model.role not in ("friction", "current"):
        raise GuidelubeError(f"{path}: role {model.role!r} is neither friction nor current")
    now = datetime.now(UTC)
    fields: dict[str, Any] = dict(
        model_id=args.model_id or model.name,
        role=model.role,
        axis=model.axis,
        version=args.version,
        machine_type=args.machine_type,
        created=now,
        expires=now + timedelta(days=args.expires_days),
    )
    check_fis_model(body, Manifest.model_validate({**fields, "sha256": sha256_hex(body)}))
    return sign_envelope(body, load_private_key(args.key), **fields)


def _gate_options(args: argparse.Namespace) -> None:
    gate_opts = (args.gate_target, args.gate_inputs, args.gate_config, args.max_mape,
                 args.max_too_low)
    if args.gate_data is None:
        if any(v is not None for v in gate_opts):
            raise InputError("fleet push-fis: the gate options go with --gate-data CSV")
        return
    if not args.gate_target:
        raise InputError("fleet push-fis: --gate-data needs --gate-target COL")
    if args.max_mape is None and args.max_too_low is None:
        raise InputError("fleet push-fis: --gate-data needs --max-mape PCT or --max-too-low N")


def _gate(args: argparse.Namespace, envelope: dict[str, Any]) -> None:
    """The validation gate, before anything is sent: the model inside the envelope against
    --gate-data; refused (exit 1) above --max-mape or --max-too-low."""
    if args.gate_data is None:
        return
    import base64
    import binascii

    from guidelube.commands.fis import measure_against_data
    from guidelube.fis import parse_fis_bytes
    from guidelube.fis.gate import GateFailed

    try:
        body = base64.b64decode(str(envelope.get("model_b64", "")), validate=True)
    except (binascii.Error, ValueError):
        raise InputError(f"{args.model}: the envelope's model_b64 is not base64") from None
    model = parse_fis_bytes(body, str(args.model))
    report = measure_against_data(
        model, Path(args.gate_data), args.gate_target, args.gate_inputs,
        Path(args.gate_config) if args.gate_config else None, command="fleet push-fis",
    )
    problems = []
    if args.max_mape is not None and not report["mape_pct"] <= args.max_mape:
        problems.append(f"MAPE {report['mape_pct']:.4g} % on {args.gate_data} is above "
                        f"--max-mape {args.max_mape:g} %")
    levels = report["levels"]
    if args.max_too_low is not None:
        if levels is None:
            raise InputError("fleet push-fis: --max-too-low applies to a friction model only")
        if levels["too_low"] > args.max_too_low:
            problems.append(f"{levels['too_low']} of {report['rows']} rows a level too low on "
                            f"{args.gate_data}, above --max-too-low {args.max_too_low}")
    if problems:
        raise GateFailed(f"push refused, nothing sent: {args.model}: " + "; ".join(problems))
