"""The Zenoh configuration is safe by default: LAN use is opt-in only."""

import json

from agentd.runtime.zenoh_config import NetworkOptions, build


def get(config, key):
    return json.loads(config.get_json(key))


def test_default_is_peer_on_loopback_with_multicast_off():
    config = build(NetworkOptions())
    assert get(config, "mode") == "peer"
    assert get(config, "scouting/multicast/enabled") is False
    assert get(config, "listen/endpoints") == ["tcp/127.0.0.1:0"]
    assert get(config, "connect/endpoints") == []
    assert not NetworkOptions().is_lan


def test_launcher_children_stay_on_loopback():
    child = build(NetworkOptions(connect=("tcp/127.0.0.1:7447",)))
    assert get(child, "scouting/multicast/enabled") is False
    assert get(child, "listen/endpoints") == ["tcp/127.0.0.1:0"]
    client = build(NetworkOptions(connect=("tcp/127.0.0.1:7447",), mode="client"))
    assert get(client, "scouting/multicast/enabled") is False
    assert get(client, "listen/endpoints") == []


def test_multicast_only_when_asked_for():
    hub = build(NetworkOptions(listen=("tcp/10.0.0.1:7447",), mode="router", gossip=False,
                               extra_listen=("tcp/127.0.0.1:5000",)))
    assert get(hub, "scouting/multicast/enabled") is False
    assert get(hub, "listen/endpoints") == ["tcp/10.0.0.1:7447", "tcp/127.0.0.1:5000"]
    lan = build(NetworkOptions(multicast=True))
    assert get(lan, "scouting/multicast/enabled") is True
    assert NetworkOptions(multicast=True).is_lan

