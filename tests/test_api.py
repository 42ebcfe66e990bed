"""The documented Python API: agentd.load, agentd.simulate, agentd.read_recording."""

from __future__ import annotations

import numpy as np
import pytest

import agentd
from agentd.core.reference import simulate
from agentd.formats.topology import TopologyError, load, with_overrides

from conftest import FIRST
from conftest import agentd as run_cli


def test_load_applies_overrides_and_run_settings_as_the_command_line_does():
    topo = agentd.load(FIRST, t_end=2.0, overrides=["defaults.gamma=0.2"])
    assert topo.settings.t_end == 2.0 and topo.agent("4").law.gains.gamma == 0.2
    with pytest.raises(TopologyError):
        agentd.load(FIRST, overrides=["agents.1.controller.nussbaum=nope"])


def test_simulate_gives_the_reference_solvers_floats():
    traj = agentd.simulate(FIRST, t_end=1.0)
    want = simulate(with_overrides(load(FIRST), t_end=1.0))
    for agent, log in want.samples.items():
        for key, column in log.columns.items():
            assert np.array_equal(traj.samples[agent].columns[key], column)
    assert agentd.simulate(agentd.load(FIRST, t_end=1.0)).final_state == want.final_state


def test_read_recording_reads_what_simulate_recorded(tmp_path):
    path = tmp_path / "r.rrd"
    assert run_cli("simulate", FIRST, "--t-end", "1", "--record", path).returncode in (0, 1)
    rec = agentd.read_recording(path)
    want = agentd.simulate(FIRST, t_end=1.0)
    assert np.array_equal(rec.values("x/2"), want.samples["2"].columns["x"])
    assert rec.run["laws"][0].startswith("psillakis")
