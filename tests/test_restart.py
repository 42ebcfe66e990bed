"""Crash, stall and restart: checkpoints on disk, and whole runs that lose processes (kill -9,
SIGSTOP past the Zenoh lease) yet end bit-identical to an uninterrupted run."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from agentd.core.generate import ring_with_chords
from agentd.core.node import build_node
from agentd.core.reference import simulate
from agentd.formats import checkpoint, rrd
from agentd.formats.recording import signal_paths
from agentd.formats.topology import load, to_toml, with_overrides
from agentd.runtime.exit_codes import ExitCode
from agentd.runtime.placement import MESH_LIMIT

from conftest import FIRST, SECOND, processes


def test_checkpoint_round_trip_is_bit_exact(tmp_path):
    topo = with_overrides(load(SECOND), t_end=0.5)
    node = build_node(topo, "2")
    snap = node.snapshot()
    snap["integrator"]["y"] = [2.666666666666667, -1.2345678901234567e-300, 5e-324]
    path = checkpoint.write(tmp_path, 7, snap)
    assert path.name == "ckpt-000000000007.ckpt"
    assert checkpoint.decode(path.read_bytes()) == snap
    assert oct(path.stat().st_mode & 0o777) and not list(tmp_path.glob("*.tmp"))


def test_a_corrupt_or_truncated_checkpoint_falls_back_to_the_previous_one(tmp_path):
    snaps = {step: {"version": 1, "step": step} for step in (100, 200, 300)}
    for step, snap in snaps.items():
        checkpoint.write(tmp_path, step, snap)
    newest = checkpoint.path_for(tmp_path, 300)
    data = bytearray(newest.read_bytes())
    data[-1] ^= 0xFF                                           # one flipped bit
    newest.write_bytes(bytes(data))
    checkpoint.path_for(tmp_path, 200).write_bytes(data[:20])  # truncated
    got, refused = checkpoint.latest(tmp_path)
    assert got == snaps[100]
    assert len(refused) == 2 and "checksum mismatch" in refused[0]
    assert "checksum mismatch" in refused[1] or "not an agentd" in refused[1]


def test_only_the_newest_checkpoints_are_kept(tmp_path):
    for step in range(10):
        checkpoint.write(tmp_path, step, {"step": step})
    assert sorted(p.name for p in tmp_path.glob("*.ckpt")) == [
        f"ckpt-{s:012d}.ckpt" for s in range(10 - checkpoint.KEEP, 10)]
    empty = tmp_path / "none"
    empty.mkdir()
    assert checkpoint.latest(empty) == (None, [])


def pids_of(run_id: str, role: str) -> list[int]:
    """Agent or observer processes of this run whose command line has `role`."""
    return [p for p in processes(role) if p in processes(run_id)
            and "\0launch\0" not in Path(f"/proc/{p}/cmdline").read_text()]


def faulty_run(path: Path, tmp_path: Path, *args: str, t_end: float
               ) -> tuple[int, str, dict]:
    """Launch with --restart on-failure; at 1/12, 2/12, 3/12 and 4/12 of the steps three
    agents and the observer kill -9 themselves, at 5/12 an agent stops itself (SIGSTOP; the
    launcher kills and restarts it after 3 s of silence, `--test-hang-after`, 5 s by
    default, before the 10 s Zenoh lease would have dropped it). The faults are the
    processes' own (`--test-signal`), so they land at these steps on any machine, however
    fast the run; a restarted process does not repeat its fault."""
    run_id = f"restart-{os.getpid()}-{len(args)}"
    topo = with_overrides(load(path), t_end=t_end)
    n = topo.settings.n_steps
    victims = [("1", "KILL"), ("3", "KILL"), ("observer", "KILL"), ("2", "KILL"),
               ("4", "STOP")]
    for k, (who, sig) in enumerate(victims, start=1):
        args = (*args, "--test-signal", f"{who}@{n * k // 12}={sig}")
    out = tmp_path / "r.json"
    proc = subprocess.run(
        [sys.executable, "-m", "agentd", "launch", str(path), "--restart", "on-failure",
         "--record", str(tmp_path / "r.rrd"), "--json", str(out), "--run-id", run_id,
         "--run-dir", str(tmp_path / "run"), "--t-end", str(t_end), "--test-hang-after", "3",
         *args],
        capture_output=True, text=True, timeout=400)
    return proc.returncode, proc.stderr, json.loads(out.read_text())


def assert_bit_identical(topo, data: dict, rec: Path) -> None:
    reference = simulate(topo)
    for a in topo.agents:
        assert data["agents"][a.id]["state"] == reference.final_state[a.id], a.id
    recording = rrd.read(str(rec))
    steps = np.arange(topo.settings.n_steps + 1)
    for a in topo.agents:
        for entity in signal_paths(topo, a.id):
            assert np.array_equal(recording.steps(entity), steps), entity   # exactly once
        log = reference.samples[a.id]
        for field, entity in (("x", "x"), ("u", "u"), ("zeta", "zeta"), ("n_zeta", "N_zeta")):
            assert np.array_equal(recording.values(f"{entity}/{a.id}"),
                                  np.array(log.columns[field])), (a.id, field)
    verify = subprocess.run([sys.executable, "-m", "rerun", "rrd", "verify", str(rec)],
                            capture_output=True, text=True)
    assert verify.returncode == 0, verify.stderr


@pytest.mark.process
@pytest.mark.slow
@pytest.mark.parametrize(("path", "args", "t_end"),
                         [(FIRST, (), 40.0), (SECOND, ("--coupling", "hold"), 40.0)],
                         ids=["case1-exact", "case2-hold"])
def test_a_run_survives_kills_and_a_stop_and_ends_bit_identical(path, args, t_end, tmp_path):
    """Both paper cases to t = 40 (4000 steps; not yet at consensus, which the reference
    solver reaches at the full t_end: test_reference_hashes): five faults, every one
    survived, and every recorded float is the reference's."""
    code, log, data = faulty_run(path, tmp_path, *args, t_end=t_end)
    assert code == ExitCode.NOT_REACHED, log
    assert log.count("restarting it") == 5, log
    assert "silent for" in log and "Traceback" not in log
    assert data["status"] == "not-reached"
    topo = with_overrides(load(path), t_end=t_end)
    if args:
        topo = with_overrides(topo, coupling="hold")
    assert_bit_identical(topo, data, tmp_path / "r.rrd")
    assert not list((tmp_path / "run").glob("agent-*/ckpt-*")), "checkpoints left"


