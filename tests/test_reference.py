"""The shared law functions against an independent, vectorised transcription of the paper's
closed loop in matrix form (section 4), integrated with its own RK4."""

import math

import numpy as np
import pytest

from agentd.core.graph import laplacian
from agentd.core.laws.psillakis import NUSSBAUM
from agentd.core.model import MATH
from agentd.core.reference import simulate
from agentd.formats.topology import load, with_overrides

from conftest import FIRST, SECOND

PHI1 = [lambda x: math.sin(x), lambda x: math.cos(x * x), lambda x: 0.5 * x * x + 1,
        lambda x: x * math.sin(x)]
PHI2 = [lambda x, v: math.sin(x) * math.cos(v), lambda x, v: v * math.cos(x * x),
        lambda x, v: 1 + 0.5 * x * v, lambda x, v: math.sin(x + v)]
B = np.array([1.0, -2.0, 2.0, -1.5])
THETA = np.array([1.0, 1.0, -1.0, 2.0])
XBAR = np.array([1.0, 2.0, 3.0, 4.0])
RHO = NU = GAMMA = 0.1
LAM = 1.5


def first_order_rhs(y, L):
    x, w, th, ze = y.reshape(4, 4)
    phi = np.array([f(xi) for f, xi in zip(PHI1, x, strict=True)])
    xi = L @ x
    z = x - XBAR + RHO * w                               # (9)
    alpha = th * phi + RHO * xi
    u = (ze ** 2 * np.cos(ze)) * (alpha + NU * z)       # (21)
    dx = B * u + THETA * phi                            # (5)
    return np.concatenate([dx, xi, GAMMA * phi * z, NU * z ** 2 + z * alpha])


def second_order_rhs(y, L):
    x, v, w, th, ze = y.reshape(5, 4)
    phi = np.array([f(a, b) for f, a, b in zip(PHI2, x, v, strict=True)])
    xi, xi_v = L @ x, L @ v
    z = x - XBAR + RHO * w                               # (9)
    s = v + RHO * xi + LAM * z                           # (25)
    beta = th * phi + LAM * v + RHO * xi_v + LAM * RHO * xi
    u = (ze ** 2 * np.cos(ze)) * (beta + NU * s)        # (31)
    dv = B * u + THETA * phi                            # (6)
    return np.concatenate([v, dv, xi, GAMMA * phi * s, NU * s ** 2 + s * beta])


def rk4(f, y, dt, n, L):
    for _ in range(n):
        k1 = f(y, L)
        k2 = f(y + 0.5 * dt * k1, L)
        k3 = f(y + 0.5 * dt * k2, L)
        k4 = f(y + dt * k3, L)
        y = y + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return y


@pytest.mark.parametrize("path, rhs, order", [(FIRST, first_order_rhs, 1),
                                              (SECOND, second_order_rhs, 2)])
def test_shared_laws_match_the_papers_matrix_form(path, rhs, order):
    topo = with_overrides(load(path), t_end=8.0)
    L = laplacian(topo.graph)
    x0 = np.array([a.state0[0] for a in topo.agents])
    y0 = np.concatenate([x0, np.zeros(4 * (order + 2))])   # v, w, theta_hat, zeta all 0
    expected = rk4(rhs, y0, topo.settings.dt, topo.settings.n_steps, L).reshape(order + 3, 4)
    traj = simulate(topo)
    for k, a in enumerate(topo.agents):
        got = traj.final_state[a.id]          # [x, (v), w, theta_hat, zeta]
        assert got == pytest.approx(list(expected[:, k]), rel=1e-9, abs=1e-11)


def test_samples_hold_every_step_and_the_signals_of_the_law():
    topo = with_overrides(load(FIRST), t_end=1.0)
    log = simulate(topo).samples["3"]
    assert len(log) == topo.settings.n_steps + 1
    c = log.columns
    assert c["t"][0] == 0.0 and c["t"][-1] == pytest.approx(1.0)
    assert c["x"][0] == 3.0 and c["z"][0] == 0.0           # x(0) = xbar, w(0) = 0
    for n in (0, 50, 100):
        assert c["n_zeta"][n] == nussbaum(c["zeta"][n])


def nussbaum(k: float) -> float:
    return NUSSBAUM["k2cos"](k, MATH)


def test_nussbaum_function():
    assert nussbaum(0.0) == 0.0
    assert nussbaum(math.pi) == pytest.approx(-math.pi ** 2)
    assert nussbaum(-2.0) == nussbaum(2.0)                  # even
