"""The windowed exchange over real processes and Zenoh sessions on loopback: a recorded
launch computes the reference's floats bit for bit in every recorded series (both paper
cases, both couplings), and so does a run that loses messages and processes (kill -9, a
stop past the hang limit) and resumes them from window-boundary checkpoints."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from test_restart import assert_bit_identical, faulty_run

from agentd.core.reference import simulate
from agentd.formats import rrd
from agentd.formats.recording import signal_paths
from agentd.formats.topology import load, with_overrides
from agentd.runtime.exit_codes import ExitCode

from conftest import FIRST, SECOND, launch

pytestmark = pytest.mark.process


def recorded_series(topo, recording, reference) -> int:
    """Every series of every agent in the recording equals the reference's; how many."""
    compared = 0
    for a in topo.agents:
        log = reference.samples[a.id]
        for key in log.columns:
            if key == "t":
                continue
            entity = f"{ {'n_zeta': 'N_zeta'}.get(key, key)}/{a.id}"
            if entity not in signal_paths(topo, a.id):
                continue
            assert np.array_equal(recording.values(entity), np.array(log.columns[key])), entity
            compared += 1
    return compared


@pytest.mark.parametrize("path", [FIRST, SECOND], ids=["case1", "case2"])
@pytest.mark.parametrize("coupling", ["exact", "hold"])
def test_a_windowed_launch_records_the_reference_bit_for_bit(path, coupling, tmp_path):
    t_end, window = 3.0, 20
    topo = with_overrides(load(path), t_end=t_end, coupling=coupling, exchange="window",
                          window=window)
    reference = simulate(topo)
    rec = tmp_path / "w.rrd"
    result, data = launch(path, tmp_path, "--t-end", str(t_end), "--coupling", coupling,
                          "--exchange", "window", "--window", str(window), "--record", rec)
    assert result.returncode == ExitCode.NOT_REACHED, result.stderr
    assert (data["run"]["exchange"], data["run"]["window"]) == ("window", window)
    n = topo.settings.n_steps
    for a in topo.agents:
        agent = data["agents"][a.id]
        assert agent["state"] == reference.final_state[a.id], a.id
        assert agent["steps"] == n and agent["dropped"] == 0, agent
        w = agent["window"]
        assert w["size"] == window and w["windows"] == n // window
        # fewer round trips than the lockstep's message per exchange point (4 per step
        # exact, 1 hold): the window gains most where the lockstep exchanges most
        assert w["messages"] < n * (4 / 2 if coupling == "exact" else 1)
    recording = rrd.read(str(rec))
    steps = np.arange(n + 1)
    for a in topo.agents:
        for entity in signal_paths(topo, a.id):
            assert np.array_equal(recording.steps(entity), steps), entity
    assert recorded_series(topo, recording, reference) >= 5 * len(topo.agents)
    check = subprocess.run([sys.executable, "-m", "rerun", "rrd", "verify", str(rec)],
                           capture_output=True, text=True)
    assert check.returncode == 0, check.stderr


@pytest.mark.slow
@pytest.mark.parametrize(("path", "coupling"), [(FIRST, "exact"), (SECOND, "hold")],
                         ids=["case1-exact", "case2-hold"])
def test_a_windowed_run_survives_lost_messages_kills_and_a_stop_bit_identical(
        path, coupling, tmp_path):
    """faulty_run's five faults (three agents and the observer kill -9 themselves, one
    agent stops itself), 3 % of the received messages discarded, checkpoints every 100
    steps (every 5th window boundary): every fault survived, every recorded float the
    reference's."""
    t_end = 12.0
    code, log, data = faulty_run(path, tmp_path, "--exchange", "window", "--window", "20",
                                 "--coupling", coupling, "--checkpoint-every", "100",
                                 "--test-drop-fraction", "0.03", t_end=t_end)
    assert code == ExitCode.NOT_REACHED, log
    assert log.count("restarting it") == 5, log
    assert "Traceback" not in log
    topo = with_overrides(load(path), t_end=t_end, coupling=coupling)
    assert sum(a["discarded"] for a in data["agents"].values()) > 0
    assert sum(a["recovered"] for a in data["agents"].values()) > 0
    assert any(data["agents"][a]["resumed_from"] for a in ("1", "2", "3")), log
    assert_bit_identical(topo, data, tmp_path / "r.rrd")
    assert not list((tmp_path / "run").glob("agent-*/ckpt-*")), "checkpoints left"


def test_a_flood_on_an_agents_key_is_counted_and_the_window_run_stays_exact(tmp_path):
    """Thousands of messages on agent 1's stage key from a separate session during a
    windowed run: garbage, and well-formed window messages no honest agent 1 sends (for
    the window after the last, for iterations far ahead). Each is
    dropped and counted; none ends a window early: every agent's state is the
    reference's bit for bit."""
    import os
    import threading
    import time

    import msgpack

    from agentd.core.window import WindowMessage
    from agentd.formats import wire
    from agentd.runtime.launcher import free_loopback_endpoint
    from agentd.runtime.zenoh_config import NetworkOptions, open_session

    from conftest import launch_alongside, wait_until_alive
    t_end, window = 2.0, 20
    topo = with_overrides(load(FIRST), t_end=t_end, exchange="window", window=window)
    n_windows = topo.settings.n_steps // window
    run_id, endpoint, stop = f"win-flood-{os.getpid()}", free_loopback_endpoint(), \
        threading.Event()
    sent = {"n": 0}
    zeros = (0,) * len(topo.agents)
    values = b"\0" * 8 * (4 * window + 1)
    forged = [msgpack.packb({"ver": 7, "id": "1"})] + [
        wire.encode_window("1", WindowMessage(w, k, 1, values, zeros, zeros))
        for w, k in ((n_windows, 1), (0, 10**6), (1, 10**6))]

    def flood() -> None:
        session = open_session(NetworkOptions(connect=(endpoint,)))
        pub = session.declare_publisher(wire.stage_key(run_id, "1"))
        try:
            wait_until_alive(session, wire.alive_key(run_id, "4"), stop)
            deadline = time.monotonic() + 60
            while not stop.is_set() and sent["n"] < 40_000 and time.monotonic() < deadline:
                pub.put(forged[sent["n"] % len(forged)])
                sent["n"] += 1
        finally:
            pub.undeclare()
            session.close()

    result, data = launch_alongside(flood, stop, tmp_path, str(t_end), run_id, endpoint,
                                    "--exchange", "window", "--window", str(window))
    assert sent["n"] >= 1_000, sent
    assert result.returncode == ExitCode.NOT_REACHED, result.stderr
    assert "Traceback" not in result.stderr
    reference = simulate(topo)
    for a in topo.agents:
        assert data["agents"][a.id]["state"] == reference.final_state[a.id], a.id
    reasons = data["agents"]["4"]["drop_reasons"]     # agent 4 listens to agent 1
    assert reasons["bad length"] > 0 and reasons["window too far ahead"] > 0
    assert reasons["iteration too far ahead"] > 0 and reasons["conflicting value"] == 0
