"""The floats of both paper cases, both couplings, at full t_end, pinned: SHA-256 of every
sampled series (t, x, v, z, s, zeta, n_zeta, u, theta_hat) and of the final state of every
agent, as the reference solver computed them on commit c181711 (tests/data/
reference_series.json). A refactor of the laws, plants or runtime must leave every one of
them unchanged; `launch` equals the reference solver bit for bit (test_runtime.py,
test_restart.py), so this pins distributed runs too."""

from __future__ import annotations

import functools
import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from agentd.core.reference import simulate
from agentd.core.summary import summarize
from agentd.formats.topology import load, with_overrides

from conftest import FIRST, SECOND

PINNED = json.loads((Path(__file__).parent / "data" / "reference_series.json").read_text())


@functools.cache
def solved(path: Path, coupling: str):
    topo = with_overrides(load(path), coupling=coupling)
    return topo, simulate(topo)


def sha(values) -> str:
    return hashlib.sha256(np.asarray(values, dtype="<f8").tobytes()).hexdigest()


@pytest.mark.slow
@pytest.mark.parametrize("case, path", [("case1", FIRST), ("case2", SECOND)])
@pytest.mark.parametrize("coupling", ["exact", "hold"])
def test_every_series_equals_the_pinned_floats(case, path, coupling):
    _, traj = solved(path, coupling)
    got = {}
    for agent, log in traj.samples.items():
        cols = log.columns
        thetas = sorted(k for k in cols if k == "theta_hat" or k.startswith("theta_hat_"))
        for name, column in cols.items():
            if name not in thetas:
                got[f"{name}/{agent}"] = sha(column)
        # pinned row-major, as the sample log kept them: theta_hat_0, _1, .. of step 0, ...
        got[f"theta_hat/{agent}"] = sha(np.column_stack([cols[k] for k in thetas]).ravel())
        if "v" not in cols:          # first order: v was kept as 0.0, s as z; not series now
            got[f"v/{agent}"] = sha(np.zeros(len(cols["x"])))
            got[f"s/{agent}"] = sha(cols["z"])
        got[f"final/{agent}"] = sha(traj.final_state[agent])
    pinned = PINNED[f"{case}-{coupling}"]
    assert got.keys() == pinned.keys()
    assert [k for k in pinned if got[k] != pinned[k]] == []


@pytest.mark.parametrize("path", [FIRST, SECOND], ids=["case1", "case2"])
def test_paper_case_reaches_the_predicted_consensus_point(path):
    """At the file's full t_end: the paper's point 8/3, within the tolerance (a launched run
    equals this solver bit for bit: test_runtime, test_restart)."""
    topo, traj = solved(path, "exact")
    summary = summarize(topo, {a.id: a.output_of(traj.final_state[a.id]) for a in topo.agents})
    assert summary["predicted"] == pytest.approx(8 / 3, abs=1e-15)
    assert summary["reached"] and summary["error"] <= 1e-3
    for a in topo.agents:
        assert abs(traj.final_state[a.id][0] - 8 / 3) <= 1e-3
