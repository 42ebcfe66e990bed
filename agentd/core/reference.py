"""Centralised reference solver: the whole closed loop in one process, no Zenoh.

N agent nodes (agentd.core.node) exchange their stage values in memory, so a distributed
exact-lockstep run, which drives the same nodes over Zenoh, must reproduce it bit for bit.
"""

from __future__ import annotations

from dataclasses import dataclass

from agentd.core.memory_network import Faults, MemoryNetwork
from agentd.core.node import build_node
from agentd.core.samples import SampleLog
from agentd.core.spec import Topology


@dataclass
class Trajectory:
    topology: Topology
    samples: dict[str, SampleLog]     # per agent, n_steps + 1 samples
    final_state: dict[str, list[float]]


def simulate(topo: Topology, faults: Faults | None = None) -> Trajectory:
    nodes = {a.id: build_node(topo, a.id) for a in topo.agents}
    MemoryNetwork(nodes, faults).run()
    logs = {}
    for i, node in nodes.items():
        spec = topo.agent(i)
        logs[i] = SampleLog(spec.plant.state_size, spec.series)
        for batch in node.take_batches():
            logs[i].extend(batch)
    return Trajectory(topo, logs, {i: node.state for i, node in nodes.items()})
