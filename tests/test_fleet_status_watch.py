"""`fleet status` from retained states and `fleet watch` of live events, on a real
Mosquitto with real box links."""

from __future__ import annotations

import json
import re
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from guidelube.cli import main
from guidelube.config.mqtt import MqttConfig
from guidelube.mqtt.link import MqttLink
from mqtt_helpers import Broker, Subscriber, publish_once


@pytest.fixture()
def broker(tmp_path: Path) -> Iterator[Broker]:
    b = Broker(tmp_path / "broker")
    b.start()
    yield b
    b.stop()


def link(broker: Broker, tmp_path: Path, machine: str) -> MqttLink:
    cfg = MqttConfig(host="127.0.0.1", port=broker.port, reconnect_min_s=0.05, reconnect_max_s=0.2)
    return MqttLink(cfg, site="p1", machine=machine, outbox_path=tmp_path / f"{machine}.db")


def test_status_lists_every_machine_with_mode_models_alarms_and_oil(
    broker: Broker, tmp_path: Path, capsys: Any, monkeypatch: Any
) -> None:
    monkeypatch.setenv("COLUMNS", "200")  # rich wraps the table to the terminal width
    a, b = link(broker, tmp_path, "lathe-a"), link(broker, tmp_path, "lathe-b")
    a.publish_state(
        {
            "mode": "smart",
            "models": {"friction_z": {"version": 3, "status": "trial"},
                       "current_z": {"model_id": "9f2c4e11aa0b77", "name": "current-default",
                                     "status": "ok"}},
            "alarms": ["low_level"],
            "oil_today_ml": 123.4,
            "reservoir_ml": 2500.0,
            "refill_days": 6.3,
        }
    )
    b.publish_state({"mode": "ordinary"})
    watcher = Subscriber(broker.port, ["guidelube/v1/+/+/state"]).start()
    a.start()
    b.start()
    try:
        watcher.wait_for(lambda ms: len(ms) >= 2)
        b.close()
        watcher.wait_for(lambda ms: any(m.json()["status"] == "offline" for m in ms))
        broker_url = f"mqtt://127.0.0.1:{broker.port}"
        assert main(["fleet", "status", "--broker", broker_url, "--json", "--wait", "2"]) == 0
        rows = {r["machine"]: r for r in json.loads(capsys.readouterr().out)}
        assert set(rows) == {"lathe-a", "lathe-b"}
        assert rows["lathe-a"]["online"] is True and rows["lathe-a"]["alarms"] == ["low_level"]
        assert rows["lathe-a"]["models"] == {
            "friction_z": {"version": 3, "status": "trial", "label": "v3"},
            # a model from the config has no roll-out version: its name, never "vNone"
            "current_z": {"version": None, "status": "ok", "label": "current-default"}}
        assert rows["lathe-a"]["oil_today_ml"] == 123.4
        assert rows["lathe-a"]["refill_days"] == 6.3
        assert rows["lathe-b"]["online"] is False and rows["lathe-b"]["mode"] == "ordinary"
        assert main(["fleet", "status", "--broker", broker_url, "--wait", "2"]) == 0
        table = capsys.readouterr().out
        assert "lathe-a" in table and "friction_z v3 (trial)" in table and "123.4 ml" in table
        assert "6.3 d" in table and "current_z current-default" in table
        assert "vNone" not in table
    finally:
        watcher.stop()
        a.close()
        b.close()


def test_status_reports_a_malformed_state_instead_of_hiding_it(broker: Broker, capsys: Any) -> None:
    publish_once(broker.port, "guidelube/v1/p1/rogue/state", b'{"online": "maybe"}', retain=True)
    assert (
        main(
            [
                "fleet",
                "status",
                "--broker",
                f"mqtt://127.0.0.1:{broker.port}",
                "--json",
                "--wait",
                "2",
            ]
        )
        == 0
    )
    (row,) = json.loads(capsys.readouterr().out)
    assert row["machine"] == "rogue" and row["error"].startswith("bad state")


def test_status_says_when_the_broker_cannot_be_reached(capsys: Any) -> None:
    from mqtt_helpers import free_port

    assert main(["fleet", "status", "--broker", f"mqtt://127.0.0.1:{free_port()}"]) == 2
    assert "cannot connect to mqtt://127.0.0.1:" in capsys.readouterr().err


def test_watch_prints_live_events_one_line_each(
    broker: Broker, tmp_path: Path, capsys: Any
) -> None:
    a = link(broker, tmp_path, "lathe-a")
    a.start()
    code: list[int] = []
    t = threading.Thread(
        target=lambda: code.append(
            main(
                [
                    "fleet",
                    "watch",
                    "--broker",
                    f"mqtt://127.0.0.1:{broker.port}",
                    "--count",
                    "2",
                    "--duration",
                    "20",
                ]
            )
        )
    )
    t.start()
    try:
        # the watcher says nothing when it has subscribed: send event pairs until it has two
        while t.is_alive():
            a.outbox.enqueue(
                "lube",
                {"time": 1.8e9, "mode": "smart", "level": 3, "pri_s": 20, "oil_ml": 36.0},
                machine="lathe-a",
            )
            a.outbox.enqueue(
                "alarm",
                {
                    "time": 1.8e9,
                    "code": "pressure",
                    "state": "raised",
                    "message": "no pressure in 15 s",
                },
                machine="lathe-a",
            )
            a.wake()
            t.join(0.3)
    finally:
        a.close()
    assert code == [0]
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 2
    lube = [ln for ln in lines if " lube " in ln]
    alarm = [ln for ln in lines if " alarm " in ln]
    assert re.fullmatch(
        r"2027-01-15 08:00:00 lathe-a #\d+ lube mode=smart level=3 pri_s=20 oil_ml=36.0", lube[0]
    )
    assert re.fullmatch(
        r"2027-01-15 08:00:00 lathe-a #\d+ alarm pressure raised: no pressure in 15 s", alarm[0]
    )


def test_status_table_at_80_columns_never_hides_a_model_version() -> None:
    """The models column used to be cut to `current…` on an 80-column terminal, hiding the
    versions it exists to show: each model line now stays whole, the others wrap."""
    import io

    from guidelube_tools.commands.fleet import status_table
    from guidelube_tools.fleet.status import status_rows
    from rich.console import Console

    models = {"friction_z": {"version": 12, "status": "trial"},
              "current_z": {"version": 7, "status": "active"},
              "friction_x": {"model_id": "9f2c4e11aa0b77", "name": "friction-default",
                             "status": "ok"}}
    rows = status_rows({"plant-north/lathe-0001": {
        "site": "plant-north", "machine": "lathe-0001", "online": True, "mode": "shadow",
        "effective_mode": "ordinary", "models": models, "alarms": ["low_level", "relay_stuck"],
        "oil_today_ml": 1234.5, "refill_days": 12.5}})
    out = io.StringIO()
    Console(file=out, width=80, color_system=None).print(status_table(rows))
    text = out.getvalue()
    assert max(len(line) for line in text.splitlines()) <= 80
    assert "…" not in text
    for line in ("current_z v7", "friction_x friction-default", "friction_z v12 (trial)"):
        assert line in text, text
