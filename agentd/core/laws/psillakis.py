"""The paper's distributed adaptive controller (section 4): PI consensus error
transformation with a Nussbaum gain, for first- and second-order agents whose control
directions are unknown and may differ. Pure functions, no I/O.

Equation numbers follow the paper's LaTeX source (every numbered display counted, including
those in the proof of Lemma 1): (9) PI consensus error z_i, (10) w = int L x, (19)/(21)/(22)
first-order adaptation, control and Nussbaum laws, (25) filtered error s_i, (29)/(31)/(32)
second-order adaptation, control and Nussbaum laws.

The law knows its gains, its fixed point xbar_i and the known regressor phi_i (the plant's
public structure); never b_i or theta_i. Its own state is [w_i, theta_hat_i (l_i), zeta_i].
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from agentd.core.model import Interface, Law, Param, Series
from agentd.core.vector import dot, weighted_disagreement

# The Nussbaum functions N(k) of section 2.2 a topology may choose (`nussbaum = ...`).
NUSSBAUM: dict[str, Callable[[Any, Any], Any]] = {
    "k2cos": lambda k, ops: k * k * ops.cos(k),                 # the paper's k^2 cos k
    "k2sin": lambda k, ops: k * k * ops.sin(k),                 # k^2 sin k
    "expcos": lambda k, ops: ops.exp(k * k) * ops.cos(ops.pi * k / 2),   # e^{k^2} cos(pi k/2)
}


@dataclass(frozen=True)
class Gains:
    rho: float    # PI transformation gain, eq. (9)
    nu: float     # error feedback gain, eqs. (21)/(31)
    gamma: float  # adaptation gain, eqs. (19)/(29)
    lam: float    # filter gain lambda of s_i, eq. (25); unused for first-order agents


GAIN_NAMES = ("rho", "nu", "gamma", "lam")
"""The gains in declaration order; topology files spell `lam` as `lambda`."""


def first_order_law(w: Any, theta_hat: Sequence, zeta: Any, x: Any, xi: Any,
                    phi: Sequence, xbar: Any, g: Gains, n_of: Callable[[Any], Any]
                    ) -> tuple[list, tuple]:
    """d/dt [w, theta_hat, zeta] and (z, s = z, N(zeta), u) for x_i' = b_i u_i +
    theta_i^T phi_i(x_i). Plain arithmetic only: every argument may also be a numpy array
    over many agents (the vectorised solver)."""
    z = x - xbar + g.rho * w                                   # (9)
    alpha = dot(theta_hat, phi) + g.rho * xi
    n_zeta = n_of(zeta)
    u = n_zeta * (alpha + g.nu * z)                            # (21)
    d_theta = [g.gamma * p * z for p in phi]                   # (19)
    d_zeta = g.nu * z * z + z * alpha                          # (22)
    return [xi, *d_theta, d_zeta], (z, z, n_zeta, u)           # w' = xi, (10)


def second_order_law(w: Any, theta_hat: Sequence, zeta: Any, x: Any, v: Any, xi: Any,
                     xi_v: Any, phi: Sequence, xbar: Any, g: Gains,
                     n_of: Callable[[Any], Any]) -> tuple[list, tuple]:
    """d/dt [w, theta_hat, zeta] and (z, s, N(zeta), u) for x_i'' = b_i u_i +
    theta_i^T phi_i(x_i, v_i). Arrays allowed as in first_order_law."""
    z = x - xbar + g.rho * w                                   # (9)
    s = v + g.rho * xi + g.lam * z                             # (25)
    beta = (dot(theta_hat, phi) + g.lam * v + g.rho * xi_v
            + g.lam * g.rho * xi)
    n_zeta = n_of(zeta)
    u = n_zeta * (beta + g.nu * s)                             # (31)
    d_theta = [g.gamma * p * s for p in phi]                   # (29)
    d_zeta = g.nu * s * s + s * beta                           # (32)
    return [xi, *d_theta, d_zeta], (z, s, n_zeta, u)


def consensus_point(omega: Sequence[float], xbar: Sequence[float],
                    rho: Sequence[float]) -> float:
    """The predicted limit of every x_i (Lemma 1, Theorems 1-2): omega^T xbar with a common
    rho. With per-agent rho_i the same argument gives x = xbar + z - R w, omega^T w' =
    omega^T L x = 0 and w(0) = 0, so at consensus (z -> 0) omega^T R^{-1} (xbar - c 1) = 0:
    c = sum(omega_i xbar_i / rho_i) / sum(omega_i / rho_i)."""
    num = sum(w * x / r for w, x, r in zip(omega, xbar, rho, strict=True))
    return num / sum(w / r for w, r in zip(omega, rho, strict=True))


class Psillakis(Law):
    params = (
        Param("rho", positive=True, gain=True, doc="PI transformation gain, eq. (9)"),
        Param("nu", positive=True, gain=True, doc="error feedback gain, eqs. (21)/(31)"),
        Param("gamma", positive=True, gain=True, doc="adaptation gain, eqs. (19)/(29)"),
        Param("lambda", positive=True, gain=True, default=None,
              doc="filter gain of s_i, eq. (25) (second order only)"),
        Param("xbar", default=None, doc="fixed point xbar_i of z_i (default: x_i(0))"),
        Param("theta_hat0", "floats", default=None, doc="theta_hat_i(0) (default: zeros)"),
        Param("zeta0", default=0.0, doc="zeta_i(0)"),
        Param("nussbaum", "str", default="k2cos", choices=tuple(NUSSBAUM),
              doc="N(k): k2cos (k^2 cos k), k2sin (k^2 sin k), expcos (e^{k^2} cos(pi k/2))"),
        Param("phi", "exprs", default=None, from_plant=True,
              doc="known regressor phi_i (default: the plant's)"),
    )

    def __init__(self, interface: Interface, **values: Any) -> None:
        super().__init__(interface, **values)
        self.order = interface.order
        self.phi_text = tuple(values["phi"] or ())
        self.phi = values.get("phi:compiled")
        self.n_params = len(self.phi_text)
        lam = values["lambda"]
        self.gains = Gains(values["rho"], values["nu"], values["gamma"],
                           0.0 if lam is None else lam)
        own0 = interface.output0
        self.xbar = values["xbar"] if values["xbar"] is not None else (
            own0[0] if own0 else 0.0)
        self.theta_hat0 = tuple(values["theta_hat0"] if values["theta_hat0"] is not None
                                else [0.0] * self.n_params)
        self.zeta0 = values["zeta0"]
        nussbaum = NUSSBAUM[values["nussbaum"]]
        self._n_of = nussbaum
        n = self.n_params
        self.states = (Series("w", "w", "w_i (10)"),
                       Series("theta_hat", "theta_hat", "estimates θ̂_i", size=n),
                       Series("zeta", "zeta", "Nussbaum ζ_i"))
        second = self.order == 2
        self.signals = (
            Series("z", "z", "PI errors z_i (9)"),
            *((Series("s", "s", "filtered s_i (25)"),) if second else ()),
            Series("zeta", "zeta", "Nussbaum ζ_i"),
            Series("n_zeta", "N_zeta", "N(ζ_i)"),
            Series("u", "u", "inputs u_i"),
            Series("theta_hat", "theta_hat", "estimates θ̂_i", size=n))

    def problems(self) -> list[tuple[str, str]]:
        out = []
        i = self.interface
        if i.outputs != ("x", "v")[:i.order] or i.inputs != 1:
            out.append(("law", f"psillakis acts on scalar agents of output (x) or (x, v) "
                               f"and one input; the plant has outputs {list(i.outputs)} "
                               f"and {i.inputs} inputs"))
        if self.phi is None:
            out.append(("phi", "missing (the plant declares no regressor)"))
        if self.order == 2 and self.values["lambda"] is None:
            out.append(("lambda", "missing (and no [defaults] value)"))
        if len(self.theta_hat0) != self.n_params:
            out.append(("theta_hat0", f"has {len(self.theta_hat0)} entries, phi has "
                                      f"{self.n_params}"))
        return out

    def initial_state(self) -> list[float]:
        return [0.0, *self.theta_hat0, self.zeta0]             # w(0) = 0

    def derivative(self, t: Any, state: Sequence, own: Sequence, nbrs: Sequence[Sequence],
                   weights: Sequence[float], ops: Any) -> tuple[list, list, list]:
        w, theta_hat, zeta = state[0], state[1:-1], state[-1]
        phi = ops.regressor(self.phi, own)
        xi = weighted_disagreement(own[0], weights, [n[0] for n in nbrs])
        n_of = self._n_of

        def nussbaum(k: Any) -> Any:
            return n_of(k, ops)
        if self.order == 1:
            d, (z, _, n_zeta, u) = first_order_law(w, theta_hat, zeta, own[0], xi, phi,
                                                   self.xbar, self.gains, nussbaum)
            return d, [u], [z, zeta, n_zeta, u, *theta_hat]
        xi_v = weighted_disagreement(own[1], weights, [n[1] for n in nbrs])
        d, (z, s, n_zeta, u) = second_order_law(w, theta_hat, zeta, own[0], own[1], xi, xi_v,
                                                phi, self.xbar, self.gains, nussbaum)
        return d, [u], [z, s, zeta, n_zeta, u, *theta_hat]

    @classmethod
    def predicted(cls, laws: Sequence[Law], omega: Sequence[float],
                  outputs0: Sequence[Sequence[float]], t: float) -> list[float] | None:
        """Lemma 1, Theorems 1-2: x_i -> consensus_point, v_i -> 0."""
        point = consensus_point(omega, [law.xbar for law in laws],
                                [law.gains.rho for law in laws])
        return [point] if laws[0].interface.order == 1 else [point, 0.0]

    @staticmethod
    def formula(laws: Sequence[Law]) -> str:
        """Which point consensus is predicted at: "omega^T xbar" or "rho-weighted"."""
        return ("omega^T xbar" if len({law.gains.rho for law in laws}) == 1
                else "rho-weighted")
