"""The central broker of deploy/mosquitto (central.conf, central-acl) with a site broker
bridged to it (bridge.conf), two real Mosquitto processes: a site's events go up and its
commands come down, and the central ACL keeps a site's bridge to its own subtree even when
the site's bridge config is edited to carry everything (it cannot publish as another
site's boxes nor receive another site's commands)."""

from __future__ import annotations

import getpass
import json
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from mqtt_helpers import Broker, Subscriber, free_port, publish_once

DEPLOY = Path(__file__).resolve().parents[1] / "deploy" / "mosquitto"
USERS = {"s1": "pw-s1", "s2": "pw-s2", "fleet": "pw-fleet", "recorder": "pw-rec"}


@pytest.fixture()
def central(tmp_path: Path) -> Iterator[Broker]:
    """central.conf as shipped, with its files in a temp directory and a plain listener
    (the TLS part is the site broker's, tested in test_mqtt_acl.py)."""
    d = tmp_path / "central"
    d.mkdir()
    (d / "central-acl").write_text((DEPLOY / "central-acl").read_text())
    for i, (user, pw) in enumerate(USERS.items()):
        subprocess.run(["mosquitto_passwd", "-b", *(["-c"] if i == 0 else []),
                        str(d / "central-passwd"), user, pw], check=True, capture_output=True)
    port = free_port()
    conf = (DEPLOY / "central.conf").read_text()
    conf = conf.replace("/etc/mosquitto/guidelube/", f"{d}/").replace(
        "/var/lib/mosquitto/", f"{d}/")
    tls = ("cafile", "certfile", "keyfile", "require_certificate", "tls_version")
    conf = "\n".join(ln for ln in conf.splitlines() if not ln.startswith(tls))
    conf = conf.replace("listener 8883", f"listener {port} 127.0.0.1")
    with Broker(d, port=port, listener_conf=f"user {getpass.getuser()}\n{conf}\n") as b:
        yield b


def site_broker(tmp_path: Path, central: Broker, site: str, password: str,
                edit: str | None = None) -> Broker:
    """A site broker with bridge.conf for `site` (its user name at the central broker);
    `edit` replaces the bridge's topic lines (a site that carries more than its own)."""
    bridge = (DEPLOY / "bridge.conf").read_text().replace("SITE", site)
    bridge = bridge.replace("central.example.net:8883", f"127.0.0.1:{central.port}")
    bridge = bridge.replace("remote_password change-me", f"remote_password {password}")
    bridge = "\n".join(x for x in bridge.splitlines() if not x.startswith("bridge_cafile"))
    if edit is not None:
        bridge = "\n".join(x for x in bridge.splitlines() if not x.startswith("topic ")) + edit
    port = free_port()
    b = Broker(tmp_path / f"site-{site}", port=port, listener_conf=(
        f"listener {port} 127.0.0.1\nallow_anonymous true\npersistence false\n{bridge}\n"))
    b.start()
    return b


def fleet_sub(central: Broker, topics: list[str]) -> Subscriber:
    return Subscriber(central.port, topics, username="fleet", password=USERS["fleet"]).start()


def until_bridged(site: Broker, up: Subscriber, topic: str) -> None:
    """The bridge connects some time after the site broker starts: publish until one
    message crossed it."""
    deadline = time.monotonic() + 20
    while not up.on(topic):
        assert time.monotonic() < deadline, "the bridge never carried a message up"
        publish_once(site.port, topic, json.dumps({"seq": 0}))
        time.sleep(0.2)


def test_a_site_bridges_its_events_up_and_its_commands_down_through_the_central_acl(
    tmp_path: Path, central: Broker
) -> None:
    site = site_broker(tmp_path, central, "s1", USERS["s1"])
    up = fleet_sub(central, ["guidelube/v1/#"])
    down = Subscriber(site.port, ["guidelube/v1/+/+/cmd/#"]).start()
    try:
        until_bridged(site, up, "guidelube/v1/s1/box1/event/lube")
        publish_once(site.port, "guidelube/v1/s1/box1/state", b'{"online": true}', retain=True)
        # the fleet tool sends a command to s1's box, and one to s2's
        for s in ("s2", "s1"):
            publish_once(central.port, f"guidelube/v1/{s}/box1/cmd/mode", b'{"mode": "smart"}',
                         username="fleet", password=USERS["fleet"])
        down.wait_for(lambda ms: len(ms) >= 1)
        up.wait_for(lambda ms: any(m.topic.endswith("/state") for m in ms))
    finally:
        up.stop()
        down.stop()
        site.stop()
    # s2's command, sent first, never reached s1's broker
    assert [m.topic for m in down.messages] == ["guidelube/v1/s1/box1/cmd/mode"]


def test_a_site_whose_bridge_carries_everything_still_reaches_only_its_own_subtree(
    tmp_path: Path, central: Broker
) -> None:
    # s1's bridge edited to carry the whole tree both ways, as s1's user
    rogue = site_broker(tmp_path, central, "s1", USERS["s1"],
                        edit="\ntopic guidelube/v1/# both 1\n")
    up = fleet_sub(central, ["guidelube/v1/#"])
    down = Subscriber(rogue.port, ["guidelube/v1/+/+/cmd/#"]).start()
    try:
        until_bridged(rogue, up, "guidelube/v1/s1/box1/event/lube")
        # as s2's box, then as its own: the central broker drops the first
        publish_once(rogue.port, "guidelube/v1/s2/box7/event/lube", b'{"forged": true}')
        publish_once(rogue.port, "guidelube/v1/s1/box1/event/alarm", b'{"seq": 2}')
        up.wait_for(lambda ms: any(m.topic.endswith("/event/alarm") for m in ms))
        # the fleet tool's commands for s2 and then s1: only s1's come down
        for s in ("s2", "s1"):
            publish_once(central.port, f"guidelube/v1/{s}/box1/cmd/mode", b'{"mode": "smart"}',
                         username="fleet", password=USERS["fleet"])
        down.wait_for(lambda ms: any("/s1/" in m.topic for m in ms))
    finally:
        up.stop()
        down.stop()
        rogue.stop()
    # the forged event never reached the central broker (the s2 command it saw is the
    # fleet tool's own)
    assert not [m for m in up.messages if "/s2/" in m.topic and "/cmd/" not in m.topic]
    assert [m.topic for m in down.messages] == ["guidelube/v1/s1/box1/cmd/mode"]


def test_a_bridge_with_another_sites_password_is_refused(
    tmp_path: Path, central: Broker
) -> None:
    # a site that calls itself s2 without s2's password: the bridge never connects
    intruder = site_broker(tmp_path, central, "s2", USERS["s1"])
    up = fleet_sub(central, ["guidelube/v1/#"])
    try:
        for _ in range(10):
            publish_once(intruder.port, "guidelube/v1/s2/box1/event/lube", b'{"seq": 1}')
            time.sleep(0.2)
        # the central log says why: the refusals are what make this not a wait for nothing
        deadline = time.monotonic() + 20
        while "not authorised" not in central.log_path.read_text():
            assert time.monotonic() < deadline, central.log_path.read_text()[-1000:]
            time.sleep(0.1)
    finally:
        up.stop()
        intruder.stop()
    assert not up.messages
