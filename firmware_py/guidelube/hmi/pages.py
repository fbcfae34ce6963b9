"""Server-rendered HTML for the web page: Now, History, Actions, Commissioning, Login.

Every value that reaches a page goes through `e()` (html.escape, quotes too), whatever its
source: signal names and units from the config, alarm messages, a job name sent by a
command, reasons. The chart is SVG drawn here; no external library.
"""

from __future__ import annotations

import html
import math
import time
from collections.abc import Iterable, Mapping
from typing import Any

GOOD = "good"
PAGES = (("/", "Now"), ("/history", "History"), ("/actions", "Actions"),
         ("/commissioning", "Commissioning"))


def e(value: Any) -> str:
    return html.escape("" if value is None else str(value), quote=True)


def num(value: Any, digits: int = 2, unit: str = "") -> str:
    if value is None or isinstance(value, bool) or not isinstance(value, int | float):
        return "-"
    if not math.isfinite(value):
        return "-"
    text = f"{value:.{digits}f}"
    return f"{text} {unit}".strip()


def clock(epoch: Any) -> str:
    if not isinstance(epoch, int | float) or not math.isfinite(epoch) or epoch <= 0:
        return "-"
    return time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(epoch))


def layout(title: str, path: str, body: str, *, machine: str, logged_in: bool,
           csrf: str = "") -> str:
    links = "".join(
        f'<a href="{href}"{" class=here" if href == path else ""}>{e(name)}</a>'
        for href, name in PAGES)
    if logged_in:
        links += ('<form method="post" action="/logout"><input type="hidden" name="csrf" '
                  f'value="{e(csrf)}"><button type="submit">Log out</button></form>')
    else:
        links += f'<a href="/login?next={e(path)}"{" class=here" if path == "/login" else ""}>' \
                 'Log in</a>'
    return (
        "<!doctype html><html lang=en><head><meta charset=utf-8>"
        '<meta name=viewport content="width=device-width, initial-scale=1">'
        f"<title>{e(title)} - guidelube {e(machine)}</title>"
        '<link rel=stylesheet href="/static/app.css"></head><body>'
        f'<header><span class=machine>guidelube {e(machine)}</span><nav>{links}</nav></header>'
        f"<main><h1>{e(title)}</h1>{body}</main>"
        '<script src="/static/app.js"></script></body></html>'
    )


def _quality_class(q: str) -> str:
    return "q-good" if q == GOOD else "q-stale" if q == "stale" else "q-bad"


def _value_text(sig: Mapping[str, Any]) -> str:
    v = sig.get("value")
    if isinstance(v, bool):
        return "ON" if v else "OFF"
    return num(v, 3)


def _raw_text(raw: Any) -> str:
    """A register's value as the module sent it: counts as integers, floats as they are."""
    if not isinstance(raw, int | float) or isinstance(raw, bool) or not math.isfinite(raw):
        return "-"
    return str(int(raw)) if float(raw).is_integer() else f"{raw:.6g}"


def _pill(text: str, cls: str = "", ident: str = "") -> str:
    i = f' id="{e(ident)}"' if ident else ""
    return f'<span class="pill {e(cls)}"{i}>{e(text)}</span>'


