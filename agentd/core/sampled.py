"""One agent as a digital controller (execution = "realtime"), sans I/O: the node both the
simulated twin (agentd.core.twin) and a real-time agent process drive.

At tick k (t_k = k h, the period h a whole number p of RK4 steps dt) the node samples its
own output y_i(t_k) and hands it out stamped k; it takes, for each in-neighbour, the newest
sample usable at tick k (agentd.core.impairments decides when a sample becomes usable, or
that it is lost; until the first one is, the neighbour's initial output stands in);
evaluates its law once on these samples, u_k; then integrates over the period, with RK4 at
dt (p steps), the plant under the held input u_k (zero-order hold) and the law's own state
with the same held samples. It never waits for a neighbour.

Recorded per RK4 step, like the lockstep: t, the plant's state, and the law's signals as
the controller computed them at its last tick (held over the period, as u is).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

from agentd.core import rk4
from agentd.core.closed_loop import LAW_ERRORS, LawFailed, NonFiniteState, _all_finite
from agentd.core.impairments import Link, NetworkModel
from agentd.core.model import MATH, Series
from agentd.core.samples import SampleLog, TelemetryBatch
from agentd.core.spec import AgentSpec, RunSettings


@dataclass
class LinkStats:
    """What one in-neighbour's samples did at this receiver."""

    received: int = 0          # samples handed to the node
    lost: int = 0              # ... that the link's loss took
    late: int = 0              # ... that arrived after the tick they were usable at
    late_ticks: int = 0        # ... by how many ticks in all
    ages: dict[int, int] = field(default_factory=dict)   # k - stamp of the sample used:
    # how many ticks (-1: none usable yet, the initial output stood in)


def realtime_series(in_degree: int) -> tuple[Series, ...]:
    """What a sampled agent records beside its plant and law, per RK4 step: how late its
    controller woke for the tick [s] (0 in the twin), whether the tick was missed (1: u held),
    and the age in ticks of each in-neighbour's sample in use (-1: its initial output)."""
    return (Series("late", "late", "wake lateness [s]"),
            Series("missed", "missed", "tick missed"),
            Series("age", "age", "sample age [ticks]", size=max(in_degree, 1)))


