"""The Grafana dashboard of deploy/grafana, panel by panel, against a real PostgreSQL fleet
store with known data: each panel's SQL is run as Grafana would send it (its macros and
variables expanded as Grafana expands them) by a role that can only read, and its numbers
are checked. Grafana itself is not started: what can be wrong in a provisioned dashboard
is its SQL and the data source file, and both are checked here."""

from __future__ import annotations

import json
import re
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import psycopg
import pytest
from guidelube_tools.fleet.record import parse_message
from guidelube_tools.fleet.store import Batch, PostgresStore

GRAFANA = Path(__file__).resolve().parents[1] / "deploy" / "grafana"
DASHBOARD = GRAFANA / "dashboards" / "guidelube-fleet.json"
DAY1 = datetime(2026, 12, 1, 8, 0, tzinfo=UTC).timestamp()
DAY = 86400.0
FROM, TO = "2026-12-01T00:00:00Z", "2026-12-02T23:59:59Z"


def expand(sql: str, machines: list[str]) -> str:
    """Grafana's PostgreSQL macros and the dashboard's variables, as Grafana expands them
    for the time range FROM..TO and the machines selected (a multi-value variable becomes
    a list of quoted strings)."""
    sql = re.sub(r"\$__timeFilter\(([^)]+)\)", rf"\1 BETWEEN '{FROM}' AND '{TO}'", sql)
    sql = sql.replace("$__timeFrom()", f"'{FROM}'").replace("$__timeTo()", f"'{TO}'")
    sql = sql.replace("${per_cycle_ml}", "54")
    sql = sql.replace("$machine", ", ".join(f"'{m}'" for m in machines))
    assert "$" not in sql, f"a macro or variable the test does not know: {sql}"
    return sql


def lube(machine: str, seq: int, t: float, oil: float, mode: str = "smart",
         base: tuple[float, float] | None = None) -> tuple[str, dict[str, Any]]:
    e: dict[str, Any] = {"machine": machine, "event_id": f"{machine}-{seq}", "seq": seq,
                         "time": t, "mode": mode, "level": 2, "pri_s": 5.0, "oil_ml": oil}
    if base:
        e["run_s"], e["baseline_ml"] = base
    return f"guidelube/v1/s1/{machine}/event/lube", e


def known_data(url: str) -> None:
    """m1: day 1 two smart cycles (18 + 20 ml, baselines 54 + 54 over 660 s), day 2 one
    ordinary (54 ml, baseline 54); m2 (an older box, no baseline): day 1 one smart 30 ml;
    an alarm raised and cleared on m1, one raised on m2 outside the range; states."""
    msgs = [lube("m1", 1, DAY1, 18.0, base=(330.0, 54.0)),
            lube("m1", 2, DAY1 + 330, 20.0, base=(330.0, 54.0)),
            lube("m1", 3, DAY1 + DAY, 54.0, "ordinary", base=(330.0, 54.0)),
            lube("m2", 1, DAY1 + 60, 30.0)]
    for seq, state, t in ((10, "raised", DAY1 + 100), (11, "cleared", DAY1 + 200)):
        msgs.append(("guidelube/v1/s1/m1/event/alarm", {
            "machine": "m1", "event_id": f"m1-a{seq}", "seq": seq, "time": t,
            "code": "pressure_not_reached", "state": state, "severity": "critical",
            "message": "no pressure in 5 s"}))
    msgs.append(("guidelube/v1/s1/m2/event/alarm", {
        "machine": "m2", "event_id": "m2-a1", "seq": 9, "time": DAY1 - 5 * DAY,
        "code": "low_level", "state": "raised", "severity": "warning", "message": "low"}))
    for m, online, alarms in (("m1", True, ["pressure_not_reached"]), ("m2", False, [])):
        msgs.append((f"guidelube/v1/s1/{m}/state", {
            "machine": m, "site": "s1", "online": online,
            "status": "online" if online else "offline", "time": DAY1 + DAY,
            "mode": "smart", "effective_mode": "ordinary" if m == "m1" else "smart",
            "alarms": alarms, "oil_today_ml": 54.0}))
    b = Batch()
    for topic, body in msgs:
        row = parse_message(topic, json.dumps(body).encode(), body["time"])
        assert row is not None
        {"event": b.events, "state": b.states}[topic.split("/")[4]].append(row)  # type: ignore[arg-type]
    store = PostgresStore(url)
    store.write(b)
    store.close()