# -- Now -------------------------------------------------------------------------------
def now_fragment(snap: Mapping[str, Any] | None, alarms: list[dict[str, Any]]) -> str:
    if snap is None:
        return '<p class=muted>The controller is starting: no poll yet.</p>'
    phase = str(snap.get("phase"))
    left = snap.get("time_left_s")
    phase_text = phase + (f" ({left:.0f} s left)" if isinstance(left, int | float) else "")
    pump_on = bool(snap.get("pump_on"))
    mode, eff = snap.get("mode"), snap.get("effective_mode")
    strip = "".join([
        _pill(f"mode {mode}" + ("" if mode == eff else f" (running {eff})"),
              "" if mode == eff else "warn", "mode"),
        _pill("pump ON" if pump_on else "pump OFF", "on" if pump_on else "", "pump"),
        _pill(f"phase {phase_text}", "bad" if phase == "fault" else "", "phase"),
        _pill("cutting" if snap.get("cutting") else "idle", "on" if snap.get("cutting") else "",
              "cutting"),
        _pill(f"{len(alarms)} alarm(s)" if alarms else "no alarms", "bad" if alarms else "",
              "alarm-count"),
    ])
    d = snap.get("decision") or {}
    ratio = snap.get("ratio") if snap.get("ratio") is not None else d.get("ratio")
    level = snap.get("level") if snap.get("level") is not None else d.get("level")
    margin_n = d.get("friction_margin_n")
    margin = None
    if isinstance(margin_n, int | float) and margin_n > 0:
        margin = f"{margin_n:g} N"
        if d.get("unmargined_level") not in (None, level):
            margin += f" (level {level} instead of {d.get('unmargined_level')})"
    decision = (
        "<dl class=kv>"
        f"<dt>F_dry (Z)</dt><dd id=f-dry>{num(snap.get('f_dry_n'), 1, 'N')}</dd>"
        f"<dt>I_dry (Z)</dt><dd id=i-dry>{num(snap.get('i_dry_a'), 3, 'A')}</dd>"
        f"<dt>IM (last cut)</dt><dd id=im>{num(snap.get('im_a'), 3, 'A')}</dd>"
        f"<dt>IM used</dt><dd>{num(snap.get('im_used_a'), 3, 'A')}</dd>"
        f"<dt>R = IM / I_dry</dt><dd id=ratio>{num(ratio, 2)}</dd>"
        f"<dt>level</dt><dd id=level>{e(level if level is not None else '-')}</dd>"
        f"<dt>PRI</dt><dd id=pri>{num(d.get('pri_s'), 1, 's')}</dd>"
        f"<dt>base PRI</dt><dd>{num(d.get('base_pri_s'), 1, 's')}</dd>"
        f"<dt>oil per cycle</dt><dd>{num(d.get('oil_ml'), 1, 'ml')}</dd>"
        f"<dt>pause</dt><dd>{num(d.get('pause_s'), 0, 's')}</dd>"
        + (f"<dt>margin</dt><dd>{e(margin)}</dd>" if margin is not None else "")
        + f"<dt>decided in</dt><dd>{e(d.get('mode', '-'))} mode</dd></dl>"
        + _shadow_now(snap, d)
    )
    reasons = list(snap.get("reasons") or [])
    if snap.get("fallback_reason"):
        reasons.append(f"running the maker's timer: {snap['fallback_reason']}")
    if snap.get("fault_reason"):
        reasons.append(f"pump stopped: {snap['fault_reason']}")
    if not reasons and d:
        reasons.append("inputs trusted: friction level from F_dry, PRI = base PRI x R")
    decision += ("<ul class=reasons id=reasons>" + "".join(f"<li>{e(r)}</li>" for r in reasons)
                 + "</ul>")
    cond = snap.get("conditions") or {}
    source = snap.get("conditions_source")
    job = snap.get("job") or {}
    where = {"plc": "from the PLC signals", "command": "from the last job command",
             "default": "the config's defaults ([cutting])"}.get(str(source), str(source))
    conditions = (
        "<dl class=kv>"
        f"<dt>spindle speed</dt><dd id=speed>{num(cond.get('speed_rpm'), 0, 'rpm')}</dd>"
        f"<dt>depth of cut</dt><dd id=doc>{num(cond.get('doc_mm'), 2, 'mm')}</dd>"
        f"<dt>feed</dt><dd id=feed>{num(cond.get('feed_mm_rev'), 3, 'mm/rev')}</dd>"
        f"<dt>source</dt><dd id=source>{e(where)}</dd>"
        + (f"<dt>job</dt><dd id=job-name>{e(job.get('job_id'))}</dd>" if job.get("job_id")
           else "")
        + (f"<dt>material</dt><dd>{e(job.get('material'))}</dd>" if job.get("material")
           else "")
        + "</dl>"
    )
    alarm_html = "".join(
        f'<div class="alarm{" acked" if a.get("acked_at") else ""}">'
        f"<strong>{e(a.get('code'))}</strong> {e(a.get('message'))}"
        f"<div class=muted>since {e(clock(a.get('raised_at')))}"
        f"{' - acknowledged' if a.get('acked_at') else ''}</div></div>"
        for a in alarms) or "<p class=muted>none</p>"
    roles = snap.get("roles") or {}
    rows = "".join(
        f"<tr><td>{e(name)}</td><td class=muted>{e(roles.get(name, ''))}</td>"
        f"<td class=num>{e(_value_text(sig))}</td><td>{e(sig.get('unit'))}</td>"
        f"<td class={_quality_class(str(sig.get('quality')))}>{e(sig.get('quality'))}</td>"
        f"<td class=muted>{e(sig.get('detail'))}</td></tr>"
        for name, sig in (snap.get("signals") or {}).items())
    signals = ("<div class=scroll><table id=signals><tr><th>signal</th><th>role</th>"
               "<th class=num>value</th><th>unit</th><th>quality</th><th>detail</th></tr>"
               f"{rows}</table></div>")
    return (
        f'<div class=strip>{strip}</div><div class=grid>'
        f'<section class=card><h2>Decision</h2>{decision}</section>'
        f'<section class=card><h2>Cutting conditions</h2>{conditions}</section>'
        f'<section class=card id=alarms><h2>Active alarms</h2>{alarm_html}</section>'
        f'<section class="card wide"><h2>Signals</h2>{signals}'
        f'<p class=muted id=now-poll data-ticks="{e(snap.get("ticks"))}">poll '
        f'{e(snap.get("ticks"))} at {e(clock(snap.get("time")))}</p>'
        "</section></div>"
    )


