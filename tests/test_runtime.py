"""Process-level tests: real agent and observer processes, real Zenoh sessions on loopback,
real .rrd files. Nothing here is mocked."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest

from agentd.core.generate import ring_with_chords
from agentd.core.reference import simulate
from agentd.formats import rrd, wire
from agentd.formats.recording import signal_paths
from agentd.formats.topology import load, with_overrides
from agentd.runtime.exit_codes import ExitCode
from agentd.runtime.launcher import free_loopback_endpoint
from agentd.runtime.zenoh_config import NetworkOptions, open_session

from conftest import FIRST, SECOND, agentd, launch, processes, stage_record

pytestmark = pytest.mark.process


def processes_with(text: str) -> list[int]:
    return processes(text)


@pytest.mark.parametrize("path", [FIRST, SECOND], ids=["case1-first-order",
                                                        "case2-second-order"])
def test_a_recorded_launch_of_a_paper_case_is_the_reference_bit_for_bit(path, tmp_path):
    """Each agent its own process, with the observer: every final state equals the
    centralised solver's, every step of every signal is recorded, Rerun verifies the
    file, and the start-up times are on the launcher's clock."""
    topo = with_overrides(load(path), t_end=10.0)
    rec = tmp_path / "run.rrd"
    result, data = launch(path, tmp_path, "--record", rec, "--t-end", "10")
    assert result.returncode == ExitCode.NOT_REACHED, result.stderr     # t = 10: not yet
    assert "consensus NOT reached" in result.stdout and "omega^T xbar" in result.stdout
    reference = simulate(topo)
    for a in topo.agents:
        agent = data["agents"][a.id]
        assert agent["state"] == reference.final_state[a.id], a.id
        assert agent["steps"] == topo.settings.n_steps
        # On the launcher's clock: past the barrier after start-up began, and the lockstep
        # (run_s) over before the agent's result arrived.
        assert 0 < agent["started_s"] <= data["startup_s"]
        assert agent["started_s"] + agent["run_s"] < agent["launcher_s"]
    recording = rrd.read(str(rec))
    steps = np.arange(topo.settings.n_steps + 1)
    for a in topo.agents:
        for entity in signal_paths(topo, a.id):
            assert np.array_equal(recording.steps(entity), steps), entity
        assert recording.values(f"x/{a.id}")[-1] == data["agents"][a.id]["state"][0]
    check = subprocess.run([sys.executable, "-m", "rerun", "rrd", "verify", str(rec)],
                           capture_output=True, text=True)
    assert check.returncode == 0, check.stderr


@pytest.mark.parametrize("path", [FIRST, SECOND], ids=["first-order", "second-order"])
@pytest.mark.parametrize("coupling", ["exact", "hold"])
def test_distributed_run_equals_the_centralised_solver(path, coupling, tmp_path):
    t_end = "4"
    topo = with_overrides(load(path), t_end=float(t_end), coupling=coupling)
    reference = simulate(topo)
    rec = tmp_path / "short.rrd"
    result, data = launch(path, tmp_path, "--t-end", t_end, "--record", rec,
                          "--coupling", coupling)
    assert result.returncode == 1, result.stderr            # too short to reach consensus
    assert "consensus NOT reached" in result.stdout
    for a in topo.agents:
        got, want = data["agents"][a.id]["state"], reference.final_state[a.id]
        assert max(abs(g - w) for g, w in zip(got, want, strict=True)) <= 1e-12
        assert got == want                                   # in fact bit for bit
    # The recording equals the reference samples at every step, signal by signal.
    recording = rrd.read(str(rec))
    for a in topo.agents:
        log = reference.samples[a.id]
        for field in ["x", "z", "zeta", "n_zeta", "u"] + (["v", "s"] if topo.settings.order
                                                          == 2 else []):
            name = {"n_zeta": "N_zeta"}.get(field, field)
            assert np.array_equal(recording.values(f"{name}/{a.id}"),
                                  np.array(log.columns[field])), (a.id, field)
        assert np.array_equal(recording.values(f"theta_hat/{a.id}"),
                              np.array(log.columns["theta_hat"]))
    graph = recording.static["graph"]
    assert graph["GraphNodes:node_ids"] == [["1", "2", "3", "4"]]
    edges = {(e["first"], e["second"]) for e in graph["GraphEdges:edges"][0]}
    assert edges == {(e.source, e.listener) for e in topo.graph.edges}
    assert graph["GraphEdges:graph_type"] == [[2]]          # directed


