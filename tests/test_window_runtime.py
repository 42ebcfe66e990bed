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