def _shadow_now(snap: Mapping[str, Any], d: Mapping[str, Any]) -> str:
    """In shadow mode, what smart would have chosen beside what the timer does."""
    if snap.get("mode") != "shadow" or not d:
        return ""
    sh = snap.get("shadow")
    if isinstance(sh, Mapping) and sh.get("pri_s") is not None:
        text = (f"shadow: smart would have chosen level {sh.get('level', '-')}, PRI "
                f"{num(sh.get('pri_s'), 1, 's')} ({num(sh.get('oil_ml'), 1, 'ml')} a cycle); "
                f"the timer pumps PRI {num(d.get('pri_s'), 1, 's')}")
    else:
        text = ("shadow: smart could not decide this cycle (the reasons below); the timer "
                f"pumps PRI {num(d.get('pri_s'), 1, 's')}")
    return f"<p class=shadow id=shadow-now>{e(text)}</p>"


def live(url: str, every_ms: int, inner: str) -> str:
    return f'<div data-live="{e(url)}" data-every-ms="{every_ms}">{inner}</div>'


# -- History ---------------------------------------------------------------------------
def _points(values: Iterable[tuple[float, float]]) -> str:
    return " ".join(f"{x:.1f},{y:.1f}" for x, y in values)


def chart_svg(trace: list[tuple[float, float | None, bool]],
              oil: list[tuple[float, float]], *, width: int = 900, height: int = 300) -> str:
    """Z current (line), pump ON (shaded), cumulative oil (step line, right axis)."""
    if len(trace) < 2:
        return "<p class=muted>No trace yet: the chart fills as the controller polls.</p>"
    left, right, top, bottom = 50, 60, 15, 30
    w, h = width - left - right, height - top - bottom
    t0, t1 = trace[0][0], trace[-1][0]
    span = max(t1 - t0, 1e-9)
    currents = [c for _, c, _ in trace if c is not None]
    i_max = max([1.0] + currents) * 1.1

    def x(t: float) -> float:
        return left + (t - t0) / span * w

    def y_i(a: float) -> float:
        return top + h - a / i_max * h

    parts = [f'<svg id=chart viewBox="0 0 {width} {height}" width="100%" role=img '
             'aria-label="Z current, pump ON and cumulative oil" '
             'xmlns="http://www.w3.org/2000/svg">',
             f'<rect x="{left}" y="{top}" width="{w}" height="{h}" fill="#fff" '
             'stroke="#d0d4da"/>']
    # pump ON bands
    def band(a: float, b: float) -> None:
        parts.append(f'<rect class=pump x="{x(a):.1f}" y="{top}" '
                     f'width="{max(1.0, x(b) - x(a)):.1f}" height="{h}" '
                     'fill="#1b7f3b" fill-opacity="0.18"/>')

    start: float | None = None
    for t, _, on in trace:
        if on and start is None:
            start = t
        elif not on and start is not None:
            band(start, t)
            start = None
    if start is not None:
        band(start, t1)
    # current, broken where it was not good
    seg: list[tuple[float, float]] = []
    for t, c, _ in trace:
        if c is None:
            if len(seg) > 1:
                parts.append(f'<polyline fill="none" stroke="#0b57d0" stroke-width="1.5" '
                             f'points="{_points(seg)}"/>')
            seg = []
            continue
        seg.append((x(t), y_i(c)))
    if len(seg) > 1:
        parts.append(f'<polyline class=current fill="none" stroke="#0b57d0" '
                     f'stroke-width="1.5" points="{_points(seg)}"/>')
    # cumulative oil, a step line from 0 at the left edge
    total = 0.0
    steps: list[tuple[float, float]] = []
    for t, ml in oil:
        if t0 <= t <= t1:
            steps.append((t, total))
            total += ml
            steps.append((t, total))
    oil_max = max(total * 1.1, 1.0)

    def y_o(ml: float) -> float:
        return top + h - ml / oil_max * h

    pts = [(x(t0), y_o(0.0))] + [(x(t), y_o(v)) for t, v in steps] + [(x(t1), y_o(total))]
    parts.append(f'<polyline class=oil fill="none" stroke="#b26a00" stroke-width="2" '
                 f'points="{_points(pts)}"/>')
    # axes
    for k in range(5):
        a = i_max / 1.1 * k / 4
        parts.append(f'<text x="{left - 6}" y="{y_i(a) + 4:.1f}" text-anchor="end">'
                     f'{a:.1f}</text>')
        ml = oil_max / 1.1 * k / 4
        parts.append(f'<text x="{left + w + 6}" y="{y_o(ml) + 4:.1f}">{ml:.0f}</text>')
    for k in range(5):
        t = t0 + span * k / 4
        parts.append(f'<text x="{x(t):.1f}" y="{height - 10}" text-anchor="middle">'
                     f'{e(time.strftime("%H:%M:%S", time.localtime(t)))}</text>')
    parts.append(f'<text x="{left}" y="{top - 3}">Z current, A</text>')
    parts.append(f'<text x="{left + w}" y="{top - 3}" text-anchor="end">cumulative oil, ml'
                 '</text>')
    parts.append("</svg>")
    legend = ('<p class=muted><span class=k-current>&#9632;</span> Z current '
              '<span class=k-pump>&#9632;</span> pump ON '
              '<span class=k-oil>&#9632;</span> cumulative oil '
              f'(since {e(clock(t0))})</p>')
    return "".join(parts) + legend


