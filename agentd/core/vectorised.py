"""Centralised solver over numpy arrays, for large N (10^3 .. 10^5 agents).

The same law functions as every other runner (laws.psillakis.first_order_law /
second_order_law, plants.nonlinear.plant_derivative, rk4.stage_input / combine), called on
arrays that hold one entry per agent. It solves the paper's law on the paper's plants only
and refuses any other (`Unsupported`): the per-agent solver runs every law. Agents are
grouped by their number of parameters l_i (arrays need equal shapes) and regressors by
expression. The coupling xi = L x is a sparse product over the edge list
(numpy.bincount: no scipy needed). Results agree with the per-agent reference solver to
rounding (numpy's transcendental functions and summation order differ from math's), so the
bit-for-bit checks use agentd.core.reference; this solver is for speed and what-ifs.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import groupby

import numpy as np

from agentd.core import rk4
from agentd.core.expr import compile_vector
from agentd.core.laws.psillakis import (
    GAIN_NAMES,
    NUSSBAUM,
    Gains,
    Psillakis,
    first_order_law,
    second_order_law,
)
from agentd.core.model import numpy_ops
from agentd.core.plants.nonlinear import NonlinearPlant, plant_derivative
from agentd.core.schedule import EXCHANGES
from agentd.core.spec import Topology


class Unsupported(ValueError):
    """A topology this solver cannot vectorise (another law or plant than the paper's)."""


def check(topo: Topology) -> None:
    """Unsupported unless every agent runs psillakis on the nonlinear plant with one
    Nussbaum function, in lockstep execution."""
    if topo.settings.execution != "lockstep":
        raise Unsupported("the vectorised solver runs the lockstep only, not execution = "
                          f"{topo.settings.execution!r} (use --solver reference)")
    others = sorted({f"{a.law_name.name} on {a.plant_name.name}" for a in topo.agents
                     if not (isinstance(a.law, Psillakis)
                             and isinstance(a.plant, NonlinearPlant))})
    if others:
        raise Unsupported("the vectorised solver runs law psillakis on plant nonlinear "
                          f"only, not {', '.join(others)} (use --solver reference)")
    if any(tuple(a.law.phi_text) != tuple(a.plant.values["phi"]) for a in topo.agents):
        raise Unsupported("the vectorised solver needs the law's regressor to be the plant's")
    if len({a.law.values["nussbaum"] for a in topo.agents}) > 1:
        raise Unsupported("the vectorised solver needs one Nussbaum function for all agents")


@dataclass
class _Group:
    """Agents with the same number of parameters l; state rows [x, (v), w, theta_hat.., zeta]."""

    index: slice                         # contiguous range of the solver's agent order
    n_params: int
    regressors: list[tuple[slice, object]]   # (range within the group, phi)
    b: np.ndarray
    theta: list[np.ndarray]              # l rows
    xbar: np.ndarray
    gains: Gains                         # fields are arrays over the group


class Coupling:
    """xi = L x as a sparse product: xi_i = d_i x_i - sum_j a_ij x_j. `pulled` is the
    neighbour sum (what an exchange delivers; held constant within a step for "hold")."""

    def __init__(self, topo: Topology, index: dict[str, int]) -> None:
        edges = topo.graph.edges
        self.n = len(topo.agents)
        self.listener = np.array([index[e.listener] for e in edges], dtype=np.intp)
        self.source = np.array([index[e.source] for e in edges], dtype=np.intp)
        self.weight = np.array([e.weight for e in edges])
        self.degree = np.bincount(self.listener, weights=self.weight, minlength=self.n)

    def pulled(self, x: np.ndarray) -> np.ndarray:
        return np.bincount(self.listener, weights=self.weight * x[self.source],
                           minlength=self.n)


def _solver_order(topo: Topology) -> list[int]:
    """Agents sorted by (l_i, regressor) so that every group is a contiguous slice."""
    agents = topo.agents
    return sorted(range(len(agents)),
                  key=lambda k: (agents[k].law.n_params, agents[k].law.phi_text, k))


def _groups(topo: Topology, order_: list[int]) -> list[_Group]:
    order = topo.settings.order
    variables = ("x",) if order == 1 else ("x", "v")
    groups: list[_Group] = []
    start = 0
    for n_params, members in groupby(order_, key=lambda k: topo.agents[k].law.n_params):
        agents = [topo.agents[k] for k in members]
        regressors, lo = [], 0
        for texts, same in groupby(agents, key=lambda a: a.law.phi_text):
            hi = lo + len(list(same))
            regressors.append((slice(lo, hi), compile_vector(texts, variables, "numpy")))
            lo = hi
        gains = Gains(*(np.array([getattr(a.law.gains, f) for a in agents])
                        for f in GAIN_NAMES))
        stop = start + len(agents)
        groups.append(_Group(
            slice(start, stop), n_params, regressors, np.array([a.plant.b for a in agents]),
            [np.array([a.plant.theta[p] for a in agents]) for p in range(n_params)],
            np.array([a.law.xbar for a in agents]), gains))
        start = stop
    return groups


def _initial(topo: Topology, order_: list[int], g: _Group) -> list[np.ndarray]:
    agents = [topo.agents[k] for k in order_[g.index]]
    rows = [np.array([a.state0[0] for a in agents])]
    if topo.settings.order == 2:
        rows.append(np.array([a.state0[1] for a in agents]))
    rows.append(np.zeros(len(agents)))                                     # w(0) = 0
    rows += [np.array([a.law.theta_hat0[p] for a in agents]) for p in range(g.n_params)]
    rows.append(np.array([a.law.zeta0 for a in agents]))
    return rows


def _regressor(g: _Group, measured: list[np.ndarray]) -> list[np.ndarray]:
    if len(g.regressors) == 1:
        return [np.broadcast_to(p, measured[0].shape) for p in g.regressors[0][1](measured)]
    phi = [np.empty_like(measured[0]) for _ in range(g.n_params)]
    for pos, fn in g.regressors:
        for p, value in enumerate(fn([m[pos] for m in measured])):
            phi[p][pos] = value
    return phi


def _derivative(order: int, g: _Group, y: list[np.ndarray], xi: np.ndarray,
                xi_v: np.ndarray | None, n_of) -> list[np.ndarray]:
    split = order
    measured = y[:split]
    w, theta_hat, zeta = y[split], y[split + 1:-1], y[-1]
    phi = _regressor(g, measured)
    if order == 1:
        d_ctrl, sig = first_order_law(w, theta_hat, zeta, measured[0], xi, phi, g.xbar, g.gains,
                                      n_of)
    else:
        d_ctrl, sig = second_order_law(w, theta_hat, zeta, measured[0], measured[1], xi, xi_v,
                                       phi, g.xbar, g.gains, n_of)
    return plant_derivative(order, g.b, g.theta, phi, measured, sig[3]) + d_ctrl


@dataclass
class Result:
    final_state: dict[str, list[float]]   # agent id -> [x, (v), w, theta_hat.., zeta]
    steps: int


def simulate(topo: Topology) -> Result:
    check(topo)
    ops = numpy_ops()
    nussbaum = NUSSBAUM[topo.agents[0].law.values["nussbaum"]]

    def n_of(k: np.ndarray) -> np.ndarray:
        return nussbaum(k, ops)
    s = topo.settings
    order, dt = s.order, s.dt
    order_ = _solver_order(topo)
    coupling = Coupling(topo, {topo.agents[k].id: pos for pos, k in enumerate(order_)})
    groups = _groups(topo, order_)
    degrees = [coupling.degree[g.index] for g in groups]
    ys = [_initial(topo, order_, g) for g in groups]
    exchange = EXCHANGES[s.coupling]
    x_all, v_all = np.empty(coupling.n), np.empty(coupling.n)
    pulled_x = pulled_v = x_all
    with np.errstate(all="ignore"):
        for _ in range(s.n_steps):
            ks: list[list[list[np.ndarray]]] = [[] for _ in groups]
            for stage in range(rk4.STAGES):
                inputs = [rk4.stage_input(y, k[-1] if k else None, stage, dt)
                          for y, k in zip(ys, ks, strict=True)]
                if exchange[stage]:
                    for g, y_in in zip(groups, inputs, strict=True):
                        x_all[g.index] = y_in[0]
                        if order == 2:
                            v_all[g.index] = y_in[1]
                    pulled_x = coupling.pulled(x_all)
                    pulled_v = coupling.pulled(v_all) if order == 2 else None
                for g, d, y_in, k in zip(groups, degrees, inputs, ks, strict=True):
                    xi = d * y_in[0] - pulled_x[g.index]
                    xi_v = d * y_in[1] - pulled_v[g.index] if order == 2 else None
                    k.append(_derivative(order, g, y_in, xi, xi_v, n_of))
            ys = [rk4.combine(y, k, dt) for y, k in zip(ys, ks, strict=True)]
    final: dict[str, list[float]] = {}
    for g, y in zip(groups, ys, strict=True):
        for pos, k in enumerate(order_[g.index]):
            final[topo.agents[k].id] = [float(row[pos]) for row in y]
    return Result(final, s.n_steps)
