"""The paper's distributed adaptive controller (section 4). Pure functions, no I/O.

Equation numbers follow the paper's LaTeX source (every numbered display counted, including
those in the proof of Lemma 1): (9) PI consensus error z_i, (10) w = int L x, (19)/(21)/(22)
first-order adaptation, control and Nussbaum laws, (25) filtered error s_i, (29)/(31)/(32)
second-order adaptation, control and Nussbaum laws.

The controller is built from a ControllerSpec only: its gains, its fixed point xbar_i and its
known regressor phi_i. It never receives b_i or theta_i (those live in plant.PlantParams).
Its own state is [w_i, theta_hat_i (l_i entries), zeta_i].
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields
from typing import NamedTuple

from agentd.core.vector import dot


def nussbaum(k: float, cos: Callable = math.cos) -> float:
    """N(k) = k^2 cos k, the even smooth Nussbaum function of section 2.2.
    (`cos` is numpy.cos when the vectorised solver passes arrays.)"""
    return k * k * cos(k)


@dataclass(frozen=True)
class Gains:
    rho: float    # PI transformation gain, eq. (9)
    nu: float     # error feedback gain, eqs. (21)/(31)
    gamma: float  # adaptation gain, eqs. (19)/(29)
    lam: float    # filter gain lambda of s_i, eq. (25); unused for first-order agents


GAIN_NAMES = tuple(f.name for f in fields(Gains))
"""The gains in declaration order; topology files spell `lam` as `lambda`."""
GAIN_FILE_NAMES = {name: "lambda" if name == "lam" else name for name in GAIN_NAMES}


@dataclass(frozen=True)
class Signal:
    """One scalar signal of an agent, sampled once per step (telemetry, recording, plots)."""

    name: str                 # column name in samples, on the wire and in exports
    entity: str               # Rerun entity path prefix (entity/<agent id>)
    label: str                # what the paper calls it
    orders: tuple[int, ...]   # agent orders that have it


SIGNALS = (
    Signal("x", "x", "position x_i", (1, 2)),
    Signal("v", "v", "velocity v_i", (2,)),
    Signal("z", "z", "PI consensus error z_i (9)", (1, 2)),
    Signal("s", "s", "filtered error s_i (25)", (2,)),
    Signal("zeta", "zeta", "Nussbaum parameter zeta_i", (1, 2)),
    Signal("n_zeta", "N_zeta", "Nussbaum gain N(zeta_i)", (1, 2)),
    Signal("u", "u", "control input u_i", (1, 2)),
)
"""Every scalar signal; theta_hat_i (l_i entries) is the one vector signal."""
SIGNAL_NAMES = tuple(sig.name for sig in SIGNALS)


def signals_of(order: int) -> tuple[Signal, ...]:
    """The signals an agent of this order has (first-order agents have no v_i, s_i)."""
    return tuple(sig for sig in SIGNALS if order in sig.orders)


@dataclass(frozen=True)
class ControllerSpec:
    order: int
    xbar: float
    gains: Gains
    phi: Callable[[Sequence[float]], list[float]]
    n_params: int
    theta_hat0: tuple[float, ...]
    zeta0: float = 0.0


class Signals(NamedTuple):
    """What one evaluation of the law produces besides the state derivative."""

    z: float
    s: float        # equals z for first-order agents (there is no filtered error)
    n_zeta: float   # N(zeta_i)
    u: float


def first_order_law(w: float, theta_hat: Sequence[float], zeta: float, x: float, xi: float,
                    phi: Sequence[float], xbar: float, g: Gains, cos: Callable = math.cos
                    ) -> tuple[list[float], Signals]:
    """d/dt [w, theta_hat, zeta] and the signals for x_i' = b_i u_i + theta_i^T phi_i(x_i).

    Plain arithmetic only: every argument may also be a numpy array over many agents (the
    vectorised solver), with theta_hat and phi sequences of such arrays."""
    z = x - xbar + g.rho * w                                   # (9)
    alpha = dot(theta_hat, phi) + g.rho * xi
    n_zeta = nussbaum(zeta, cos)
    u = n_zeta * (alpha + g.nu * z)                            # (21)
    d_theta = [g.gamma * p * z for p in phi]                   # (19)
    d_zeta = g.nu * z * z + z * alpha                          # (22)
    return [xi, *d_theta, d_zeta], Signals(z, z, n_zeta, u)    # w' = xi, (10)


def second_order_law(w: float, theta_hat: Sequence[float], zeta: float, x: float, v: float,
                     xi: float, xi_v: float, phi: Sequence[float], xbar: float, g: Gains,
                     cos: Callable = math.cos) -> tuple[list[float], Signals]:
    """d/dt [w, theta_hat, zeta] and the signals for x_i'' = b_i u_i + theta_i^T phi_i(x_i, v_i).
    Arrays allowed as in first_order_law."""
    z = x - xbar + g.rho * w                                   # (9)
    s = v + g.rho * xi + g.lam * z                             # (25)
    beta = (dot(theta_hat, phi) + g.lam * v + g.rho * xi_v
            + g.lam * g.rho * xi)
    n_zeta = nussbaum(zeta, cos)
    u = n_zeta * (beta + g.nu * s)                             # (31)
    d_theta = [g.gamma * p * s for p in phi]                   # (29)
    d_zeta = g.nu * s * s + s * beta                           # (32)
    return [xi, *d_theta, d_zeta], Signals(z, s, n_zeta, u)


class Controller:
    """Agent i's controller: measurements and neighbour coupling in, u_i and d/dt state out."""

    def __init__(self, spec: ControllerSpec) -> None:
        self.spec = spec
        self.state_size = 2 + spec.n_params

    def initial_state(self) -> list[float]:
        return [0.0, *self.spec.theta_hat0, self.spec.zeta0]   # w(0) = 0

    def evaluate(self, state: Sequence[float], measured: Sequence[float], xi: float,
                 xi_v: float, cos: Callable = math.cos) -> tuple[list[float], Signals]:
        """(`cos` is the tracer's when agentd.core.trace records this law.)"""
        spec = self.spec
        w, theta_hat, zeta = state[0], state[1:-1], state[-1]
        phi = spec.phi(measured)
        if spec.order == 1:
            return first_order_law(w, theta_hat, zeta, measured[0], xi, phi, spec.xbar,
                                   spec.gains, cos)
        return second_order_law(w, theta_hat, zeta, measured[0], measured[1], xi, xi_v, phi,
                                spec.xbar, spec.gains, cos)
