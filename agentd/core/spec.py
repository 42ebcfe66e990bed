"""A run's specification as plain data: agents (plant, controller, initial state), the graph
and the run settings. Built by agentd.formats.topology from a file, or by code; every runner
takes it as it is. No file format, no I/O."""

from __future__ import annotations

from dataclasses import dataclass

from agentd.core.control import ControllerSpec
from agentd.core.graph import Graph, consensus_point
from agentd.core.plant import PlantParams

COUPLINGS = ("exact", "hold")
RESTART_POLICIES = ("never", "on-failure")


@dataclass(frozen=True)
class AgentSpec:
    id: str
    x0: float
    v0: float
    plant: PlantParams          # hidden parameters: only the simulated plant gets these
    controller: ControllerSpec  # what the controller may know
    phi_text: tuple[str, ...]


@dataclass(frozen=True)
class RunSettings:
    order: int
    dt: float
    t_end: float
    tolerance: float
    coupling: str = "exact"
    telemetry_batch: int = 100
    checkpoint_every: int = 500     # steps between an agent's checkpoints (restart, resume)
    restart: str = "never"          # what the launcher does when a process fails
    max_restarts: int = 3           # per process, with restart = "on-failure"

    @property
    def n_steps(self) -> int:
        return round(self.t_end / self.dt)


@dataclass(frozen=True)
class HostSpec:
    """One host of a secure multi-host run (the topology's [hosts] table): the agents it
    runs, whether it records (runs the observer), and the endpoint its hub listens on."""

    name: str
    agents: tuple[str, ...]
    records: bool = False
    listen: str | None = None


@dataclass(frozen=True)
class Topology:
    """The whole run: where it came from (`path`, for messages), its name, settings, agents,
    graph, and (optionally) which host runs which agents."""

    path: str
    name: str
    settings: RunSettings
    agents: tuple[AgentSpec, ...]
    graph: Graph
    hosts: tuple[HostSpec, ...] = ()   # empty: no [hosts] table (one host runs everything)

    def host(self, name: str) -> HostSpec | None:
        return next((h for h in self.hosts if h.name == name), None)

    def host_of(self, agent_id: str) -> HostSpec | None:
        return next((h for h in self.hosts if agent_id in h.agents), None)

    def agent(self, agent_id: str) -> AgentSpec:
        for a in self.agents:
            if a.id == agent_id:
                return a
        raise KeyError(agent_id)

    def predicted_consensus(self) -> float:
        return consensus_point(self.graph, [a.controller.xbar for a in self.agents],
                               [a.controller.gains.rho for a in self.agents])
