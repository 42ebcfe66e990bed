"""Centralised reference solver: the whole closed loop in one process, no Zenoh.

N agent nodes (agentd.core.node) exchange their stage values in memory, so a distributed
exact-lockstep run, which drives the same nodes over Zenoh, must reproduce it bit for bit.
"""

from __future__ import annotations

from agentd.core.memory_network import Faults, MemoryNetwork
from agentd.core.node import build_node
from agentd.core.spec import Topology
from agentd.core.trajectory import Trajectory, collect
from agentd.core.twin import simulate_sampled


def simulate(topo: Topology, faults: Faults | None = None) -> Trajectory:
    """The run of a topology in one process: the lockstep's nodes over the in-memory
    network, or, for execution = "realtime", the sampled nodes' twin (agentd.core.twin)."""
    if topo.settings.execution == "realtime":
        traj, links = simulate_sampled(topo)
        traj.links = links
        return traj
    nodes = {a.id: build_node(topo, a.id) for a in topo.agents}
    MemoryNetwork(nodes, faults).run()
    return collect(topo, nodes)
