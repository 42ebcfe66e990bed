"""One JSON schema for launch, simulate and check; the accuracy report."""

from __future__ import annotations

import json
from dataclasses import replace

import pytest

from agentd.core import accuracy, reference
from agentd.core.graph import omega
from agentd.formats.results import SCHEMA
from agentd.formats.topology import load, with_overrides

from conftest import FIRST, SECOND, agentd, launch

KEYS = {"schema", "command", "status", "reasons", "run", "omega", "predicted", "summary",
        "final_state", "agents"}


def read(path) -> dict:
    data = json.loads(path.read_text())
    assert KEYS <= set(data) and data["schema"] == SCHEMA, data.keys()
    return data


@pytest.mark.process
def test_launch_simulate_and_check_write_one_schema(tmp_path):
    topo = with_overrides(load(SECOND), t_end=2.0)
    assert agentd("check", SECOND, "--json", tmp_path / "c.json").returncode == 0
    assert agentd("simulate", SECOND, "--t-end", "2", "--json", tmp_path / "s.json"
                  ).returncode == 1
    _, launched = launch(SECOND, tmp_path, "--t-end", "2")
    check, sim = read(tmp_path / "c.json"), read(tmp_path / "s.json")
    launched = read(tmp_path / "result.json")
    assert (check["command"], sim["command"], launched["command"]) == ("check", "simulate",
                                                                       "launch")
    assert check["status"] == "ok" and sim["status"] == launched["status"] == "not-reached"
    want = [float(w) for w in omega(topo.graph)]
    for doc in (check, sim, launched):
        assert doc["omega"] == want                               # full precision
        assert doc["predicted"] == topo.predicted_consensus()
        assert doc["run"]["agents"] == ["1", "2", "3", "4"] and doc["run"]["order"] == 2
    assert sim["final_state"] == launched["final_state"]          # same name, same values
    for i, final in sim["final_state"].items():
        assert final["x"] == final["state"][0] and final["v"] == final["state"][1], i
    assert launched["agents"]["1"]["steps"] == topo.settings.n_steps


@pytest.mark.slow
def test_the_error_estimate_is_within_a_factor_2_of_the_true_error(tmp_path):
    """Paper case 1 over its transient (t_end = 20 s): Richardson's estimate from dt/2
    against the error measured with dt/8 (whose own error is 8^4 = 4096 times smaller)."""
    topo = with_overrides(load(FIRST), t_end=20.0)
    coarse = reference.simulate(topo)
    estimate = accuracy.estimate(topo, coarse)
    fine = reference.simulate(replace(topo, settings=replace(topo.settings,
                                                             dt=topo.settings.dt / 8)))
    true = max(abs(c - fine.samples[a.id].columns["x"][8 * n])
               for a in topo.agents
               for n, c in enumerate(coarse.samples[a.id].columns["x"]))
    assert true > 1e-4                                        # RK4's error is visible here
    assert 0.5 <= estimate.x / true <= 2.0, (estimate.x, true)
    dt = estimate.dt_for(1e-6, 20.0)
    assert dt < topo.settings.dt and abs(20.0 / dt - round(20.0 / dt)) < 1e-9
    done = agentd("simulate", FIRST, "--t-end", "20", "--error-estimate", "--accuracy",
                  "1e-6", "--json", tmp_path / "e.json", timeout=300)
    assert "estimated global error of the trajectory" in done.stdout
    got = read(tmp_path / "e.json")["error_estimate"]
    assert got["x"] == estimate.x and got["dt_for_accuracy"] == dt