def test_start_times_are_the_agents_own_while_the_launcher_is_still_spawning(
        tmp_path, write_topology):
    """24 agents: the first ones pass their start barrier (their neighbours are up) while
    the launcher is still starting the rest and not yet reading their events. started_s
    is when the agent passed it (its own clock), not when the launcher read the line; read
    late, the lockstep of the first agents seemed to end after their results arrived, and
    the harness's lockstep rate at N = 64 came out at half the real one."""
    path = write_topology(ring_with_chords(24, chords=0, t_end=0.3, seed=24))
    result, out = launch(path, tmp_path)
    assert result.returncode in (0, 1), result.stderr
    agents = out["agents"].values()
    assert len(agents) == 24
    for agent in agents:
        assert 0 < agent["started_s"] <= out["startup_s"]
        assert agent["started_s"] + agent["run_s"] < agent["launcher_s"], agent["id"]
    # The first agents were past their barrier before the last one was started, i.e.
    # before the launcher read any event.
    first = min(a["started_s"] for a in agents)
    assert first < out["spawned_s"], (first, out["spawned_s"])


@pytest.mark.parametrize("links", ["unix", "tcp"])
def test_local_links_leave_no_socket_behind_and_tcp_gives_the_same_run(links, tmp_path):
    """Both kinds of local link give the centralised solver's run; the Unix sockets'
    private directory is gone when the launcher ends."""
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    topo = with_overrides(load(FIRST), t_end=1.0)
    result, data = launch(FIRST, tmp_path, "--t-end", "1", "--local-links", links,
                          *(["--insecure"] if links == "tcp" else []),
                          env={"TMPDIR": str(tmp)})
    assert result.returncode == 1, result.stderr
    reference = simulate(topo)
    for a in topo.agents:
        assert data["agents"][a.id]["state"] == reference.final_state[a.id]
    assert list(tmp.iterdir()) == []


