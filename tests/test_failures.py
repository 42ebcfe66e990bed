"""Faults at run time, with real processes and Zenoh sessions on loopback: lost messages, a
flood at an agent's key, a paused observer, a killed launcher, a state that blows up."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh

from agentd.core.reference import simulate
from agentd.formats import rrd, wire
from agentd.formats.topology import load, to_toml, with_overrides
from agentd.runtime.exit_codes import ExitCode
from agentd.runtime.launcher import free_loopback_endpoint
from agentd.runtime.zenoh_config import NetworkOptions, open_session

from conftest import (
    FIRST,
    SECOND,
    agentd,
    assert_every_step_recorded,
    continue_after,
    launch,
    launch_alongside,
    processes,
    shipped,
    wait_until_alive,
)

pytestmark = pytest.mark.process


def assert_equals_reference(data: dict, topo, rec: Path | None = None) -> None:
    reference = simulate(topo)
    for a in topo.agents:
        assert data["agents"][a.id]["state"] == reference.final_state[a.id], a.id
    if rec is not None:
        recording = rrd.read(str(rec))
        assert_every_step_recorded(recording, topo)
        for a in topo.agents:
            assert np.array_equal(recording.values(f"x/{a.id}"),
                                  np.array(reference.samples[a.id].columns["x"]))


@pytest.mark.parametrize("path", [FIRST, SECOND], ids=["first-order", "second-order"])
def test_lost_stage_values_are_recovered_and_the_run_is_bit_identical(path, tmp_path):
    topo = with_overrides(load(path), t_end=2.0)
    rec = tmp_path / "lossy.rrd"
    result, data = launch(path, tmp_path, "--t-end", "2", "--test-drop-fraction", "0.03",
                          "--record", rec)
    assert result.returncode == 1, result.stderr            # 2 s: not at consensus yet
    assert "Traceback" not in result.stderr
    discarded = sum(a["discarded"] for a in data["agents"].values())
    recovered = sum(a["recovered"] for a in data["agents"].values())
    assert discarded > 30 and recovered >= discarded, data["agents"]
    assert_equals_reference(data, topo, rec)


def test_late_stage_values_are_not_fetched_again_and_again(tmp_path):
    """Every agent holds every 16th stage value 0.12 s before sending it: late, not lost.
    A recovery nudge after a fixed 50 ms fetched each of them from the sender's window and
    then dropped it as stale when it landed (1-2 fetches per held value, measured before
    the patience was adaptive); the patience grows instead, and the run stays
    bit-identical."""
    topo = with_overrides(load(FIRST), t_end=2.0)
    result, data = launch(FIRST, tmp_path, "--t-end", "2", "--test-publish-pause", "0.12")
    assert result.returncode == 1, result.stderr            # 2 s: not at consensus yet
    assert "Traceback" not in result.stderr
    agents = data["agents"].values()
    held = len(topo.agents) * (4 * topo.settings.n_steps + 1) // 16
    needless = sum(a["recovered_needlessly"] for a in agents)
    # Fixed 50 ms: 305 of 200 (measured). Adaptive: 2-3 per agent and 3.7 s of decay.
    assert 1 <= needless < held / 2, [(a["recovered"], a["recovered_needlessly"])
                                      for a in agents]
    # Each needless fetch is a value that also landed as sent, dropped as stale; nothing
    # else was dropped but such second copies.
    assert sum(a["drop_reasons"]["stale tag"] for a in agents) >= needless
    assert all(n == 0 for a in agents for reason, n in a["drop_reasons"].items()
               if reason not in ("stale tag", "duplicate tag"))
    assert_equals_reference(data, topo)


def test_a_flood_at_an_agents_key_neither_wedges_nor_changes_the_run(tmp_path):
    """Tens of thousands of well-formed (and malformed) stage messages on agent 1's key,
    which agent 4 listens to, from a separate Zenoh session, while the run goes on."""
    t_end = "3"
    topo = with_overrides(load(FIRST), t_end=float(t_end))
    run_id = f"flood-{os.getpid()}"
    endpoint = free_loopback_endpoint()
    stop = threading.Event()
    sent = {"n": 0}

    def flood() -> None:
        session = open_session(NetworkOptions(connect=(endpoint,)))
        pub = session.declare_publisher(wire.stage_key(run_id, "1"))
        garbage = msgpack.packb({"ver": 7, "id": "1"})
        deadline = time.monotonic() + 60
        try:
            wait_until_alive(session, wire.alive_key(run_id, "4"), stop)
            while not stop.is_set() and sent["n"] < 60_000 and time.monotonic() < deadline:
                k = sent["n"]
                pub.put(wire.encode_stage("1", k % 50, k % 4, 99.0, 0.0) if k % 3 else garbage)
                sent["n"] += 1
        finally:
            pub.undeclare()
            session.close()

    result, data = launch_alongside(flood, stop, tmp_path, t_end, run_id, endpoint)
    assert sent["n"] >= 10_000, sent
    assert "Traceback" not in result.stderr
    # Well-formed forgeries on a neighbour's key cannot be told apart from the neighbour
    # without authentication (see Security), but they never pass silently: either the run
    # is unchanged or agent 4 stops it naming the conflicting values.
    if result.returncode == 1:
        assert_equals_reference(data, topo)
        assert data["agents"]["4"]["dropped"] > 0
    else:
        assert result.returncode == 3, result.stderr
        assert "agent 4: run failed: two different stage values from '1'" in result.stderr
        assert data["status"] == "failed" and data["reasons"], data


def test_an_observer_paused_past_the_zenoh_lease_completes_the_recording(tmp_path):
    """Paper case 1 to t = 40 s with every Zenoh lease at 2 s (`--test-lease`): the observer
    stops itself once it has recorded step 1000 (`--test-signal`, so mid-run on any
    machine) and is continued after twice the lease, when every link of it has been
    dropped: it reconnects, asks for every batch it lacks, and the recording is complete
    and equals the reference."""
    topo = with_overrides(load(FIRST), t_end=40.0)
    rec = tmp_path / "paused.rrd"
    out = tmp_path / "r.json"
    lease = 2.0
    proc = subprocess.Popen([sys.executable, "-m", "agentd", "launch", str(FIRST),
                             "--t-end", "40", "--test-lease", str(lease),
                             "--test-signal", "observer@1000=STOP",
                             "--record", str(rec), "--json", str(out), "--quiet"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    err = continue_after(proc, "\0observer\0", 2 * lease)
    assert proc.returncode == ExitCode.NOT_REACHED, err      # t = 40: not yet at consensus
    data = json.loads(out.read_text())
    assert data["observer"]["missing_batches"] == {}, data["observer"]
    assert data["observer"]["requests"] > 0                   # it did have to ask again
    assert_equals_reference(data, topo, rec)


@pytest.mark.slow
def test_an_observer_whose_links_are_gone_rejoins_and_completes_the_recording(tmp_path):
    """Paper case 1 over 30 s. Once a telemetry batch of every agent is in (they run), the
    observer's session is replaced by one linked to nobody (--test-observer-isolate,
    testing only), as when Zenoh does not form its links again after a pause: every agent
    looks absent. After REJOIN_AFTER_S it joins the mesh again with a new session, asks for
    what it missed (the agents ran on, and finished and waited for it), and the recording
    is complete and equals the reference. (Isolated at once, as before 2026-12-18, the
    observer sometimes left before the agents had passed their barrier: they waited for
    it, nothing was missed, and `requests > 0` failed in CI.)"""
    topo = with_overrides(load(FIRST), t_end=30.0)
    rec = tmp_path / "rejoined.rrd"
    result, data = launch(FIRST, tmp_path, "--t-end", "30", "--record", rec,
                          "--test-observer-isolate")
    assert result.returncode in (0, 1), result.stderr      # 1: consensus not yet at 30 s
    assert "Traceback" not in result.stderr
    assert data["observer"]["rejoins"] >= 1, data["observer"]
    assert data["observer"]["missing_batches"] == {}, data["observer"]
    assert data["observer"]["requests"] > 0                   # it did have to ask again
    assert_equals_reference(data, topo, rec)


def children_with(parent: int, text: str) -> list[int]:
    return processes(text, parent)


def running(pids: list[int]) -> list[int]:
    """Those of pids that still run (a zombie has exited; its reaper may be slow)."""
    out = []
    for pid in pids:
        try:
            state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if state != "Z":
            out.append(pid)
    return out


def progress_step(err_path: Path) -> int:
    """The newest step in the launcher's progress lines ("step N/M ...")."""
    steps = re.findall(r"step (\d+)/", err_path.read_text())
    return int(steps[-1]) if steps else -1