@pytest.mark.process
@pytest.mark.slow
def test_above_the_mesh_limit_the_sparse_mesh_survives_kills_and_a_stop(tmp_path):
    """MESH_LIMIT + 4 agents (a ring with chords) and the observer: the children link along
    the graph's edges only (placement.sparse_links). Each agent's Zenoh peers at its start
    barrier are its graph neighbours and the observer, a restarted one's too; the five
    faults of faulty_run are survived and the run ends bit-identical, every step recorded
    once."""
    path = tmp_path / "ring.toml"
    path.write_text(to_toml(ring_with_chords(MESH_LIMIT + 4, t_end=6.0, seed=20)))
    code, log, data = faulty_run(path, tmp_path, "--checkpoint-every", "40", t_end=6.0)
    assert code in (0, 1), log
    assert log.count("restarting it") == 5, log
    assert "Traceback" not in log
    topo = with_overrides(load(path), t_end=6.0)
    graph = topo.graph
    for a in topo.agents:
        linked = {j for j, _ in graph.in_neighbours(a.id)} | set(graph.out_neighbours(a.id))
        assert data["agents"][a.id]["peers_at_start"] == len(linked) + 1, a.id
    assert any(data["agents"][a]["resumed_from"] for a in ("1", "2", "3", "4")), log
    assert_bit_identical(topo, data, tmp_path / "r.rrd")


@pytest.mark.process
def test_a_resumed_agent_takes_the_whole_gap_from_the_windows_under_hold_coupling(tmp_path):
    """Under hold coupling a chunk of 64 tags holds 16 values. Agent 2 is killed 0.25 s after
    its checkpoint at step 3000 (3000 steps before the end). Resumed, it fetches the whole
    gap from its in-neighbours' windows chunk by chunk, instead of taking one chunk and
    waiting for the rest one nudge at a time (before 2026-12-18: 15-20 steps/s for up to a
    minute). The run ends bit-identical."""
    run_id = f"hold-resume-{os.getpid()}"
    topo = with_overrides(load(FIRST), t_end=60.0, coupling="hold", checkpoint_every=3000)
    out, run_dir = tmp_path / "r.json", tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "agentd", "launch", str(FIRST), "--t-end", "60", "--coupling",
         "hold", "--checkpoint-every", "3000", "--restart", "on-failure", "--run-id", run_id,
         "--run-dir", str(run_dir), "--json", str(out), "--quiet"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    marker = checkpoint.path_for(checkpoint.agent_dir(run_dir, "2"), 3000)
    deadline = time.monotonic() + 60
    while not marker.exists():
        assert time.monotonic() < deadline and proc.poll() is None, "no checkpoint at 3000"
        time.sleep(0.02)
    time.sleep(0.25)
    os.kill(pids_of(run_id, "\x00agent\x002\x00")[0], signal.SIGKILL)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 1, err                      # 60 s: consensus not reached yet
    assert "agent 2 was killed by signal 9; restarting it" in err
    data = json.loads(out.read_text())
    agent = data["agents"]["2"]
    assert agent["resumed_from"] == 3000, agent
    assert agent["recovered"] >= 50, agent                # 0.25 s of steps: chunks
    assert agent["recovered_by_nudge"] < agent["recovered"] / 4, agent
    reference = simulate(topo)
    for a in topo.agents:
        assert data["agents"][a.id]["state"] == reference.final_state[a.id], a.id


