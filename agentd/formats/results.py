"""The one JSON document that `launch`, `simulate` and `check` write with `--json`
(README, "JSON results"). Floats are written at full precision (repr round-trips)."""

from __future__ import annotations

from collections.abc import Sequence

from agentd.core.graph import omega
from agentd.core.spec import Topology

SCHEMA = "agentd-result/1"
STATUSES = ("ok", "reached", "not-reached", "completed", "failed", "interrupted", "suspect",
            "bad-input")


def final(names: Sequence[str], output: Sequence[float], state: list[float] | None) -> dict:
    """One agent's final output by component name (the paper's plants: x, and v, 0 for
    first-order agents) and, where this host computed it, the whole augmented state
    [plant state, law state] (the paper's law: [x, (v), w, theta_hat.., zeta])."""
    named = dict(zip(names, output, strict=True))
    if "x" in named:
        named.setdefault("v", 0.0)
    return {**named, "state": state}


def document(command: str, topo: Topology, status: str, *, reasons: list[str] | None = None,
             summary: dict | None = None, final_state: dict[str, dict] | None = None,
             agents: dict[str, dict] | None = None, **extra: object) -> dict:
    if status not in STATUSES:
        raise ValueError(status)
    s = topo.settings
    return {
        "schema": SCHEMA, "command": command, "status": status, "reasons": reasons or [],
        "run": {"name": topo.name, "topology": topo.path, "order": s.order, "dt": s.dt,
                "t_end": s.t_end, "steps": s.n_steps, "coupling": s.coupling,
                "execution": s.execution,
                **({"period": s.period} if s.execution == "realtime" else {}),
                **({"exchange": "window", "window": topo.deployment.window}
                   if topo.deployment.exchange == "window" else {}),
                "agents": list(topo.graph.ids), "outputs": list(topo.outputs),
                "laws": plugins_used(topo, "law"), "plants": plugins_used(topo, "plant")},
        "omega": [float(w) for w in omega(topo.graph)],
        "predicted": topo.predicted_consensus(),
        "summary": summary,
        "final_state": final_state or {},
        "agents": agents or {},
        "effective_topology": topo.effective,
        **extra,
    }


def plugins_used(topo: Topology, kind: str) -> list[dict]:
    """Each law (or plant) the run uses: its name, distribution and version."""
    names = {a.law_name if kind == "law" else a.plant_name for a in topo.agents}
    return [{"name": n.name, "distribution": n.distribution, "version": n.version}
            for n in sorted(names, key=lambda n: n.name)]


def bad_input(command: str, topology: str | None, problems: list[str]) -> dict:
    """The document of a command refused before it started (exit 2): the problems as
    reasons; no run facts, since the topology may be what was refused."""
    return {"schema": SCHEMA, "command": command, "status": "bad-input", "reasons": problems,
            "run": {"topology": topology}, "omega": None, "predicted": None,
            "summary": None, "final_state": {}, "agents": {}}
