"""Oil per machine per day from the fleet store's daily rollup, against the ordinary-mode
baseline.

The baseline is what the maker's timer would have pumped in the same machine time: each
lube event carries `run_s` (the machine time since the box's previous event) and
`baseline_ml` (the timer's oil in it: ON ordinary_on_s every ordinary_on_s + ordinary_off_s
at the pump's flow, the box's own settings). Counting 54 ml per recorded cycle instead
would credit smart mode with nothing when it lubricates less often, and with a loss when an
idle machine's skipped cycles are not recorded. Events from a box that does not send
`baseline_ml` fall back to one timer cycle each (`baseline` says which was used). Days are
UTC dates of the event times, so that every recorder and every reader agree on them.

Shadow cycles (a box in shadow mode: the timer pumped, smart's would-be decision rode along
as the event's `shadow`) are recorded as their own mode, `shadow`, and a row with shadow
cycles carries the would-be saving: what the timer pumped in its decided shadow cycles
against what smart would have pumped in them, from those days' raw events (the decision is
in the compact payload; a store with `payload = none` cannot say, and the figures are
null). A machine whose shadow days show a steady saving is ready to switch to smart.
"""

from __future__ import annotations

import json
import re
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from guidelube.errors import InputError

from guidelube_tools.fleet.store import PostgresStore, SqliteStore

_SINCE = re.compile(r"^(\d+(?:\.\d+)?)([smhdw])$")
_UNIT_S = {"s": 1, "m": 60, "h": 3600, "d": 86400, "w": 7 * 86400}


def parse_since(text: str, now: float) -> float:
    """'7d', '12h', '30m' or an ISO date/time -> epoch seconds."""
    m = _SINCE.match(text.strip())
    if m:
        return now - float(m.group(1)) * _UNIT_S[m.group(2)]
    try:
        t = datetime.fromisoformat(text)
    except ValueError:
        raise InputError(
            f"--since {text!r}: give a duration like 7d, 12h, 30m or an ISO date"
        ) from None
    if t.tzinfo is None:
        t = t.replace(tzinfo=UTC)
    return t.timestamp()


def oil_report(
    store: PostgresStore | SqliteStore,
    since: float,
    *,
    ordinary_on_s: float = 30.0,
    flow_ml_min: float = 108.0,
    machine: str | None = None,
) -> list[dict[str, Any]]:
    """Per machine and UTC day since `since`: cycles, oil, the ordinary baseline, saved.
    The sums come from the store (its daily rollup, and the raw events of a partial first
    day); only the per-cycle baseline of events without one is added here, because it
    depends on --ordinary-on-s and --flow-ml-min."""
    baseline_per_cycle = ordinary_on_s * flow_ml_min / 60.0
    kinds = {(True, False): "machine time", (False, True): "per cycle",
             (True, True): "machine time + per cycle", (False, False): ""}
    rows = []
    # the store answers column-wise (one MachineDays a machine); the rows are made here
    # because every output of `fleet oil` (its table, --json, --plot) is per machine per
    # day. Plain statements and five round() calls a row (were a comprehension and seven):
    # 15,000 rows for 30 days of 500 machines
    for days in store.oil_days(since, machine):
        m = days.machine
        for (day, cycles, smart, ordinary, shadow, other, oil, base, run_s,
             no_base) in zip(days.day_names(), days.cycles, days.smart, days.ordinary,
                             days.shadow, days.other, days.oil_ml, days.baseline_ml,
                             days.run_s, days.no_baseline, strict=True):
            oil = round(oil, 3)
            exact = base + no_base * baseline_per_cycle
            baseline = round(exact, 3)
            saved = baseline - oil
            modes: dict[str, int] = {}
            if ordinary:
                modes["ordinary"] = ordinary
            if other:
                modes["other"] = other
            if shadow:
                modes["shadow"] = shadow
            if smart:
                modes["smart"] = smart
            rows.append({
                "machine": m, "day": day, "cycles": cycles, "oil_ml": oil,
                "baseline_ml": baseline, "machine_h": round(run_s / 3600.0, 3),
                "modes": modes, "baseline": kinds[(cycles > no_base, bool(no_base))],
                "saved_ml": round(saved, 3),
                "saved_pct": round(100.0 * saved / exact, 1) if exact else 0.0,
                "shadow_cycles": 0, "shadow_pumped_ml": 0.0, "shadow_smart_ml": 0.0,
                "shadow_saving_ml": None, "shadow_saving_pct": None,
            })
    _add_shadow(store, since, machine, rows)
    return rows


