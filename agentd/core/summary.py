"""End-of-run summary: final outputs, spread, predicted consensus point, error. Pure."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

from agentd.core.graph import omega
from agentd.core.spec import Topology


def _is_velocity(name: str) -> bool:
    return name == "v" or name.startswith("v_")


def summarize(topo: Topology, finals: Mapping[str, Sequence[float]]) -> dict:
    """finals: agent id -> its plant's output at t_end (topo.outputs). Where the agents'
    common law predicts a point (Law.predicted), consensus is reached when every output
    component is within the tolerance of it (the paper: every x_i at the predicted point,
    every |v_i| within the tolerance of 0); where it does not, when the agents agree (the
    spread of every component within the tolerance)."""
    s = topo.settings
    names = topo.outputs
    predicted = topo.predicted_outputs()
    ys = [tuple(finals[a.id]) for a in topo.agents]
    spreads = [max(y[c] for y in ys) - min(y[c] for y in ys) for c in range(len(names))]
    positions = [c for c, n in enumerate(names) if not _is_velocity(n)] or [0]
    velocities = [c for c, n in enumerate(names) if _is_velocity(n)]
    if predicted is not None:
        dev = [max(abs(y[c] - predicted[c]) for y in ys) for c in range(len(names))]
    else:
        dev = spreads
    error = max(dev[c] for c in positions)
    speed = max((dev[c] for c in velocities), default=0.0)
    rows = []
    for a, y in zip(topo.agents, ys, strict=True):
        row = {"id": a.id, **dict(zip(names, y, strict=True))}
        row.setdefault("x", y[0])
        row.setdefault("v", 0.0)
        rows.append(row)
    return {
        "name": topo.name, "order": s.order, "t_end": s.t_end, "steps": s.n_steps,
        "outputs": list(names),
        "agents": rows,
        "omega": [float(w) for w in omega(topo.graph)],
        "spread": spreads[positions[0]],
        "predicted": None if predicted is None else predicted[0],
        "predicted_outputs": None if predicted is None else list(predicted),
        "predicted_formula": predicted_formula(topo),
        "error": error,
        "max_speed": speed,
        "tolerance": s.tolerance,
        "reached": error <= s.tolerance and speed <= s.tolerance,
    }


# The summary's label of the predicted point, padded to the table's "=" column.
_FORMULA_LABEL = {"omega^T xbar": "omega^T xbar    ",
                  "rho-weighted": "(rho-weighted)  ",
                  "law": "by the law      "}


def predicted_formula(topo: Topology) -> str | None:
    """Which point consensus is predicted at: for the paper's law omega^T xbar with a
    common rho, else the rho-weighted sum(omega_i xbar_i / rho_i) / sum(omega_i / rho_i);
    "law" for another law's own prediction; None without one."""
    law = topo.common_law()
    if law is None or topo.predicted_outputs() is None:
        return None
    formula = getattr(law, "formula", None)
    return formula([a.law for a in topo.agents]) if formula else "law"


