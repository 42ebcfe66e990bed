"""The launcher-child protocol (agentd.runtime.child): one spec, one encoding, one runner."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace

import pytest

from agentd.formats.topology import Limits, TopologyError
from agentd.runtime.child import ChildSpec, TestFaults, decode, encode, load_topology
from agentd.runtime.keys import TlsFiles
from agentd.runtime.zenoh_config import NetworkOptions
from agentd.runtime.zygote import TopologyCache

from conftest import FIRST

FULL = ChildSpec(
    role="agent", topology=str(FIRST), run_id="r-1", agent_id="3", record=True,
    sets=("defaults.gamma=0.2", "agents.3.x0=1.5"), changes=(("t_end", 2.5), ("restart",
                                                                               "on-failure")),
    limits=Limits(max_steps=99, max_agents=7), start_timeout=4.0, stall_timeout=12.0,
    pace=0.5, run_dir="/tmp/run dir", resume=True,
    network=NetworkOptions(connect=("unixsock-stream/d/hub.sock",), listen=("tcp/127.0.0.1:1",),
                           mode="client", gossip=False,
                           tls=TlsFiles("ca.pem", "h.pem", "h.key"), access='{"a": 1}'),
    faults=TestFaults(drop_fraction=0.25, publish_pause=0.01, observer_isolate=True))


def test_a_spec_crosses_the_process_boundary_unchanged():
    assert decode(encode(FULL)) == FULL
    observer = ChildSpec("observer", "t.toml", "r", out="r.rrd")
    assert decode(encode(observer)) == observer
    text = encode(FULL)
    assert "\n" not in text and "\0" not in text            # one command-line argument
    argv = FULL.argv("python3")
    assert argv[:5] == ["python3", "-m", "agentd.runtime.child", "agent", "3"]
    assert decode(argv[5]) == FULL


@pytest.mark.parametrize(("text", "why"), [
    ("{", "not JSON"),
    ("[]", "not version 1"),
    (json.dumps({"version": 2}), "not version 1"),
    (encode(FULL).replace('"role":"agent"', '"role":"robot"'), "role 'robot'"),
    (encode(FULL).replace('"agent_id":"3"', '"agent_id":null'), "an agent needs agent_id"),
    (encode(FULL).replace('"run_id":"r-1",', ""), "run_id"),
    (encode(FULL).replace('"pace":0.5', '"pace":0.5,"colour":1'), "colour"),
])
def test_a_bad_spec_is_refused_naming_why(text, why):
    with pytest.raises(ValueError, match=why):
        decode(text)


def test_the_child_entry_point_refuses_a_bad_command_line_with_exit_2():
    for argv in ([], ["agent", "1", "{"]):
        result = subprocess.run([sys.executable, "-m", "agentd.runtime.child", *argv],
                                capture_output=True, text=True, timeout=60)
        assert result.returncode == 2, result
        assert result.stderr.count("\n") == 1 and "Traceback" not in result.stderr


def test_a_child_loads_the_topology_its_spec_names_with_every_override():
    topo = load_topology(replace(FULL, limits=Limits(), changes=(("t_end", 2.5),)))
    assert topo.settings.t_end == 2.5 and topo.agent("3").state0[0] == 1.5
    with pytest.raises(TopologyError, match="t_end"):
        load_topology(replace(FULL, limits=Limits(), changes=(("t_end", -1.0),)))


def test_the_zygote_loads_a_topology_once_and_again_when_the_file_changes(tmp_path,
                                                                           monkeypatch):
    from agentd.formats import topology
    path = tmp_path / "t.toml"
    text = FIRST.read_text()
    path.write_text(text)
    spec = ChildSpec("agent", str(path), "r", agent_id="1")
    parses = []
    real_parse = topology.parse
    monkeypatch.setattr(topology, "parse", lambda *a: parses.append(a) or real_parse(*a))
    cache = TopologyCache()
    first = cache.get(spec)
    assert first is not None and cache.get(replace(spec, agent_id="2")) is first
    assert len(parses) == 1
    assert cache.get(replace(spec, sets=("defaults.gamma=0.2",))) is not first
    path.write_text(text.replace("t_end = 200.0", "t_end = 20.0"))
    assert cache.get(spec).settings.t_end == 20.0 and len(parses) == 3
    path.write_text(text.replace("t_end = 200.0", "t_end = -1.0"))
    assert cache.get(spec) is None and cache.get(spec) is None     # the child reports it
    assert len(parses) == 5
    assert cache.get(replace(spec, topology=str(tmp_path / "gone.toml"))) is None


def test_a_test_fault_is_named_by_process_step_and_signal():
    import argparse

    from agentd.runtime.cli import signal_at
    from agentd.runtime.faults import signal_plan
    assert signal_at("3@1000=KILL") == ("3", 1000, "KILL")
    assert signal_at("observer@0=STOP") == ("observer", 0, "STOP")
    for bad in ("3@x=KILL", "@5=KILL", "3@5=HUP", "3=KILL", "3@-1=STOP"):
        with pytest.raises(argparse.ArgumentTypeError):
            signal_at(bad)
    plan = (("1", 10, "KILL"), ("observer", 5, "STOP"), ("1", 3, "STOP"))
    assert signal_plan(plan, "1") == [(10, "KILL"), (3, "STOP")]
    assert signal_plan(plan, "2") == []
    spec = replace(FULL, faults=TestFaults(signals=plan, lease_s=2.0))
    assert decode(encode(spec)) == spec