def test_children_stop_cleanly_when_the_launcher_is_killed(tmp_path):
    rec = tmp_path / "orphan.rrd"
    run_id = f"orphan-{os.getpid()}"
    err_path = tmp_path / "launcher.err"
    with open(err_path, "w") as err:
        proc = subprocess.Popen([sys.executable, "-m", "agentd", "launch", str(FIRST),
                                 "--record", str(rec), "--run-id", run_id],
                                stdout=subprocess.DEVNULL, stderr=err)
    deadline = time.monotonic() + 60
    while len(children_with(proc.pid, run_id)) < 5 and time.monotonic() < deadline:
        time.sleep(0.1)
    kids = children_with(proc.pid, run_id)
    assert len(kids) == 5
    kids += children_with(proc.pid, "agentd.runtime.zygote")   # it goes with the launcher
    assert len(kids) == 6
    # Kill once the agents are past a few telemetry batches (the launcher's progress lines),
    # not after a fixed sleep: start-up time differs from machine to machine.
    while progress_step(err_path) < 300 and time.monotonic() < deadline:
        time.sleep(0.05)
    assert progress_step(err_path) >= 300, err_path.read_text()
    proc.kill()
    proc.wait()
    t0 = time.monotonic()
    while running(kids) and time.monotonic() - t0 < 10:
        time.sleep(0.05)
    alive = running(kids)
    assert not alive, ("children left after the launcher died: "
                       + "; ".join(Path(f"/proc/{k}/cmdline").read_text() for k in alive))
    assert time.monotonic() - t0 < 6
    recording = rrd.read(str(rec))                            # footer written, readable
    assert len(recording.steps("x/1")) > 0
    check = subprocess.run([sys.executable, "-m", "rerun", "rrd", "verify", str(rec)],
                           capture_output=True, text=True)
    assert check.returncode == 0, check.stderr