class SampledNode:
    def __init__(self, spec: AgentSpec, in_neighbours: Sequence[tuple[str, float]],
                 settings: RunSettings, network: NetworkModel,
                 initial_outputs: dict[str, Sequence[float]], *,
                 telemetry_batch: int = 100) -> None:
        if settings.n_steps % settings.period_steps:
            raise ValueError("t_end is not a whole number of periods")
        self.id, self.spec, self.settings = spec.id, spec, settings
        self.neighbours = tuple(j for j, _ in in_neighbours)
        self.weights = tuple(w for _, w in in_neighbours)
        self.plant, self.law = spec.plant, spec.law
        self.split = spec.plant.state_size
        self.output_size = len(spec.plant.outputs)
        self.y = [*spec.state0, *spec.law.initial_state()]
        self.p, self.dt = settings.period_steps, settings.dt
        self.period = self.p * self.dt
        self.final_tick = settings.n_steps // self.p
        self.tick = 0
        self.links = {j: Link(network.link(j, spec.id), network.seed, j, spec.id, self.period)
                      for j in self.neighbours}
        self.stats = {j: LinkStats() for j in self.neighbours}
        # per in-neighbour: (stamp, output) of the sample in use (-1: its initial output)
        self._held = {j: (-1, tuple(initial_outputs[j])) for j in self.neighbours}
        self._pending: dict[str, dict[int, tuple[int, tuple[float, ...]]]] = {
            j: {} for j in self.neighbours}           # stamp -> (usable tick, output)
        self.log = SampleLog(self.split, spec.series)
        self._batch_first, self._batch_size = 0, telemetry_batch
        self._batches: list[TelemetryBatch] = []
        self.dropped = 0
        self.tick_late = 0.0                           # set by a real-time driver per tick
        self._deadline_columns = bool(spec.extra)      # realtime_series recorded
        self._ages = [-1.0] * max(len(self.neighbours), 1)
        self._missed = 0.0
        self.drop_reasons: dict[str, int] = {}
        self.skipped = 0                               # ticks held, not computed
        self._last: tuple | None = None                # own, nbrs, u, signals of the last

    # -- the tick ----------------------------------------------------------------------
    @property
    def finished(self) -> bool:
        return self.tick > self.final_tick

    def sample(self) -> tuple[int, tuple[float, ...]]:
        """(k, y_i(t_k)): the own sample of the current tick, to hand to the out-neighbours."""
        try:
            out = tuple(self.plant.output(self.y[:self.split]))
        except LAW_ERRORS:
            raise self._non_finite() from None
        return self.tick, out

    def receive(self, sender: str, stamp: int, output: Sequence[float],
                arrived_at: int | None = None) -> None:
        """A sample of an in-neighbour. `arrived_at`: the tick the runner took it in (a
        real-time agent); later than its usable tick, it is late, counted, and used from
        that tick on. The twin hands every sample in at its own tick (never late)."""
        if sender not in self._pending or stamp <= self._held[sender][0]:
            self.dropped += 1                          # unknown, or older than one used
            return
        if stamp >= self.final_tick:       # usable at the earliest after the last tick:
            return                         # never used, whether or not it arrives in time
        stats = self.stats[sender]
        stats.received += 1
        usable = self.links[sender].usable_at(stamp)
        if usable is None:
            stats.lost += 1
            return
        if arrived_at is not None and arrived_at > usable:
            stats.late += 1
            stats.late_ticks += arrived_at - usable
            usable = arrived_at
        pending = self._pending[sender]
        if len(pending) < 4096:                        # bounded whatever a peer sends
            pending[stamp] = (usable, tuple(output))

    def step(self, skip: bool = False) -> None:
        """Tick k: the newest usable samples, u_k, the period integrated; k + 1. At the
        final tick only the last sample is logged. `skip`: the controller missed this
        tick (a real-time agent that overran its period): u, the samples and the signals
        of its last tick are held one period more (the plant runs on regardless)."""
        k = self.tick
        t = k * self.period
        step0 = k * self.p
        law, plant, split = self.law, self.plant, self.split
        self._missed = 1.0 if skip and self._last is not None else 0.0
        if skip and self._last is not None:
            own, nbrs, u, signals = self._last
            self.skipped += 1
        else:
            nbrs = []
            for j in self.neighbours:
                pending, (stamp, value) = self._pending[j], self._held[j]
                for s in sorted(s for s, (at, _) in pending.items() if at <= k):
                    if s > stamp:
                        stamp, value = s, pending[s][1]
                    del pending[s]
                self._held[j] = (stamp, value)
                age = k - stamp if stamp >= 0 else -1
                ages = self.stats[j].ages
                ages[age] = ages.get(age, 0) + 1
                self._ages[len(nbrs)] = float(age)
                nbrs.append(value)
            own = self.sample()[1]
            try:
                _, u, signals = law.derivative(t, self.y[split:], own, nbrs, self.weights,
                                               MATH)
            except LAW_ERRORS:
                raise self._non_finite() from None
            except Exception as exc:
                raise LawFailed(step0, t, exc) from None
            self._last = (own, nbrs, u, signals)
        if k == self.final_tick:
            self.tick += 1
            self._log(t, self.y, signals, final=True)
            return
        self._log(t, self.y, signals)

        def f(ts: float, y: Sequence[float]) -> list[float]:
            d_law = law.derivative(ts, y[split:], own, nbrs, self.weights, MATH)[0]
            return [*plant.derivative(ts, y[:split], u, MATH), *d_law]

        y = self.y
        for n in range(self.p):
            step = step0 + n
            try:
                y = rk4.step(f, step * self.dt, y, self.dt)
            except LAW_ERRORS:
                raise NonFiniteState(step + 1, (step + 1) * self.dt) from None
            except Exception as exc:
                raise LawFailed(step, step * self.dt, exc) from None
            if not _all_finite(y):
                raise NonFiniteState(step + 1, (step + 1) * self.dt)
            if n + 1 < self.p:
                self._log((step + 1) * self.dt, y, signals)
        self.y = y
        self.tick += 1

    def _non_finite(self) -> NonFiniteState:
        exc = NonFiniteState(self.tick * self.p, self.tick * self.period)
        exc.agent = self.id
        return exc

    def _log(self, t: float, y: Sequence[float], signals: Sequence[float],
             final: bool = False) -> None:
        """One sample; a telemetry batch every telemetry_batch samples, and the last."""
        if self._deadline_columns:
            signals = [*signals, self.tick_late, self._missed, *self._ages]
        self.log.append(t, y, signals)
        if final or len(self.log) == self._batch_size:
            batch = self.log.cut(self.id, self._batch_first, final, self.dropped)
            self._batch_first += batch.count
            self._batches.append(batch)

    def failed_batch(self, reason: str) -> TelemetryBatch:
        """The samples since the last batch, cut as the agent's last batch with the reason
        it failed, so the recording goes up to the failure and marks it."""
        return self.log.cut(self.id, self._batch_first, False, self.dropped, reason)

    def served(self, tag: int) -> None:
        """A sampled node keeps no window: a lost sample is lost (the next one replaces
        it)."""
        return None

    @property
    def steps(self) -> int:
        """RK4 steps integrated so far."""
        return min(self.tick, self.final_tick) * self.p

    def take_batches(self) -> list[TelemetryBatch]:
        out, self._batches = self._batches, []
        return out

    @property
    def state(self) -> list[float]:
        return list(self.y)


def build_sampled_node(topo, agent_id: str) -> SampledNode:
    """The sampled node of one agent of a realtime topology, as every runner builds it."""
    return SampledNode(topo.agent(agent_id), topo.graph.in_neighbours(agent_id),
                       topo.settings, topo.network,
                       {a.id: a.output0 for a in topo.agents},
                       telemetry_batch=topo.deployment.telemetry_batch)
