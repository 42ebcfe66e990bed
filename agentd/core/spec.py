"""A run's specification as plain data: agents (plant, controller, initial state), the graph
and the run settings. Built by agentd.formats.topology from a file, or by code; every runner
takes it as it is. No file format, no I/O."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from agentd.core.graph import Graph
from agentd.core.impairments import NetworkModel
from agentd.core.model import Law, Plant, Series, series_of

COUPLINGS = ("exact", "hold")
EXECUTIONS = ("lockstep", "realtime")
EXCHANGE_MODES = ("lockstep", "window")   # how an exact run exchanges stage values
RESTART_POLICIES = ("never", "on-failure")


@dataclass(frozen=True)
class ModelName:
    """A plug-in as the topology names it, and where it comes from (registry)."""

    name: str
    distribution: str = ""
    version: str = ""


@dataclass(frozen=True)
class AgentSpec:
    id: str
    state0: tuple[float, ...]   # the plant's initial state
    plant: Plant                # with its hidden parameters: the simulated plant only
    law: Law                    # built from the plant's Interface, never its parameters
    plant_name: ModelName = ModelName("nonlinear")
    law_name: ModelName = ModelName("psillakis")
    extra: tuple[Series, ...] = ()  # recorded beside the plant's and law's: a realtime
    # run's deadlines (agentd.core.sampled.realtime_series)

    @property
    def output0(self) -> tuple[float, ...]:
        return tuple(self.plant.output(self.state0))

    def output_of(self, state: Sequence[float]) -> tuple[float, ...]:
        """The plant's output from an augmented state [plant state, law state]."""
        return tuple(self.plant.output(list(state[:self.plant.state_size])))

    @property
    def series(self) -> tuple[Series, ...]:
        """Every recorded per-step series, in sample order."""
        return (*series_of(self.plant, self.law), *self.extra)


@dataclass(frozen=True)
class RunSettings:
    """The problem: what every runner computes the same floats from."""

    order: int                      # the default order of the agents' plants
    dt: float
    t_end: float
    tolerance: float
    coupling: str = "exact"
    execution: str = "lockstep"     # or "realtime": sampled agents (agentd.core.sampled)
    period_steps: int = 1           # realtime: the sampling period, in RK4 steps

    @property
    def n_steps(self) -> int:
        return round(self.t_end / self.dt)

    @property
    def period(self) -> float:
        """The sampling period h of a realtime run [s]."""
        return self.period_steps * self.dt


@dataclass(frozen=True)
class Deployment:
    """How a run is carried out, not what it computes: telemetry batches, checkpoints and
    the launcher's restart policy (the file's [run] table holds both)."""

    telemetry_batch: int = 100      # samples per telemetry batch
    checkpoint_every: int = 500     # steps between an agent's checkpoints (restart, resume)
    restart: str = "never"          # what the launcher does when a process fails
    max_restarts: int = 3           # per process, with restart = "on-failure"
    exchange: str = "lockstep"      # exact runs: "lockstep" (a message per stage) or
                                    # "window" (agentd.core.window: one per iteration)
    window: int = 50                # exchange = "window": steps per window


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
    effective: str = ""                # the file's data after overrides, as TOML
    deployment: Deployment = Deployment()
    network: NetworkModel | None = None   # realtime: the links' delay, jitter and loss

    def host(self, name: str) -> HostSpec | None:
        return next((h for h in self.hosts if h.name == name), None)

    def host_of(self, agent_id: str) -> HostSpec | None:
        return next((h for h in self.hosts if agent_id in h.agents), None)

    def agent(self, agent_id: str) -> AgentSpec:
        for a in self.agents:
            if a.id == agent_id:
                return a
        raise KeyError(agent_id)

    @property
    def outputs(self) -> tuple[str, ...]:
        """The output's component names (every agent's plant has the same)."""
        return tuple(self.agents[0].plant.outputs)

    def common_law(self) -> type[Law] | None:
        kinds = {type(a.law) for a in self.agents}
        return kinds.pop() if len(kinds) == 1 else None

    def predicted_outputs(self, t: float | None = None) -> list[float] | None:
        """The point every agent's output is predicted to reach at t (default t_end), by
        the agents' common law (Law.predicted); None without a common law or a theory."""
        from agentd.core.graph import omega
        law = self.common_law()
        if law is None:
            return None
        t = self.settings.t_end if t is None else t
        return law.predicted([a.law for a in self.agents], [float(w) for w in omega(self.graph)],
                             [a.output0 for a in self.agents], t)

    def predicted_consensus(self) -> float | None:
        """The predicted point of the first output component (x): the paper's."""
        point = self.predicted_outputs()
        return None if point is None else point[0]