@pytest.mark.process
def test_a_neighbour_that_stops_sending_fails_the_run_after_the_stall_timeout(tmp_path):
    """Without --restart, agent 3 stopped (SIGSTOP) mid-run: the first agent that waits for
    a value (from 3, or from 2, which waits for 3) gives up after --stall-timeout (2 s here,
    before the launcher's 5 s hang check), naming the sender, step and stage, and exits 4;
    the launcher fails the run (exit 3), names agent 3 as the one that had gone silent
    (whichever agent timed out first), and leaves no child."""
    run_id = f"stall-{os.getpid()}"
    proc = subprocess.Popen(
        [sys.executable, "-m", "agentd", "launch", str(FIRST), "--run-id", run_id,
         "--stall-timeout", "2", "--json", str(tmp_path / "r.json")],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    for line in proc.stderr:
        if line.startswith("step ") and not line.startswith("step 0/"):
            break
    victim = pids_of(run_id, "\x00agent\x003\x00")[0]
    os.kill(victim, signal.SIGSTOP)
    stopped, log, waited = time.monotonic(), [], 0.0
    for line in proc.stderr:
        log.append(line)
        if "no stage value from" in line and not waited:
            waited = time.monotonic() - stopped
        if "stopping the run" in line:     # after the launcher looked for silent children
            break
    os.kill(victim, signal.SIGCONT)
    _, rest = proc.communicate(timeout=60)
    err = "".join(log) + rest
    assert proc.returncode == 3, err
    assert waited >= 2.0 and "within 2 s" in err and "exited with code 4" in err, err
    assert "Traceback" not in err and not processes(run_id)
    result = json.loads((tmp_path / "r.json").read_text())
    assert result["status"] == "failed"
    silent = [r for r in result["reasons"] if "silent" in r]
    assert len(silent) == 1 and silent[0].startswith("agent 3 had been silent for "), result
    assert f"launcher: {silent[0]}" in err, err


@pytest.mark.process
def test_max_restarts_ends_the_run_with_a_clear_message(tmp_path):
    """With max_restarts = 0 the first kill ends the run, naming the process."""
    run_id = f"maxr-{os.getpid()}"
    proc = subprocess.Popen(
        [sys.executable, "-m", "agentd", "launch", str(FIRST), "--restart", "on-failure",
         "--max-restarts", "0", "--run-id", run_id, "--run-dir", str(tmp_path / "run")],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    for line in proc.stderr:
        if line.startswith("step ") and not line.startswith("step 0/"):
            break
    os.kill(pids_of(run_id, "\x00agent\x002\x00")[0], signal.SIGKILL)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 3
    assert "agent 2 was killed by signal 9 after 0 restarts (max_restarts)" in err


def test_a_child_is_hung_after_5_s_of_silence_but_has_the_start_timeout_to_say_its_first_line():
    from agentd.runtime.child import ChildSpec
    from agentd.runtime.launcher import HUNG_AFTER_S, Child

    spec = ChildSpec("observer", "t.toml", "r", out="r.rrd")
    child = Child("observer", None, spec, 0, heard=100.0)  # type: ignore[arg-type]  # no process
    assert not child.hung(100.0 + 2 * HUNG_AFTER_S, start_grace=30.0)   # still starting
    assert child.hung(100.0 + 30.5, start_grace=30.0)                  # never started
    child.spoke = True
    assert not child.hung(100.0 + HUNG_AFTER_S - 0.1, start_grace=30.0)
    assert child.hung(100.0 + HUNG_AFTER_S + 0.1, start_grace=30.0)
