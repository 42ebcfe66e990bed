"""Centralised reference solver: the whole closed loop in one process, no Zenoh.

It drives the same AgentIntegrator objects as the distributed agents, stage by stage, so a
distributed exact-lockstep run must reproduce it bit for bit.
"""

from __future__ import annotations

from dataclasses import dataclass

from agentd.closed_loop import EXCHANGES, build_integrator
from agentd.samples import SampleLog
from agentd.topology import Topology


@dataclass
class Trajectory:
    topology: Topology
    samples: dict[str, SampleLog]     # per agent, n_steps + 1 samples
    final_state: dict[str, list[float]]


def simulate(topo: Topology) -> Trajectory:
    s = topo.settings
    graph = topo.graph
    neighbours = {a.id: graph.in_neighbours(a.id) for a in topo.agents}
    integ = {a.id: build_integrator(a, [w for _, w in neighbours[a.id]], s.dt)
             for a in topo.agents}
    logs = {a.id: SampleLog(s.order, a.controller.n_params) for a in topo.agents}
    ids = [a.id for a in topo.agents]
    exchange = EXCHANGES[s.coupling]
    held: dict[str, tuple[list[float], list[float]]] = {}
    for n in range(s.n_steps + 1):
        last = n == s.n_steps
        for stage in range(1 if last else 4):
            if exchange[stage]:
                out = {i: integ[i].stage_output() for i in ids}
                held = {i: ([out[j][0] for j, _ in neighbours[i]],
                            [out[j][1] for j, _ in neighbours[i]]) for i in ids}
            for i in ids:
                nx, nv = held[i]
                y_n = integ[i].y
                sig = integ[i].advance(nx, nv, integrate=not last)
                if stage == 0:
                    logs[i].append(n * s.dt, y_n, sig)
    return Trajectory(topo, logs, {i: list(integ[i].y) for i in ids})
