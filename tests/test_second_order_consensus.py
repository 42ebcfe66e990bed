"""The Ren-Beard second-order consensus law on double integrators (added through the
plug-in seam alone: its module, its entry point, these tests and its README lines)."""

from __future__ import annotations

import pytest

from agentd.core import reference
from agentd.formats.topology import parse

from conftest import FIRST, shipped


def double_integrators(dim: int = 1, kx: float = 1.0, kv: float = 2.0) -> dict:
    """The paper's graph (omega = (1/9)[2, 2, 2, 3]) with double integrators."""
    data = shipped(FIRST)
    data["name"] = "second-order-consensus"
    data["run"] = {"dt": 0.01, "t_end": 40.0, "tolerance": 1e-6}
    data["defaults"] = {"kx": kx, "kv": kv}
    for k, agent in enumerate(data["agents"]):
        x0, v0 = float(k + 1), [0.5, -1.0, 0.25, 2.0][k]
        agent["x0"] = x0 if dim == 1 else [x0, -x0]
        agent["v0"] = v0 if dim == 1 else [v0, 0.1 * k]
        agent["plant"] = {"model": "integrator", "order": 2, "dim": dim}
        agent["controller"] = {"law": "second-order-consensus"}
    return data


@pytest.mark.parametrize("dim", [1, 2])
def test_second_order_consensus_reaches_its_predicted_point(dim):
    """x_i -> omega^T x(0) + t omega^T v(0), v_i -> omega^T v(0), every component."""
    topo = parse(double_integrators(dim))
    omega = [2 / 9, 2 / 9, 2 / 9, 3 / 9]
    x0 = [a.state0[:dim] for a in topo.agents]
    v0 = [a.state0[dim:] for a in topo.agents]
    t = topo.settings.t_end
    want = ([sum(w * x[k] for w, x in zip(omega, x0, strict=True))
             + t * sum(w * v[k] for w, v in zip(omega, v0, strict=True)) for k in range(dim)]
            + [sum(w * v[k] for w, v in zip(omega, v0, strict=True)) for k in range(dim)])
    assert topo.predicted_outputs() == pytest.approx(want, rel=1e-12)
    traj = reference.simulate(topo)
    for a in topo.agents:
        got = traj.final_state[a.id][:2 * dim]
        assert max(abs(g - p) for g, p in zip(got, want, strict=True)) <= 1e-6


def test_second_order_consensus_needs_a_second_order_plant():
    data = double_integrators()
    data["agents"][0]["plant"]["order"] = 1
    del data["agents"][0]["v0"]
    with pytest.raises(ValueError) as info:
        parse(data, "t.toml")
    assert "second-order-consensus needs a plant of order 2" in str(info.value)


def test_gains_that_differ_give_no_predicted_point():
    data = double_integrators()
    data["agents"][2]["controller"]["kv"] = 3.0
    assert parse(data).predicted_outputs() is None