SHADOW_PERIODS = (("today", "today"), ("this_week", "this week (since Monday)"),
                  ("last_7_days", "last 7 days"), ("total", "total"))


def shadow_summary(sh: Mapping[str, Any]) -> str:
    """The shadow line of `guidelube status`, word for word."""
    pct = sh.get("saving_pct")
    less = ("" if not isinstance(pct, int | float) else
            f" ({pct:.1f} % less)" if pct >= 0 else f" ({-pct:.1f} % more)")
    return (f"shadow: {sh.get('cycles', 0)} cycles, pumped {num(sh.get('pumped_ml'), 1, 'ml')}"
            f", smart would have pumped {num(sh.get('smart_ml'), 1, 'ml')}{less}")


def _shadow_rows(sh: Mapping[str, Any] | None) -> str:
    """The oil table's shadow rows: what smart would have pumped (the oil column) against
    what the timer pumped in those cycles (the maker's timer column)."""
    if not sh or not (sh.get("cycles") or sh.get("undecided")):
        return ""
    periods = sh.get("periods") or {}
    out = []
    for key, label in SHADOW_PERIODS:
        p = periods.get(key)
        if not p:
            continue
        out.append(
            f'<tr class=shadow id="shadow-{e(key)}"><td>shadow, smart would have: {e(label)}'
            f"</td><td class=num>{e(p['cycles'])}</td>"
            f"<td class=num>{num(p['smart_ml'], 1, 'ml')}</td>"
            f"<td class=num>{num(p['pumped_ml'], 1, 'ml')}</td>"
            f"<td class=num>{num(p['saving_pct'], 1, '%')}</td></tr>")
    for lvl, v in (sh.get("levels") or {}).items():
        out.append(
            f"<tr class=shadow><td>shadow, would-be level {e(lvl)}</td>"
            f"<td class=num>{e(v['cycles'])}</td><td class=num>{num(v['smart_ml'], 1, 'ml')}"
            f"</td><td class=num>{num(v['pumped_ml'], 1, 'ml')}</td>"
            f"<td class=num>{num(v['saving_pct'], 1, '%')}</td></tr>")
    if sh.get("undecided"):
        why = ", ".join(f"{k.replace('_', ' ')} {n}"
                        for k, n in (sh.get("undecided_reasons") or {}).items() if n)
        out.append(
            f"<tr class=shadow id=shadow-undecided><td>shadow, smart undecided ({e(why)})</td>"
            f"<td class=num>{e(sh['undecided'])}</td><td class=num>-</td>"
            f"<td class=num>{num(sh.get('undecided_pumped_ml'), 1, 'ml')}</td>"
            "<td class=num>-</td></tr>")
    return "".join(out)


