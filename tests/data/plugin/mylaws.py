"""An out-of-tree law and plant, as a user writes them (README, "Writing your own")."""

from agentd.core.model import Law, Param, Plant, Series
from agentd.core.vector import weighted_disagreement


class CubicPlant(Plant):
    """x' = -x^3 + b u: b hidden from the law."""

    params = (Param("b", nonzero=True, doc="input gain (hidden)"),)

    def __init__(self, **values):
        super().__init__(**values)
        self.b = values["b"]
        self.states = (Series("x", "x", "positions x_i"),)
        self.outputs, self.inputs = ("x",), 1

    def derivative(self, t, state, u, ops):
        x = state[0]
        return [-x * x * x + self.b * u[0]]


class SaturatedConsensus(Law):
    """u_i = -c tanh(sum_j a_ij (x_i - x_j)), with the control effort int u_i^2 dt as a
    state of its own."""

    params = (Param("c", positive=True, gain=True, default=1.0),)

    def __init__(self, interface, **values):
        super().__init__(interface, **values)
        self.c = values["c"]
        self.states = (Series("effort", "effort", "effort int u^2"),)
        self.signals = (Series("u", "u", "inputs u_i"), Series("effort", "effort", "effort"))

    def derivative(self, t, state, own, nbrs, weights, ops):
        e = weighted_disagreement(own[0], weights, [n[0] for n in nbrs])
        u = -self.c * ops.tanh(e)
        return [u * u], [u], [u, state[0]]


class RaisingLaw(SaturatedConsensus):
    def derivative(self, t, state, own, nbrs, weights, ops):
        raise RuntimeError("this law is broken")


class NanLaw(SaturatedConsensus):
    def derivative(self, t, state, own, nbrs, weights, ops):
        d, u, s = super().derivative(t, state, own, nbrs, weights, ops)
        return d, [u[0] * float("nan")], s


class WrongLengthLaw(SaturatedConsensus):
    def derivative(self, t, state, own, nbrs, weights, ops):
        d, u, s = super().derivative(t, state, own, nbrs, weights, ops)
        return d, [*u, 0.0], s


class MissingDerivative(Law):
    pass


class LateRaisingLaw(SaturatedConsensus):
    """Fine at the initial state, raises from t = 0.5 s on."""

    def derivative(self, t, state, own, nbrs, weights, ops):
        if t >= 0.5:
            raise KeyError("broken after a while")
        return super().derivative(t, state, own, nbrs, weights, ops)


class WrongOutputPlant(CubicPlant):
    def output(self, state):
        return [state[0], state[0]]
