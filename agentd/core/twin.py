"""The simulated twin of a realtime run: every agent's sampled node (agentd.core.sampled) in
one process, in virtual time, with the same impairment draws as the distributed run. A
distributed realtime run in which no sample came late is bit-identical to it."""

from __future__ import annotations

from agentd.core.sampled import LinkStats, SampledNode, build_sampled_node
from agentd.core.spec import Topology
from agentd.core.trajectory import Trajectory, collect


def simulate_sampled(topo: Topology) -> tuple[Trajectory, dict[str, dict[str, LinkStats]]]:
    """The twin's trajectory and, per receiving agent, what each in-neighbour's samples did
    (lost, the age of the sample used at each tick)."""
    nodes: dict[str, SampledNode] = {a.id: build_sampled_node(topo, a.id)
                                     for a in topo.agents}
    listeners = {i: topo.graph.out_neighbours(i) for i in nodes}
    while not all(n.finished for n in nodes.values()):
        samples = {i: n.sample() for i, n in nodes.items()}
        for i, (stamp, output) in samples.items():
            for receiver in listeners[i]:
                nodes[receiver].receive(i, stamp, output)
        for n in nodes.values():
            n.step()
    return collect(topo, nodes), {i: n.stats for i, n in nodes.items()}


def link_report(links: dict[str, dict[str, LinkStats]]) -> dict[str, dict]:
    """Per link "j->i": samples received, lost, late (and by how many ticks in all), and the
    age in ticks of the samples used (p50, p99, max; ticks with none usable yet apart)."""
    out = {}
    for receiver, by_sender in links.items():
        for sender, s in by_sender.items():
            ages = sorted((a, n) for a, n in s.ages.items() if a >= 0)
            total = sum(n for _, n in ages)

            def quantile(q: float, ages=ages, total=total) -> int | None:
                seen = 0
                for age, n in ages:
                    seen += n
                    if seen >= q * total:
                        return age
                return None
            out[f"{sender}->{receiver}"] = {
                "received": s.received, "lost": s.lost, "late": s.late,
                "late_ticks": s.late_ticks, "initial_ticks": s.ages.get(-1, 0),
                "age_p50": quantile(0.5), "age_p99": quantile(0.99),
                "age_max": ages[-1][0] if ages else None}
    return out
