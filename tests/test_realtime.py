"""Realtime agent processes (execution = "realtime"): each agent on its own clock, sampling
every period, never waiting; against its simulated twin, when an agent is paused, and under
a flood."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest

from agentd.core.reference import simulate
from agentd.core.twin import link_report
from agentd.formats import rrd
from agentd.formats.topology import load
from agentd.runtime.exit_codes import ExitCode
from agentd.runtime.realtime import Deadlines, Ticker

from conftest import FIRST, continue_after, in_process, launch

CASE1 = ["run.execution=realtime", "run.t_end=2", "network.delay=0.05", "network.loss=0.1",
         "network.seed=3"]


def sets(*items: str) -> list[str]:
    return [a for s in items for a in ("--set", s)]


def test_a_realtime_run_without_late_samples_is_its_twin_bit_for_bit(tmp_path):
    """Paper case 1, period 10 ms, delay 50 ms, 10 % loss, seed 3: no tick missed, no
    sample late, so every recorded float and every link's fate equal the twin's."""
    rec = tmp_path / "rt.rrd"
    result, data = launch(FIRST, tmp_path, *sets(*CASE1), "--record", rec)
    assert result.returncode == ExitCode.NOT_REACHED, result.stderr     # t = 2: not yet
    topo = load(FIRST, overrides=CASE1)
    twin = simulate(topo)
    links = link_report(twin.links)
    for a in topo.agents:
        agent = data["agents"][a.id]
        rt = agent["realtime"]
        assert rt["ticks"] == 201 and rt["skipped"] == 0, rt
        assert all(r["late"] == 0 for r in rt["links"].values()), rt["links"]
        assert agent["state"] == twin.final_state[a.id], a.id
        for name, got in rt["links"].items():
            assert got == links[name], name
        assert rt["lateness_p99_s"] < topo.settings.period
    assert sum(r["lost"] for r in links.values()) > 50                  # 10 % of ~1000
    recording = rrd.read(str(rec))
    for a in topo.agents:
        pairs = recording.agent_columns(a.id)
        assert [k for k, _ in pairs] == [k for k in twin.samples[a.id].keys if k != "t"]
        for column, entity in pairs:
            got = recording.values(entity)
            if column == "late":                     # the wake's, measured; the twin's 0
                assert ((got >= 0) & (got < topo.settings.period)).all(), entity
                continue
            assert np.array_equal(got, np.asarray(twin.samples[a.id].columns[column])), entity
        assert not recording.values(f"missed/{a.id}").any()
    assert "lost" in result.stdout and "age p99" in result.stdout     # the link table


def test_a_paused_agent_misses_ticks_takes_late_samples_and_the_run_completes(tmp_path):
    """Agent 2 stops itself at step 50 (SIGSTOP, --test-signal) and is continued 0.3 s
    later: it holds u over the ticks it missed (no burst), takes the samples that came in
    meanwhile as late, says so on stderr, and the run ends with both counted; the recording
    shows the missed ticks and the late wake."""
    out, rec = tmp_path / "r.json", tmp_path / "paused.rrd"
    proc = subprocess.Popen(
        [sys.executable, "-m", "agentd", "launch", str(FIRST), *sets(*CASE1), "--quiet",
         "--test-signal", "2@50=STOP", "--json", str(out), "--record", str(rec)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    err = continue_after(proc, "\x00agent\x002\x00", 0.3)
    assert proc.returncode == ExitCode.NOT_REACHED, err
    data = json.loads(out.read_text())
    second = data["agents"]["2"]["realtime"]
    assert 20 <= second["skipped"] <= 60, second
    assert second["ticks"] + second["skipped"] == 201
    assert second["links"]["3->2"]["late"] > 0, second["links"]
    assert "agent 2: missed" in err and "Traceback" not in err
    assert all(data["agents"][a]["realtime"]["skipped"] == 0 for a in ("1", "3", "4"))
    recording = rrd.read(str(rec))                   # where: the missed ticks, in a row
    missed = np.nonzero(recording.values("missed/2"))[0]
    assert len(missed) == second["skipped"] and missed[0] >= 50
    assert np.array_equal(missed, np.arange(missed[0], missed[0] + len(missed)))
    late = recording.values("late/2")
    assert late[missed[0]] >= 0.2                    # the wake that found them: 0.3 s late


@pytest.mark.parametrize(("args", "needle"), [
    (["--agents", "1,2", "--run-id", "r"], "--agents: not with execution = \"realtime\""),
    (["--pace", "1"], "--pace: not with execution = \"realtime\""),
    (["--restart", "on-failure"], "run.restart: restarts need execution = \"lockstep\""),
])
def test_what_a_realtime_launch_cannot_do_is_refused(args, needle):
    done = in_process("launch", FIRST, *sets("run.execution=realtime"), *args)
    assert done.returncode == 2 and needle in done.stderr, done.stderr


def test_a_ticker_waits_for_each_tick_and_says_how_many_it_missed():
    """With a fake clock: on time, a little late, and three periods late."""
    now = [0.0]
    ticker = Ticker(1.0, 0.01, clock=lambda: now[0],
                    sleep=lambda s: now.__setitem__(0, now[0] + s))
    assert ticker.wait(0, lambda: False) == (0.0, 0) and now[0] == 1.0
    now[0] = 1.013
    late, missed = ticker.wait(1, lambda: False)
    assert missed == 0 and late == pytest.approx(0.003)
    now[0] = 1.0505
    late, missed = ticker.wait(2, lambda: False)
    assert missed == 3 and late == pytest.approx(0.0305)
    d = Deadlines()
    d.lateness.extend([0.001] * 99 + [0.5])
    d.compute.extend([0.0002] * 100)
    report = d.report(0.01)
    assert report["lateness_p50_s"] == 0.001 and report["lateness_max_s"] == 0.5
    assert report["lateness_p99_s"] == 0.001 and report["ticks"] == 100


def test_a_flood_on_an_agents_key_neither_wedges_nor_stops_the_clock(tmp_path):
    """Tens of thousands of messages on agent 1's stage key (garbage, and well-formed
    samples stamped far ahead), from a separate session, while a realtime run goes on:
    every agent keeps its clock (each tick taken at most a ring's worth of messages per
    in-neighbour), the garbage is counted, and the run completes."""
    import threading

    import msgpack

    from agentd.formats import wire
    from agentd.runtime.launcher import free_loopback_endpoint
    from agentd.runtime.zenoh_config import NetworkOptions, open_session

    from conftest import launch_alongside, wait_until_alive
    run_id, endpoint, stop = f"rt-flood-{os.getpid()}", free_loopback_endpoint(), \
        threading.Event()
    sent = {"n": 0}

    def flood() -> None:
        session = open_session(NetworkOptions(connect=(endpoint,)))
        pub = session.declare_publisher(wire.stage_key(run_id, "1"))
        garbage = msgpack.packb({"ver": 7, "id": "1"})
        try:
            wait_until_alive(session, wire.alive_key(run_id, "4"), stop)
            deadline = time.monotonic() + 60
            while not stop.is_set() and sent["n"] < 60_000 and time.monotonic() < deadline:
                k = sent["n"]
                pub.put(wire.encode_stage("1", 10**6 + k, 0, 9.0) if k % 2 else garbage)
                sent["n"] += 1
        finally:
            pub.undeclare()
            session.close()

    result, data = launch_alongside(flood, stop, tmp_path, "2", run_id, endpoint,
                                    *sets("run.execution=realtime", "network.delay=0.05"))
    assert sent["n"] >= 5_000, sent
    assert result.returncode == ExitCode.NOT_REACHED, result.stderr
    assert "Traceback" not in result.stderr
    for a in data["agents"].values():
        assert a["realtime"]["ticks"] + a["realtime"]["skipped"] == 201
    assert data["agents"]["4"]["dropped"] > 0
