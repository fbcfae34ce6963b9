"""`guidelube status --shadow-report FILE.md`: the switch-over report of a shadow period,
for the person who decides to set `--mode smart`: the days, the cycles, the oil the timer
pumped against what smart mode would have pumped (per period and per job, with the would-be
level mix), the cycles smart could not decide and why, the alarms of the period, and the
cumulative oil as a chart (FILE.svg beside the report: SVG, drawn by the standard library,
because the box carries no plotting library; a browser or any Markdown viewer shows it).

Everything comes from the cycle records through the shadow ledger (guidelube.state.shadow),
so the report says what `guidelube status` and the web page say.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

from guidelube.errors import ConfigError


def _when(epoch: Any) -> str:
    if not isinstance(epoch, int | float):
        return "-"
    return time.strftime("%Y-%m-%d %H:%M", time.localtime(epoch))


def _ml(v: Any) -> str:
    return f"{v:.1f}" if isinstance(v, int | float) else "-"


def _pct(v: Any) -> str:
    return f"{v:.1f} %" if isinstance(v, int | float) else "-"


def report_text(ledger: dict[str, Any], jobs: list[dict[str, Any]],
                alarms: list[dict[str, Any]], machine: str, chart_name: str | None,
                now: float) -> str:
    """The report as Markdown (pure: the caller reads the database)."""
    from guidelube.hmi.pages import SHADOW_PERIODS, shadow_summary

    first, last = ledger.get("first_at"), ledger.get("last_at")
    days = ((last - first) / 86_400.0) if isinstance(first, int | float) and \
        isinstance(last, int | float) else 0.0
    lines = [
        f"# Shadow-mode report: {machine}",
        "",
        f"Written {_when(now)} by `guidelube status --shadow-report`. The maker's timer "
        "pumped every cycle below; smart mode's decision was recorded beside it.",
        "",
        f"- Period: {_when(first)} to {_when(last)} ({days:.1f} days)",
        f"- {shadow_summary(ledger)}",
        f"- Cycles smart could not decide (it would have used the timer, the same oil): "
        f"{ledger.get('undecided', 0)}",
        "",
        "## Oil: pumped against what smart would have pumped",
        "",
        "| period | cycles | pumped, ml | smart would have, ml | saving, ml | saving |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for key, label in SHADOW_PERIODS:
        p = (ledger.get("periods") or {}).get(key) or {}
        lines.append(f"| {label} | {p.get('cycles', 0)} | {_ml(p.get('pumped_ml'))} | "
                     f"{_ml(p.get('smart_ml'))} | {_ml(p.get('saving_ml'))} | "
                     f"{_pct(p.get('saving_pct'))} |")
    if chart_name:
        lines += ["", f"![cumulative oil: pumped (solid) against would-have (dashed)]"
                  f"({chart_name})"]
    levels = sorted({lvl for j in jobs for lvl in j["levels"]})
    lines += ["", "## Would-be level mix by job", ""]
    if jobs:
        lines.append("| speed, rpm | depth, mm | feed, mm/rev | cycles | "
                     + " | ".join(f"level {lvl}" for lvl in levels)
                     + " | pumped, ml | would have, ml | saving |")
        lines.append("|---:|---:|---:|---:|" + "---:|" * len(levels) + "---:|---:|---:|")
        for j in jobs:
            lines.append(
                f"| {j['speed_rpm'] if j['speed_rpm'] is not None else '-'} | "
                f"{j['doc_mm'] if j['doc_mm'] is not None else '-'} | "
                f"{j['feed_mm_rev'] if j['feed_mm_rev'] is not None else '-'} | "
                f"{j['cycles']} | "
                + " | ".join(str(j["levels"].get(lvl, 0)) for lvl in levels)
                + f" | {_ml(j['pumped_ml'])} | {_ml(j['smart_ml'])} | "
                f"{_pct(j['saving_pct'])} |")
    else:
        lines.append("No decided shadow cycles.")
    lines += ["", "## Cycles smart could not decide", "",
              "| why | cycles |", "|---|---:|"]
    for k, n in (ledger.get("undecided_reasons") or {}).items():
        lines.append(f"| {k.replace('_', ' ')} | {n} |")
    lines += ["", "## Alarms during the period", ""]
    if alarms:
        lines += ["| alarm | message | raised | cleared |", "|---|---|---|---|"]
        for a in alarms:
            msg = str(a.get("message") or "").replace("|", "/").replace("\n", " ")
            lines.append(f"| {a['code']} | {msg} | {_when(a.get('raised_at'))} | "
                         f"{_when(a.get('cleared_at'))} |")
    else:
        lines.append("None.")
    lines += ["", "## Sign-off", "", "Switch to `--mode smart` approved by: "
              "________________________  date: ____________", ""]
    return "\n".join(lines)


def write_report(store: Any, out: Path, now: float, machine: str) -> list[Path]:
    """Write FILE.md and FILE.svg (the chart; not written when there is nothing to draw)
    from a read-only store; the files written."""
    from guidelube.hmi.pages import shadow_chart_svg
    from guidelube.state.shadow import shadow_curve, shadow_jobs, shadow_ledger

    ledger = shadow_ledger(store.conn, now, recent=0)
    jobs = shadow_jobs(store.conn)
    curve = shadow_curve(store.conn)
    first = ledger.get("first_at")
    alarms = [dict(r) for r in store.conn.execute(
        "SELECT code, message, raised_at, cleared_at FROM alarms WHERE"
        " COALESCE(cleared_at, raised_at) >= ? AND raised_at <= ? ORDER BY raised_at",
        (first if first is not None else now, ledger.get("last_at") or now))]
    chart = out.with_suffix(".svg") if curve else None
    text = report_text(ledger, jobs, alarms, machine, chart.name if chart else
                       None, now)
    written = []
    try:
        if chart is not None:
            _atomic(chart, shadow_chart_svg(curve, standalone=True) + "\n")
            written.append(chart)
        _atomic(out, text)
        written.insert(0, out)
    except OSError as exc:
        raise ConfigError(f"{out}: cannot write the shadow report: "
                          f"{exc.strerror or exc}") from None
    return written


def _atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text, "utf-8")
    os.replace(tmp, path)
