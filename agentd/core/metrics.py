"""What a sweep tabulates for each run: numbers a control engineer compares runs by. Pure:
from the recorded columns of every agent (a trajectory's samples or a recording's series).

- final_error: at t_end, max_i |y_i - y*| with the law's predicted point y*, or, for a law
  that predicts none or a moving one, the spread max_i,j |y_i - y_j| (both over the
  output's components);
- final_spread: at t_end, max_i,j |y_i - y_j|: whether the agents agree, wherever they do;
- settling_time: the first t after which that error stays within `band` (None: never);
- effort: sum_i of the integral of |u_i|^2 dt (rectangle rule on the recorded steps);
- max_u: max_i,t |u_i(t)|.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

METRICS = ("final_error", "final_spread", "settling_time", "effort", "max_u")


def error_over_time(outputs: Sequence[np.ndarray], point: Sequence[float] | None
                    ) -> np.ndarray:
    """Per sample: the distance to the predicted point (max over agents and components), or
    the spread among the agents without one. `outputs`: per agent, (steps, components)."""
    stacked = np.stack([np.asarray(o, dtype=float).reshape(len(o), -1) for o in outputs])
    if point is not None:
        return np.max(np.abs(stacked - np.asarray(point, dtype=float)), axis=(0, 2))
    return np.max(stacked.max(axis=0) - stacked.min(axis=0), axis=1)


def settling_time(t: np.ndarray, error: np.ndarray, band: float) -> float | None:
    """The first time after which `error` stays <= band; None if it ends outside."""
    outside = np.nonzero(~(error <= band))[0]
    if len(outside) == 0:
        return float(t[0])
    last = outside[-1]
    return None if last == len(t) - 1 else float(t[last + 1])


def run_metrics(t: np.ndarray, outputs: Sequence[np.ndarray], inputs: Sequence[np.ndarray],
                point: Sequence[float] | None, band: float, dt: float) -> dict[str, float | None]:
    """The METRICS of one run. `inputs`: per agent, its recorded u (steps, components), or
    none recorded (effort and max_u are then None)."""
    error = error_over_time(outputs, point)
    spread = error if point is None else error_over_time([o[-1:] for o in outputs], None)
    out: dict[str, float | None] = {"final_error": float(error[-1]),
                                    "final_spread": float(spread[-1]),
                                    "settling_time": settling_time(t, error, band)}
    if inputs:
        u2 = [np.sum(np.asarray(u, dtype=float).reshape(len(u), -1) ** 2, axis=1)
              for u in inputs]
        out["effort"] = float(sum(np.sum(v[:-1]) * dt for v in u2))
        out["max_u"] = float(max(np.max(np.abs(np.asarray(u, dtype=float))) for u in inputs))
    else:
        out["effort"] = out["max_u"] = None
    return out


def columns_of(columns: Mapping[str, Sequence[float]], names: Sequence[str]) -> np.ndarray:
    """(steps, len(names)) from one agent's columns: a series `x` or its parts x_0, x_1 ..."""
    return np.column_stack([np.asarray(columns[n], dtype=float) for n in names])


def trajectory_metrics(topo, samples: Mapping[str, Mapping[str, Sequence[float]]]
                       ) -> dict[str, float | None]:
    """The METRICS of a run from every agent's recorded columns (a Trajectory's
    `samples[i].columns`), band = the topology's tolerance."""
    from agentd.core.samples import column_keys
    names = list(topo.outputs)
    outputs, inputs = [], []
    for a in topo.agents:
        cols = samples[a.id]
        outputs.append(columns_of(cols, names))
        u = next((s for s in a.series if s.name == "u"), None)
        if u is not None:
            inputs.append(columns_of(cols, [k for k in column_keys([u]) if k != "t"]))
    first = topo.agents[0].id
    t = np.asarray(samples[first]["t"], dtype=float)
    point = topo.predicted_outputs()
    if point is not None and point != topo.predicted_outputs(0.0):
        point = None          # a moving point (second-order consensus drifts): agreement
    return run_metrics(t, outputs, inputs if len(inputs) == len(outputs) else [], point,
                       topo.settings.tolerance, topo.settings.dt)