def _add_shadow(store: PostgresStore | SqliteStore, since: float, machine: str | None,
                rows: list[dict[str, Any]]) -> None:
    """The would-be saving of each row with shadow cycles (see the module's docstring); the
    rows come with the shadow fields at zero and None."""
    wanted = {(r["machine"], r["day"]): r for r in rows if r["modes"].get("shadow")}
    if not wanted:
        return
    starts = [datetime.fromisoformat(d).replace(tzinfo=UTC).timestamp() for _, d in wanted]
    # only the shadow events of those days, chosen by the store: a year with a shadow day
    # in its first week streamed every lube event of the fleet since then into this loop
    # (benchmarks/RESULTS-fleet.md, section 3)
    for t, _site, m, _kind, _seq, _eid, _mode, _lvl, oil, *_rest, payload in store.events(
            max(since, min(starts)), max(starts) + 86400.0, machine, "lube", "shadow"):
        r = wanted.get((m, datetime.fromtimestamp(float(t), UTC).date().isoformat()))
        would = _payload(payload).get("shadow")
        smart = would.get("oil_ml") if isinstance(would, dict) else None
        if r is None or not _number(smart) or not _number(oil):
            continue  # undecided (smart would have used the timer), or no payload kept
        r["shadow_cycles"] += 1
        r["shadow_pumped_ml"] += float(oil)
        r["shadow_smart_ml"] += float(smart)
    for r in wanted.values():
        r["shadow_pumped_ml"] = round(r["shadow_pumped_ml"], 3)
        r["shadow_smart_ml"] = round(r["shadow_smart_ml"], 3)
        if r["shadow_pumped_ml"] > 0:
            r["shadow_saving_ml"] = round(r["shadow_pumped_ml"] - r["shadow_smart_ml"], 3)
            r["shadow_saving_pct"] = round(
                100.0 * (1 - r["shadow_smart_ml"] / r["shadow_pumped_ml"]), 1)


def _number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and v >= 0


def _payload(payload: Any) -> dict[str, Any]:
    if isinstance(payload, dict):  # PostgreSQL's jsonb comes back parsed
        return payload
    try:
        doc = json.loads(payload) if isinstance(payload, str | bytes) else {}
    except ValueError:
        return {}
    return doc if isinstance(doc, dict) else {}


def plot(rows: list[dict[str, Any]], path: str | Path) -> None:
    """Bars per machine and day: oil used against the ordinary baseline."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        from guidelube.errors import MissingExtraError

        raise MissingExtraError("fleet oil --plot", "matplotlib") from None
    machines = sorted({r["machine"] for r in rows})
    days = sorted({r["day"] for r in rows})
    fig, ax = plt.subplots(figsize=(max(6.0, 0.6 * len(days) * max(1, len(machines))), 4.5))
    width = 0.8 / max(1, len(machines))
    by_key = {(r["machine"], r["day"]): r for r in rows}
    for i, m in enumerate(machines):
        xs = [d + i * width for d in range(len(days))]
        used = [by_key.get((m, day), {}).get("oil_ml", 0.0) for day in days]
        base = [by_key.get((m, day), {}).get("baseline_ml", 0.0) for day in days]
        ax.bar(xs, base, width * 0.95, color="lightgray", edgecolor="gray")
        ax.bar(xs, used, width * 0.6, label=m)
    ax.set_xticks([d + width * (len(machines) - 1) / 2 for d in range(len(days))])
    ax.set_xticklabels(days, rotation=30, ha="right")
    ax.set_ylabel("oil per day (ml)")
    ax.set_title("Oil used (coloured) against the ordinary-mode baseline (grey)")
    if machines:
        ax.legend(fontsize="small")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
