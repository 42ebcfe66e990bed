"""How accurate is the fixed-step RK4 trajectory? Richardson's estimate from one more solve
at dt/2: RK4 is of order p = 4, so the global error of the dt solution is, to leading order,
e(dt) ~= (y_dt - y_dt/2) * 2^p / (2^p - 1), compared at the common times t_n = n dt."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from agentd.core.reference import Trajectory, simulate
from agentd.core.spec import Topology

ORDER = 4
GAIN = 2 ** ORDER / (2 ** ORDER - 1)


@dataclass(frozen=True)
class ErrorEstimate:
    dt: float
    x: float                 # max over agents, components and t_n of the estimated
    x_where: tuple[str, float]  # |error of x_i(t_n)| (the plant's state series x)
    v: float                 # the same for v_i (0 without a velocity)
    v_where: tuple[str, float]

    def dt_for(self, accuracy: float, t_end: float) -> float:
        """The largest dt on the t_end grid whose estimated error meets `accuracy`."""
        worst = max(self.x, self.v)
        if worst <= accuracy:
            return self.dt
        n = math.ceil(t_end / (self.dt * (accuracy / worst) ** (1 / ORDER)))
        return t_end / n


def halved(topo: Topology) -> Topology:
    s = topo.settings
    return replace(topo, settings=replace(s, dt=s.dt / 2))


def estimate(topo: Topology, coarse: Trajectory | None = None) -> ErrorEstimate:
    """Solve again at dt/2 (centralised) and compare with the dt solution."""
    coarse = coarse or simulate(topo)
    fine = simulate(halved(topo))
    found = {}
    for signal in ("x", "v"):
        worst, where = 0.0, ("", 0.0)
        for a in topo.agents:
            keys = [k for s in a.plant.states if s.name == signal for k in s.keys()]
            for key in keys:
                c = coarse.samples[a.id].columns[key]
                f = fine.samples[a.id].columns[key]
                for n, value in enumerate(c):
                    err = abs(value - f[2 * n]) * GAIN
                    if err > worst:
                        worst, where = err, (a.id, n * topo.settings.dt)
        found[signal] = (worst, where)
    return ErrorEstimate(topo.settings.dt, found["x"][0], found["x"][1], found["v"][0],
                         found["v"][1])