# a line of the ~820 px chart needs no more points than a few pixels apart; fewer keeps the
# page's cost the same for a long trial as for a day of one
MAX_CURVE_POINTS = 200


def shadow_chart_svg(curve: list[tuple[float, float, float]], *, width: int = 900,
                     height: int = 260, standalone: bool = False) -> str:
    """Cumulative oil of the shadow cycles: pumped on the timer (solid) against what smart
    would have pumped (dashed), over the same cycles and the same time axis."""
    if not curve:
        return "<p class=muted>No shadow cycles yet.</p>"
    # attributes quoted: the shadow report writes this as an .svg file (XML)
    left, right, top, bottom = 60, 20, 20, 34
    w, h = width - left - right, height - top - bottom
    t0, t1 = curve[0][0], curve[-1][0]
    span = max(t1 - t0, 1e-9)
    top_ml = max(max(p for _, p, _ in curve), max(s for _, _, s in curve), 1.0) * 1.1

    def x(t: float) -> float:
        return left + (t - t0) / span * w

    def y(ml: float) -> float:
        return top + h - ml / top_ml * h

    # at most ~MAX_CURVE_POINTS a line (a long trial has thousands of cycles), the last kept
    step = max(1, len(curve) // MAX_CURVE_POINTS)
    shown = curve[::step] + ([curve[-1]] if (len(curve) - 1) % step else [])
    pumped = [(x(t0), y(0.0))] + [(x(t), y(p)) for t, p, _ in shown]
    smart = [(x(t0), y(0.0))] + [(x(t), y(s)) for t, _, s in shown]
    # the page scales it to its card; a file (the shadow report) gets a fixed size
    size = (f'width="{width}" height="{height}" font-family="sans-serif" font-size="12"'
            if standalone else 'width="100%"')
    parts = [f'<svg id="shadow-chart" viewBox="0 0 {width} {height}" {size} role="img" '
             'aria-label="cumulative oil, pumped against what smart would have pumped" '
             'xmlns="http://www.w3.org/2000/svg">',
             f'<rect x="{left}" y="{top}" width="{w}" height="{h}" fill="#fff" '
             'stroke="#d0d4da"/>',
             f'<polyline class="pumped" fill="none" stroke="#b26a00" stroke-width="2" '
             f'points="{_points(pumped)}"/>',
             f'<polyline class="would-have" fill="none" stroke="#1b7f3b" stroke-width="2" '
             f'stroke-dasharray="6 4" points="{_points(smart)}"/>']
    for k in range(5):
        ml = top_ml / 1.1 * k / 4
        parts.append(f'<text x="{left - 6}" y="{y(ml) + 4:.1f}" text-anchor="end">'
                     f'{ml:.0f}</text>')
        t = t0 + span * k / 4
        parts.append(f'<text x="{x(t):.1f}" y="{height - 12}" text-anchor="middle">'
                     f'{e(time.strftime("%m-%d %H:%M", time.localtime(t)))}</text>')
    parts.append(f'<text x="{left}" y="{top - 6}">cumulative oil, ml: pumped '
                 f'{curve[-1][1]:.1f} (solid), smart would have {curve[-1][2]:.1f} (dashed)'
                 '</text>')
    parts.append("</svg>")
    return "".join(parts)


def history_body(oil_rows: list[dict[str, Any]], cycles: list[dict[str, Any]],
                 chart: str, reservoir: Mapping[str, Any],
                 shadow: Mapping[str, Any] | None = None, shadow_chart: str = "") -> str:
    oil = "".join(
        f"<tr><td>{e(r['what'])}</td><td class=num>{e(r['cycles'])}</td>"
        f"<td class=num>{num(r['oil_ml'], 1, 'ml')}</td>"
        f"<td class=num>{num(r['timer_ml'], 1, 'ml')}</td>"
        f"<td class=num>{num(r['saving_pct'], 1, '%')}</td></tr>" for r in oil_rows)
    oil += _shadow_rows(shadow)
    would = {c.get("cycle_no"): c for c in (shadow or {}).get("last_cycles") or []}
    rows = []
    for c in cycles:
        inputs = c.get("inputs") or {}
        cond = inputs.get("conditions") or {}
        cond_text = ", ".join(f"{k} {v:g}" for k, v in cond.items()
                              if isinstance(v, int | float)) or "-"
        reasons = "; ".join(str(r) for r in (c.get("reasons") or [])) or "-"
        rows.append(
            f"<tr><td class=num>{e(c.get('cycle_no'))}</td><td>{e(clock(c.get('started_at')))}"
            f"</td><td>{e(c.get('run_mode'))} / {e(c.get('mode'))}</td>"
            f"<td class=num>{e(c.get('level') if c.get('level') is not None else '-')}</td>"
            f"<td class=num>{num(c.get('pri_s'), 1, 's')}{_would(c, would)}</td>"
            f"<td class=num>{num(c.get('on_s'), 1, 's')}</td>"
            f"<td class=num>{num(c.get('oil_ml'), 1, 'ml')}</td><td>{e(c.get('status'))}</td>"
            f"<td>{e(cond_text)}<br><span class=muted>IM {num(inputs.get('im_z_a'), 3, 'A')},"
            f" I_dry {num(inputs.get('i_dry_z_a'), 3, 'A')}, F_dry "
            f"{num(inputs.get('f_dry_z_n'), 1, 'N')}</span></td><td>{e(reasons)}</td></tr>")
    res = (f"<p>Reservoir: {num(reservoir.get('remaining_ml'), 0, 'ml')} of "
           f"{num(reservoir.get('capacity_ml'), 0, 'ml')} left "
           f"(refilled {e(clock(reservoir.get('refilled_at')))})</p>") if reservoir else ""
    shadow_card = ""
    if shadow and (shadow.get("cycles") or shadow.get("undecided")):
        shadow_card = ('<section class="card wide" id=shadow><h2>Shadow mode: what smart '
                       f'would have pumped</h2><p id=shadow-summary>{e(shadow_summary(shadow))}'
                       f"</p>{shadow_chart}</section>")
    return (
        '<div class=grid><section class="card wide"><h2>Current, pump and oil</h2>'
        f"{chart}</section>{shadow_card}"
        '<section class="card wide"><h2>Oil against the maker\'s timer</h2>'
        "<div class=scroll><table id=oil><tr><th></th><th class=num>cycles</th>"
        "<th class=num>oil</th><th class=num>maker's timer</th><th class=num>saving</th></tr>"
        f"{oil}</table></div>{res}</section>"
        '<section class="card wide"><h2>Last cycles</h2><div class=scroll><table id=cycles>'
        "<tr><th class=num>#</th><th>started</th><th>mode / pumped as</th>"
        "<th class=num>level</th><th class=num>PRI</th><th class=num>ON</th>"
        "<th class=num>oil</th><th>status</th><th>inputs</th><th>reasons</th></tr>"
        + "".join(rows) + "</table></div></section></div>"
    )


def _would(c: Mapping[str, Any], would: Mapping[Any, Mapping[str, Any]]) -> str:
    """Under a shadow cycle's PRI: the level and PRI smart would have chosen."""
    w = would.get(c.get("cycle_no"))
    if w is None:
        return ""
    if w.get("smart_pri_s") is None:
        return "<br><span class=muted>smart: undecided</span>"
    return (f"<br><span class=muted>smart: level {e(w.get('smart_level'))}, "
            f"{num(w.get('smart_pri_s'), 1, 's')}</span>")


# -- Actions, Commissioning --------------------------------------------------------------
def _form(cmd: str, csrf: str, fields: str, button: str, *, reload: bool = False,
          ident: str = "") -> str:
    return (f'<form class=cmd data-cmd="{e(cmd)}" id="{e(ident or "form-" + cmd)}"'
            f'{" data-reload" if reload else ""}>'
            f'<input type=hidden name=csrf value="{e(csrf)}">{fields}'
            f"<button type=submit>{e(button)}</button><output></output></form>")


def actions_body(snap: Mapping[str, Any] | None, alarms: list[dict[str, Any]], csrf: str,
                 lube_max_s: float) -> str:
    mode = (snap or {}).get("mode")
    opts = "".join(f'<option value="{m}"{" selected" if m == mode else ""}>{m}</option>'
                   for m in ("smart", "ordinary", "shadow"))
    ack_buttons = "".join(
        f'<button type=submit class=secondary name=code value="{e(a.get("code"))}">'
        f'Acknowledge {e(a.get("code"))}</button>' for a in alarms if not a.get("acked_at"))
    alarm_list = "".join(
        f'<div class="alarm{" acked" if a.get("acked_at") else ""}"><strong>'
        f'{e(a.get("code"))}</strong> {e(a.get("message"))}'
        f'{" (acknowledged)" if a.get("acked_at") else ""}</div>' for a in alarms
    ) or "<p class=muted>no active alarms</p>"
    num_in = 'type=number step=any data-type=number inputmode=decimal'
    return (
        "<div class=grid>"
        f'<section class=card id=ack><h2>Alarms</h2>{alarm_list}'
        + _form("alarm-ack", csrf, ack_buttons, "Acknowledge all", reload=True) + "</section>"
        + '<section class=card><h2>Mode</h2>'
        + _form("mode", csrf, f"<label>mode<select name=mode id=mode-select>{opts}</select>"
                "</label>", "Set mode", reload=True) + "</section>"
        + f'<section class=card><h2>Lube now</h2><p class=muted>One manual pump cycle, at most '
        f"{lube_max_s:g} s.</p>"
        + _form("lube-now", csrf, f"<label>seconds<input name=seconds {num_in} min=1 "
                f'max="{lube_max_s:g}" required></label>', "Lube now") + "</section>"
        + '<section class=card><h2>Job</h2><p class=muted>Cutting conditions of the job now '
        "on the machine (used when [cutting] source = \"command\").</p>"
        + _form("job", csrf,
                f"<label>speed, rpm<input name=speed_rpm {num_in} required></label>"
                f"<label>depth of cut, mm<input name=doc_mm {num_in} required></label>"
                f"<label>feed, mm/rev<input name=feed_mm_rev {num_in} required></label>"
                "<label>job<input name=job_id maxlength=128></label>"
                "<label>material<input name=material maxlength=64></label>",
                "Set job") + "</section>"
        + '<section class=card><h2>Reservoir</h2>'
        + _form("reservoir-refilled", csrf,
                f"<label>new capacity, ml (optional)<input name=capacity_ml {num_in}></label>",
                "Reservoir refilled") + "</section></div>"
    )


def _cnc_strip(cnc: Mapping[str, Any] | None) -> str:
    """The CNC link ([cutting] source = "cnc"): what the bridge read, or why it is unknown."""
    if not cnc:
        return ""
    if cnc.get("problem"):
        return (f'<div class=strip id=cnc-link>{_pill("CNC link: unknown", "bad")}'
                f'<span class=muted>{e(cnc.get("problem"))} (ordinary mode until it is '
                "back; guidelube cnc --check)</span></div>")
    speed = "stopped" if cnc.get("spindle_stopped") else num(cnc.get("speed_rpm"), 0, "rpm")
    return (f'<div class=strip id=cnc-link>{_pill("CNC link: good", "on")}'
            f'{_pill("S " + speed)}{_pill("f " + num(cnc.get("feed_mm_rev"), 3, "mm/rev"))}'
            f'{_pill("program " + str(cnc.get("program") or "-"))}'
            f'{_pill("DOC " + (num(cnc.get("doc_mm"), 2, "mm") if cnc.get("doc_mm") else "from job/config"))}'
            "</div>")


def io_fragment(snap: Mapping[str, Any] | None) -> str:
    if snap is None:
        return '<p class=muted>The controller is starting: no poll yet.</p>'
    roles = snap.get("roles") or {}
    rows = "".join(
        f"<tr><td>{e(name)}</td><td class=muted>{e(roles.get(name, ''))}</td>"
        f"<td class=num>{e(_raw_text(sig.get('raw')))}</td>"
        f"<td class=num>{e(_value_text(sig))}</td><td>{e(sig.get('unit'))}</td>"
        f"<td class={_quality_class(str(sig.get('quality')))}>{e(sig.get('quality'))}</td>"
        f"<td class=num>{num((snap.get('time') or 0) - (sig.get('timestamp') or 0), 1, 's')}"
        f"</td><td class=muted>{e(sig.get('detail'))}</td></tr>"
        for name, sig in (snap.get("signals") or {}).items())
    relay = snap.get("relay") or {}
    return (
        _cnc_strip(snap.get("cnc")) +
        f'<div class=strip>{_pill("pump ON" if snap.get("pump_on") else "pump OFF", "on" if snap.get("pump_on") else "", "pump")}'
        f'{_pill("relay confirmed" if relay.get("confirmed") else "relay NOT confirmed", "" if relay.get("confirmed") else "bad")}'
        f'{_pill("phase " + str(snap.get("phase")), "")}</div>'
        "<div class=scroll><table id=io><tr><th>signal</th><th>role</th><th class=num>raw</th>"
        "<th class=num>scaled</th><th>unit</th><th>quality</th><th class=num>age</th>"
        "<th>detail</th></tr>"
        f"{rows}</table></div>"
    )


def commissioning_body(snap: Mapping[str, Any] | None, csrf: str, lube_max_s: float,
                       every_ms: int) -> str:
    num_in = 'type=number step=any data-type=number inputmode=decimal'
    return (
        '<div class=grid><section class="card wide"><h2>Pump test</h2>'
        f"<p class=muted>Runs the pump for the given time (at most [pump] max_on_s = "
        f"{lube_max_s:g} s) through the controller, which keeps its relay guard and its "
        "pressure supervision; watch the pressure switch below.</p>"
        + _form("lube-now", csrf, f"<label>seconds<input name=seconds {num_in} min=1 "
                f'max="{lube_max_s:g}" required></label>', "Run pump test", ident="pump-test")
        + '</section><section class="card wide"><h2>I/O</h2>'
        + live("/commissioning/fragment", every_ms, io_fragment(snap))
        + "</section></div>"
    )


def login_body(token: str, next_path: str, message: str = "", enabled: bool = True) -> str:
    if not enabled:
        return ("<p class=flash>Login is disabled: no operator password is configured or it "
                "could not be read ([hmi] password_file, password_credential; the "
                "hmi_unavailable alarm says why). The pages are read-only.</p>")
    flash = f"<p class=flash id=login-error>{e(message)}</p>" if message else ""
    return (
        f'{flash}<section class=card><form method=post action="/login" id=login-form>'
        f'<input type=hidden name=token value="{e(token)}">'
        f'<input type=hidden name=next value="{e(next_path)}">'
        '<label>operator password<input type=password name=password id=password '
        "autocomplete=current-password required autofocus></label> "
        "<button type=submit>Log in</button></form></section>"
    )