def test_a_launcher_whose_readers_are_gone_finishes_the_run_and_its_json(tmp_path):
    """`agentd launch ... | head -1`: the reader of the launcher's output goes away. Its
    progress lines and summary are then lost, but the run goes on to its end, the JSON
    result and the recording are written, and the exit code is the run's (1: not
    reached over 20 s). Before 2026-12-19 the summary's BrokenPipeError ended the
    launcher before it wrote the JSON, with exit 0."""
    rec, out = tmp_path / "r.rrd", tmp_path / "r.json"
    run_id = f"readers-gone-{os.getpid()}"
    proc = subprocess.Popen([sys.executable, "-m", "agentd", "launch", str(FIRST),
                             "--t-end", "20", "--record", str(rec), "--json", str(out),
                             "--run-id", run_id],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stderr.readline()                   # the first progress line: running
    proc.stdout.close()
    proc.stderr.close()
    assert proc.wait(timeout=120) == 1
    result = json.loads(out.read_text())
    assert result["status"] == "not-reached" and result["run_id"] == run_id
    assert not processes(run_id)
    assert_every_step_recorded(rrd.read(str(rec)), with_overrides(load(FIRST), t_end=20.0))


def test_a_state_that_becomes_non_finite_stops_the_run_with_its_name(tmp_path):
    data = shipped(FIRST)
    data["run"]["t_end"] = 20.0
    data["agents"][2]["plant"]["phi"] = ["x**1000"]
    data["agents"][2]["x0"] = 1.01
    path = tmp_path / "blowup.toml"
    path.write_text(to_toml(data))
    t0 = time.monotonic()
    result, out = launch(path, tmp_path, timeout=120, cwd=tmp_path)
    assert result.returncode == 3, result.stderr
    assert "agent 3: state became non-finite at step" in result.stderr
    assert "Traceback" not in result.stderr
    assert out["status"] == "failed"
    assert out["reasons"][0].startswith("agent 3: state became non-finite at step")
    assert time.monotonic() - t0 < 30
    # A failed run keeps its default run directory (what --resume would need)...
    kept = tmp_path / "runs" / out["run_id"]
    assert sorted(p.name for p in kept.iterdir()), kept
    # ... and one that ends leaves none behind (every agent removed its own part).
    ended, done = launch(FIRST, tmp_path, "--t-end", "1", "--force", cwd=tmp_path)
    assert ended.returncode == 1, ended.stderr                  # consensus not yet at 1 s
    assert sorted(p.name for p in (tmp_path / "runs").iterdir()) == [out["run_id"]]
    assert done["run_id"] != out["run_id"]


def test_a_query_flood_neither_stalls_the_run_nor_goes_unanswered(tmp_path):
    """300 history and 300 window queries at agent 2 during a LAN-mode run: each is answered
    with one reply per item, on the item's own key, and the run is unchanged."""
    t_end = "3"
    topo = with_overrides(load(FIRST), t_end=float(t_end))
    run_id = f"queries-{os.getpid()}"
    endpoint = free_loopback_endpoint()
    got: dict[str, set[str]] = {"history": set(), "window": set()}
    stop = threading.Event()

    def ask() -> None:
        session = open_session(NetworkOptions(connect=(endpoint,)))
        try:
            wait_until_alive(session, wire.alive_key(run_id, "2"), stop)
            for k in range(300):
                for kind, selector in (
                        ("history", f"{wire.history_key(run_id, '2')}/**?"
                                    f"{wire.history_parameters([0, 1, 2])}"),
                        ("window", f"{wire.window_key(run_id, '2')}/**?"
                                   f"{wire.window_parameters(4 * k, 8)}")):
                    for reply in session.get(selector, timeout=2.0,
                                             consolidation=zenoh.ConsolidationMode.NONE):
                        if reply.ok is not None:
                            got[kind].add(str(reply.ok.key_expr))
        finally:
            session.close()

    result, data = launch_alongside(ask, stop, tmp_path, t_end, run_id, endpoint)
    assert result.returncode == 1, result.stderr
    assert_equals_reference(data, topo)
    assert wire.batch_key(run_id, "2", 0) in got["history"]   # served during the run
    assert len(got["window"]) > 8                       # distinct keys: nothing merged


def test_a_second_run_with_the_same_run_id_is_refused(tmp_path):
    run_id = f"twice-{os.getpid()}"
    endpoint = free_loopback_endpoint()
    first = subprocess.Popen([sys.executable, "-m", "agentd", "launch", str(FIRST), "--run-id",
                              run_id, "--listen", endpoint, "--insecure", "--quiet",
                              "--t-end", "30"],
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        # The first run's agents are present on the network (not: their processes exist).
        session = open_session(NetworkOptions(connect=(endpoint,)))
        try:
            for a in ("1", "2", "3", "4"):
                wait_until_alive(session, wire.alive_key(run_id, a))
        finally:
            session.close()
        second = agentd("launch", FIRST, "--run-id", run_id, "--connect", endpoint,
                        "--quiet", timeout=60)
        assert second.returncode == 2, second.stderr
        assert f"run id {run_id} is already in use" in second.stderr
        assert "agent 1" in second.stderr and "Traceback" not in second.stderr
    finally:
        first.send_signal(signal.SIGINT)
        first.communicate(timeout=60)


def test_listen_on_a_port_in_use_is_refused_before_anything_starts():
    import socket
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        result = agentd("launch", FIRST, "--listen", f"tcp/127.0.0.1:{port}", "--insecure",
                        timeout=60)
    assert result.returncode == 2, result.stderr
    assert f"--listen: tcp/127.0.0.1:{port}: port in use" in result.stderr