def format_table(summary: dict, extra: Mapping[str, Mapping[str, object]] | None = None) -> str:
    """A plain-text table; `extra` adds per-agent columns (e.g. dropped messages)."""
    extra = extra or {}
    columns = sorted({k for row in extra.values() for k in row})
    names = summary.get("outputs") or (["x", "v"] if summary["order"] == 2 else ["x"])
    head = f"{'agent':>6}" + "".join(f" {n + '(t_end)':>20}" for n in names)
    head += "".join(f" {c:>10}" for c in columns)
    lines = [f"{summary['name']}: order {summary['order']}, t_end = {summary['t_end']:g} s, "
             f"{summary['steps']} RK4 steps", head]
    for row in summary["agents"]:
        line = f"{row['id']:>6}" + "".join(
            f" {row[n]:>20.3e}" if _is_velocity(n) else f" {row[n]:>20.15f}" for n in names)
        line += "".join(f" {extra.get(row['id'], {}).get(c, ''):>10}" for c in columns)
        lines.append(line)
    w = ", ".join(f"{x:.6f}" for x in summary["omega"])
    lines += [f"omega                      = [{w}]",
              f"spread max|x_i - x_j|      = {summary['spread']:.3e}"]
    velocity = any(_is_velocity(n) for n in names)
    if summary["predicted"] is not None:
        point = summary["predicted_outputs"]
        shown = (f"{summary['predicted']:.15f}" if (len(point) <= 2 and velocity) or len(point) == 1
                 else "[" + ", ".join(f"{p:.9g}" for p in point) + "]")
        label = _FORMULA_LABEL[summary.get("predicted_formula") or "omega^T xbar"]
        lines += [f"predicted {label} = {shown}",
                  f"error max|x_i - predicted| = {summary['error']:.3e}"
                  + (f"   {_speed_label(summary)} = {summary['max_speed']:.3e}" if velocity
                     else "")]
    else:
        lines.append("predicted: none (the law gives no point; reached = agreement)")
    lines.append(f"consensus {'REACHED' if summary['reached'] else 'NOT reached'} "
                 f"(tolerance {summary['tolerance']:g})")
    return "\n".join(lines)


def _speed_label(summary: dict) -> str:
    """The paper's max|v_i| where every velocity is predicted to vanish."""
    names, point = summary["outputs"], summary["predicted_outputs"]
    zero = all(p == 0.0 for n, p in zip(names, point, strict=True) if _is_velocity(n))
    return "max|v_i|" if zero else "max|v_i - predicted|"


def format_links(links: dict[str, dict], period: float) -> str:
    """A realtime run's links: samples lost and late, and the age of the samples used."""
    rows = [f"{'link':>10} {'lost':>8} {'late':>6} {'age p50':>8} {'age p99':>8} "
            f"{'age max':>8}  (ticks of {period:g} s)"]
    for name, r in links.items():
        rows.append(f"{name:>10} {r['lost']:>8} {r['late']:>6} {r['age_p50']!s:>8} "
                    f"{r['age_p99']!s:>8} {r['age_max']!s:>8}")
    return "\n".join(rows)


def format_window(agents: dict[str, dict]) -> str:
    """A window-exchange run's cost over its agents (each agent's "window" result): the
    iterations per window, the messages an agent sent per step, how often it integrated
    each step (the lockstep: 4 messages, once, under exact coupling)."""
    windows = [r["window"] for r in agents.values()]
    steps = sum(r["steps"] for r in agents.values()) or 1
    mean = sum(w["iterations_mean"] * w["windows"] for w in windows) / max(
        1, sum(w["windows"] for w in windows))
    return (f"window exchange, W = {windows[0]['size']} steps: {mean:.1f} iterations per "
            f"window (max {max(w['iterations_max'] for w in windows)}), "
            f"{sum(w['messages'] for w in windows) / steps:.2f} messages per agent-step, "
            f"each step integrated {sum(w['computed_steps'] for w in windows) / steps:.1f} "
            "times")


def format_deadlines(agents: dict[str, dict]) -> str:
    """A realtime run's agents: how late they woke, how long a tick took, ticks missed."""
    rows = [f"{'agent':>6} {'late p50 ms':>12} {'late p99 ms':>12} {'late max ms':>12} "
            f"{'tick p99 ms':>12} {'missed':>7}"]

    def ms(value: float | None) -> str:
        return "-" if value is None else f"{1e3 * value:.3f}"
    for i, r in agents.items():
        rows.append(f"{i:>6} {ms(r['lateness_p50_s']):>12} {ms(r['lateness_p99_s']):>12} "
                    f"{ms(r['lateness_max_s']):>12} {ms(r['compute_p99_s']):>12} "
                    f"{r['skipped']:>7}")
    return "\n".join(rows)