@pytest.fixture()
def readonly_url(pg_url: str, pg_cluster: Any) -> Any:
    """The store with the known data, and a URL of a role that can only read it, made by
    deploy/grafana/readonly.sql."""
    known_data(pg_url)
    script = (GRAFANA / "readonly.sql").read_text().replace(":'password'", "'pw-grafana'")
    script = script.replace("ROLE grafana", "ROLE grafana_t27").replace("TO grafana",
                                                                        "TO grafana_t27")
    script = "\n".join(ln for ln in script.splitlines() if not ln.startswith("--"))
    with psycopg.connect(pg_url, autocommit=True) as admin:
        for statement in [s for s in script.split(";") if s.strip()]:
            admin.execute(statement)  # type: ignore[call-overload]
    yield pg_url.replace(f"//{pg_cluster.user}@", "//grafana_t27:pw-grafana@")
    with psycopg.connect(pg_url, autocommit=True) as admin:
        admin.execute("DROP OWNED BY grafana_t27")
        admin.execute("DROP ROLE grafana_t27")


def run_panels(url: str, machines: list[str]) -> dict[str, list[tuple[Any, ...]]]:
    dash = json.loads(DASHBOARD.read_text())
    out = {}
    with psycopg.connect(url) as conn:
        for panel in dash["panels"]:
            (target,) = panel["targets"]
            rows = conn.execute(expand(target["rawSql"], machines)).fetchall()  # type: ignore[call-overload]
            out[panel["title"]] = [tuple(float(v) if hasattr(v, "as_tuple") else v for v in r)
                                   for r in rows]
    return out


def test_every_panel_of_the_dashboard_gives_the_known_numbers(readonly_url: str) -> None:
    got = run_panels(readonly_url, ["m1", "m2"])
    d1 = datetime(2026, 12, 1, tzinfo=UTC)
    d2 = datetime(2026, 12, 2, tzinfo=UTC)
    # baseline: m1's own 54 + 54 on day 1, 54 on day 2; m2 one timer cycle (54 ml)
    assert got["Oil per day against the ordinary baseline (ml)"] == [
        (d1, 68.0, 162.0), (d2, 54.0, 54.0)]
    assert got["Oil saved against ordinary mode (%)"] == [(pytest.approx(43.5, abs=0.05),)]  # 122 of 216
    assert got["Oil per machine"] == [
        ("m1", "s1", 3, 92.0, 162.0, pytest.approx(43.2, abs=0.05), 0.275),
        ("m2", "s1", 1, 30.0, 54.0, pytest.approx(44.4, abs=0.05), 0.0)]
    assert got["Pump cycles per day by mode"] == [(d1, 3, 0, 0, 0), (d2, 0, 1, 0, 0)]
    assert got["Machines online"] == [(1, 2)]
    assert [r[:7] for r in got["Last state of every machine"]] == [
        ("s1", "m1", True, "smart", "ordinary", "pressure_not_reached", 54.0),
        ("s1", "m2", False, "smart", "smart", None, 54.0)]
    # the raised alarm in the range only: not the clearing, not m2's of five days before
    assert [r[1:5] for r in got["Alarms raised"]] == [
        ("s1", "m1", "pressure_not_reached", "critical")]
    dash = json.loads(DASHBOARD.read_text())
    assert {p["title"] for p in dash["panels"]} == set(got)  # no panel left unchecked


def test_the_machine_variable_narrows_every_machine_panel(readonly_url: str) -> None:
    got = run_panels(readonly_url, ["m2"])
    assert [r[0] for r in got["Oil per machine"]] == ["m2"]
    assert got["Machines online"] == [(0, 1)]
    assert got["Alarms raised"] == []
    with psycopg.connect(readonly_url) as conn:
        var = json.loads(DASHBOARD.read_text())["templating"]["list"][0]
        assert [r[0] for r in conn.execute(var["query"]).fetchall()] == ["m1", "m2"]


def test_the_data_source_file_points_the_dashboard_at_the_store(readonly_url: str) -> None:
    # (no YAML library in the test environment: the keys Grafana reads, line by line)
    text = (GRAFANA / "provisioning" / "datasources" / "guidelube.yaml").read_text()
    keys = dict(re.findall(r"^\s+-?\s*(\w+): (.+)$", text, re.M))
    assert keys["type"] == "grafana-postgresql-datasource"
    assert keys["password"] == "${GUIDELUBE_FLEET_DB_PASSWORD}"  # from the environment
    dash = json.loads(DASHBOARD.read_text())
    uids = {t["datasource"]["uid"] for p in dash["panels"] for t in p["targets"]}
    assert uids == {keys["uid"]} == {dash["templating"]["list"][0]["datasource"]["uid"]}
    # the read-only role cannot write: Grafana's account changes nothing
    with psycopg.connect(readonly_url) as conn, pytest.raises(psycopg.errors.InsufficientPrivilege):
        conn.execute("DELETE FROM guidelube_oil_daily")
