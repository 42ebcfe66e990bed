"""End-of-run summary: final states, spread, predicted consensus point, error. Pure."""

from __future__ import annotations

from collections.abc import Mapping

from agentd.core.graph import omega
from agentd.core.spec import Topology


def summarize(topo: Topology, finals: Mapping[str, tuple[float, float]]) -> dict:
    """finals: agent id -> (x, v) at t_end. Consensus is reached when every x_i is within
    the tolerance of the predicted point (and, for second-order agents, every |v_i| too)."""
    s = topo.settings
    predicted = topo.predicted_consensus()
    xs = [finals[a.id][0] for a in topo.agents]
    vs = [finals[a.id][1] for a in topo.agents]
    error = max(abs(x - predicted) for x in xs)
    speed = max(abs(v) for v in vs) if s.order == 2 else 0.0
    return {
        "name": topo.name, "order": s.order, "t_end": s.t_end, "steps": s.n_steps,
        "agents": [{"id": a.id, "x": finals[a.id][0], "v": finals[a.id][1]}
                   for a in topo.agents],
        "omega": [float(w) for w in omega(topo.graph)],
        "spread": max(xs) - min(xs),
        "predicted": predicted,
        "predicted_formula": predicted_formula(topo),
        "error": error,
        "max_speed": speed,
        "tolerance": s.tolerance,
        "reached": error <= s.tolerance and speed <= s.tolerance,
    }


# The summary's label of the predicted point, padded to the table's "=" column.
_FORMULA_LABEL = {"omega^T xbar": "omega^T xbar    ",
                  "rho-weighted": "(rho-weighted)  "}


def predicted_formula(topo: Topology) -> str:
    """Which point consensus is predicted at (graph.consensus_point): omega^T xbar with a
    common rho, else the rho-weighted sum(omega_i xbar_i / rho_i) / sum(omega_i / rho_i)."""
    rhos = {a.controller.gains.rho for a in topo.agents}
    return "omega^T xbar" if len(rhos) == 1 else "rho-weighted"


def format_table(summary: dict, extra: Mapping[str, Mapping[str, object]] | None = None) -> str:
    """A plain-text table; `extra` adds per-agent columns (e.g. dropped messages)."""
    extra = extra or {}
    columns = sorted({k for row in extra.values() for k in row})
    second = summary["order"] == 2
    head = f"{'agent':>6} {'x(t_end)':>20}" + (f" {'v(t_end)':>20}" if second else "")
    head += "".join(f" {c:>10}" for c in columns)
    lines = [f"{summary['name']}: order {summary['order']}, t_end = {summary['t_end']:g} s, "
             f"{summary['steps']} RK4 steps", head]
    for row in summary["agents"]:
        line = f"{row['id']:>6} {row['x']:>20.15f}" + (f" {row['v']:>20.3e}" if second else "")
        line += "".join(f" {extra.get(row['id'], {}).get(c, ''):>10}" for c in columns)
        lines.append(line)
    w = ", ".join(f"{x:.6f}" for x in summary["omega"])
    lines += [
        f"omega                      = [{w}]",
        f"spread max|x_i - x_j|      = {summary['spread']:.3e}",
        f"predicted {_FORMULA_LABEL[summary.get('predicted_formula', 'omega^T xbar')]} = "
        f"{summary['predicted']:.15f}",
        f"error max|x_i - predicted| = {summary['error']:.3e}"
        + (f"   max|v_i| = {summary['max_speed']:.3e}" if second else ""),
        f"consensus {'REACHED' if summary['reached'] else 'NOT reached'} "
        f"(tolerance {summary['tolerance']:g})",
    ]
    return "\n".join(lines)