def test_sigint_stops_every_child_and_leaves_a_readable_recording(tmp_path):
    run_id = f"sigint-{os.getpid()}"
    rec = tmp_path / "interrupted.rrd"
    proc = subprocess.Popen(
        [sys.executable, "-m", "agentd", "launch", str(FIRST), "--record", str(rec),
         "--run-id", run_id], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    # Wait until the agents are stepping (progress lines on stderr).
    deadline = time.monotonic() + 60
    for line in proc.stderr:
        if line.startswith("step ") and not line.startswith("step 0/"):
            break
        assert time.monotonic() < deadline, "no progress"
    assert len(processes_with(run_id)) == 6                  # launcher + observer + 4 agents
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "Exception" not in err, err
    time.sleep(0.2)
    assert processes_with(run_id) == [], "children left behind"
    recording = rrd.read(str(rec))
    assert len(recording.steps("x/1")) > 10
    check = subprocess.run([sys.executable, "-m", "rerun", "rrd", "verify", str(rec)],
                           capture_output=True, text=True)
    assert check.returncode == 0, check.stderr


MALFORMED_STAGE = [                      # to a first-order run: outputs (x,)
    b"\x00\x01garbage",
    msgpack.packb({"ver": 1, "id": "1", "step": 0, "stage": 0, "x": 1.0, "v": 0.0}),
    stage_record(ver=99, size=1),
    stage_record(step=5, sender=b"2", size=1),
    stage_record(stage=7, size=1),
    stage_record(step=3, stage=1, x=float("nan"), size=1),
    stage_record(x=float("inf"), size=1),
    stage_record(step=10 ** 9, size=1),
    stage_record(step=2),                # (x, v): the wrong length for this run
]
MALFORMED_TELEMETRY = [
    b"\x00\x01garbage",
    msgpack.packb([1, 2]),
    msgpack.packb({"ver": 99, "id": "2", "first": 0}),
    msgpack.packb({"ver": wire.VERSION, "id": "2", "first": "0"}),
]


def test_malformed_messages_are_dropped_counted_and_the_run_completes(tmp_path):
    t_end = "6"
    topo = with_overrides(load(FIRST), t_end=float(t_end))
    reference = simulate(topo)
    run_id = f"inject-{os.getpid()}"
    endpoint = free_loopback_endpoint()
    stop = threading.Event()
    sent = {"n": 0}

    def inject() -> None:
        session = open_session(NetworkOptions(connect=(endpoint,)))
        stage = session.declare_publisher(wire.stage_key(run_id, "1"))
        telemetry = session.declare_publisher(wire.telemetry_key(run_id, "2"))
        try:
            while not stop.is_set():
                for payload in MALFORMED_STAGE:
                    stage.put(payload)
                    sent["n"] += 1
                for payload in MALFORMED_TELEMETRY:
                    telemetry.put(payload)
                time.sleep(0.005)
        finally:
            stage.undeclare()
            telemetry.undeclare()
            session.close()

    injector = threading.Thread(target=inject)
    injector.start()
    try:
        result, data = launch(FIRST, tmp_path, "--t-end", t_end, "--run-id", run_id,
                              "--listen", endpoint, "--insecure",
                              "--record", tmp_path / "inject.rrd")
    finally:
        stop.set()
        injector.join(timeout=30)
    assert sent["n"] > 0
    assert result.returncode == 1, result.stderr             # 6 s: not yet at consensus
    # Agent 4 is the only listener of agent 1's stage key: it dropped and counted them.
    victim = data["agents"]["4"]
    assert victim["dropped"] > 0, victim
    reasons = victim["drop_reasons"]
    assert sum(reasons.values()) == victim["dropped"]
    for expected in ("bad length", "bad version", "wrong sender", "bad tag",
                     "non-finite value", "tag too far ahead"):
        assert reasons.get(expected, 0) > 0, (expected, reasons)
    assert all(data["agents"][i]["dropped"] == 0 for i in ("1", "2", "3"))
    assert data["observer"]["bad_messages"] > 0
    for a in topo.agents:                                    # and the result is unchanged
        assert data["agents"][a.id]["state"] == reference.final_state[a.id]
    recording = rrd.read(str(tmp_path / "inject.rrd"))
    recorded_drops = recording.values("dropped/4")
    assert 0 < recorded_drops[-1] <= victim["dropped"]      # injection went on after the end
    assert (np.diff(recorded_drops) >= 0).all()


def test_missing_neighbour_gives_a_clear_error_not_a_hang(tmp_path):
    t0 = time.monotonic()
    result = agentd("agent", FIRST, "--id", "1", "--run-id", f"alone-{os.getpid()}",
                    "--start-timeout", "1.5", timeout=60)
    assert result.returncode == ExitCode.START_TIMEOUT
    assert "agent 1: after 1.5 s still missing: agent 2, agent 4" in result.stderr
    assert time.monotonic() - t0 < 30


def test_a_killed_agent_stops_its_neighbours_cleanly(tmp_path):
    """kill -9 of one agent mid-run (no restart policy): the launcher names it and stops the
    rest; no process prints a traceback and none is left behind."""
    run_id = f"kill-{os.getpid()}"
    out = tmp_path / "r.json"
    proc = subprocess.Popen(
        [sys.executable, "-m", "agentd", "launch", str(FIRST), "--run-id", run_id,
         "--json", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    for line in proc.stderr:
        if line.startswith("step ") and not line.startswith("step 0/"):
            break
        assert time.monotonic() < deadline, "no progress"
    victim = next(p for p in processes_with(run_id)
                  if "\x00agent\x002\x00" in Path(f"/proc/{p}/cmdline").read_text())
    os.kill(victim, signal.SIGKILL)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 3, err
    assert "launcher: run failed: agent 2 exited with code -9" in err
    assert "Traceback" not in err and "Exception" not in err, err
    assert json.loads(out.read_text())["status"] == "failed"
    time.sleep(0.2)
    assert processes_with(run_id) == []
