"""A run computed in one process: every agent's samples and final state (what `simulate`
returns, whichever runner computed it)."""

from __future__ import annotations

from dataclasses import dataclass

from agentd.core.samples import SampleLog
from agentd.core.spec import Topology


@dataclass
class Trajectory:
    topology: Topology
    samples: dict[str, SampleLog]     # per agent, n_steps + 1 samples
    final_state: dict[str, list[float]]
    links: dict | None = None         # realtime: receiver -> sender -> LinkStats


def collect(topo: Topology, nodes: dict) -> Trajectory:
    """The trajectory of nodes driven to their end (a lockstep AgentNode or a SampledNode
    each): their telemetry batches joined per agent, and their final states."""
    logs = {}
    for i, node in nodes.items():
        spec = topo.agent(i)
        logs[i] = SampleLog(spec.plant.state_size, spec.series)
        for batch in node.take_batches():
            logs[i].extend(batch)
    return Trajectory(topo, logs, {i: node.state for i, node in nodes.items()})
