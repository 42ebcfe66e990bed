"""One agent's lockstep as a pure state machine (sans-I/O): the node every runner drives.

A runner (the centralised reference solver, the in-memory test network, the Zenoh agent
process) repeats: publish what `outgoing()` hands out, `deliver()` the in-neighbours' stage
values as they arrive, `advance()` once `missing()` is None, and take the telemetry batches
it produced. The node never blocks, never does I/O and never reads a clock: given the same
deliveries it computes the same floats in the same order, whichever runner drives it.

The node also keeps a bounded window of its own recent stage values (`served`), which a
neighbour that lost one may ask for, and its complete state round-trips bit for bit through
`snapshot()` / `restore()` (plain data: ints, floats, strings, lists, dicts).
"""

from __future__ import annotations

from collections.abc import Sequence
from operator import itemgetter
from typing import NamedTuple

from agentd.core.closed_loop import NonFiniteState, build_integrator
from agentd.core.samples import SampleLog, TelemetryBatch
from agentd.core.schedule import EXCHANGES, STAGES, final_tag, tag_of
from agentd.core.spec import AgentSpec, RunSettings, Topology

# Why a delivered stage value was dropped: a fixed set, never text chosen by a sender.
DROP_REASONS = ("stale tag", "tag too far ahead", "duplicate tag", "unknown sender",
                "conflicting value", "wrong output size")
SNAPSHOT_VERSION = 2


_new_tuple = tuple.__new__      # tuple.__new__(StageValue, (...)): the same tuple as
                                # StageValue(...), without its Python-level __new__


class StageValue(tuple):
    """(step, stage, *output): an agent's plant output at one RK4 stage of one step."""

    __slots__ = ()

    def __new__(cls, step: int, stage: int, *output: float) -> StageValue:
        return tuple.__new__(cls, (step, stage, *output))

    step = property(itemgetter(0), doc="the step")      # C getters, as a namedtuple's
    stage = property(itemgetter(1), doc="the RK4 stage, 0..3")

    @property
    def output(self) -> tuple[float, ...]:
        return self[2:]


class Conflict(NamedTuple):
    """Two different values for one tag from one sender: a second publisher on its key, or
    a sender that is not deterministic. Never resolved silently: the run must stop."""

    sender: str
    step: int
    stage: int


class AgentNode:
    def __init__(self, spec: AgentSpec, in_neighbours: Sequence[tuple[str, float]],
                 settings: RunSettings, *, telemetry_batch: int = 100,
                 max_lead_steps: int = 64, window_steps: int = 64,
                 snapshot_steps: int | None = None, traced: bool = True) -> None:
        self.id = spec.id
        self.settings = settings
        self.neighbours = tuple(j for j, _ in in_neighbours)
        self.integrator = build_integrator(spec, [w for _, w in in_neighbours], settings.dt,
                                           traced)
        self.log = SampleLog(spec.plant.state_size, spec.series)
        self._value_size = 2 + len(spec.plant.outputs)     # (step, stage, *output)
        self.final = final_tag(settings.n_steps)
        self.max_lead = max_lead_steps * STAGES
        self.window_size = window_steps * STAGES + 1
        # A snapshot keeps the served and used values of the newest snapshot_steps steps:
        # all a live neighbour can still ask for or replay (it is at most N steps away).
        self.snapshot_span = (window_steps if snapshot_steps is None
                              else snapshot_steps) * STAGES
        self._mask = EXCHANGES[settings.coupling]
        self.tag = 0                       # the point to evaluate next
        self.dropped = 0
        self.drop_reasons = dict.fromkeys(DROP_REASONS, 0)
        self._sent = -1                    # last tag whose own value was handed out
        self._inbox: dict[str, dict[int, StageValue]] = {j: {} for j in self.neighbours}
        self._held: list[StageValue] = []
        # The values used, per neighbour, as a ring indexed by tag (to recognise replays).
        self._used: dict[str, list[StageValue | None]] = {
            j: [None] * self.window_size for j in self.neighbours}
        self._lanes = self._lanes_of()
        self.conflict: Conflict | None = None
        self._window: list[StageValue | None] = [None] * self.window_size
        self._batch_first = 0              # sample index where the current batch starts
        self._batch_size = telemetry_batch
        self._batches: list[TelemetryBatch] = []

    # -- the lockstep ----------------------------------------------------------------------
    @property
    def finished(self) -> bool:
        return self.tag > self.final

    def outgoing(self) -> StageValue | None:
        """The own stage value of the current point, once, if the point exchanges."""
        tag = self.tag
        if tag <= self._sent or tag > self.final or (tag != self.final
                                                     and not self._mask[tag % STAGES]):
            return None
        self._sent = tag
        try:
            output = self.integrator.stage_output()
        except NonFiniteState as exc:
            exc.agent = self.id
            raise
        value = _new_tuple(StageValue, (tag // STAGES, tag % STAGES, *output))
        self._window[tag % self.window_size] = value
        return value

    def deliver(self, sender: str, value: StageValue) -> str | None:
        """Take an in-neighbour's stage value; returns the drop reason if it is not used."""
        slot = self._inbox.get(sender)
        if slot is None:
            return self._drop("unknown sender")
        if len(value) != self._value_size:
            return self._drop("wrong output size")
        tag = value[0] * STAGES + value[1]
        if tag < self.tag:
            used = self._used[sender][tag % self.window_size]
            if used is not None and used[:2] == value[:2] and used != value:
                return self._conflict(sender, value)
            return self._drop("stale tag")
        if tag > self.tag + self.max_lead:
            return self._drop("tag too far ahead")
        if tag in slot:
            if slot[tag] != value:
                return self._conflict(sender, value)
            return self._drop("duplicate tag")
        slot[tag] = value                  # kept as received: no copy on the hot path
        return None

    def _conflict(self, sender: str, value: StageValue) -> str:
        if self.conflict is None:
            self.conflict = Conflict(sender, value.step, value.stage)
        return self._drop("conflicting value")

    def waits_after_gap(self, sender: str) -> bool:
        """True if the current point waits for `sender` although a later value of it is
        already in: the awaited one was lost (an honest sender publishes in tag order)."""
        slot = self._inbox[sender]
        return self.missing() == sender and any(t > self.tag for t in slot)

    def refuse(self, reason: str) -> None:
        """Count a message the runner could not decode; `reason` comes from the runner's
        own fixed set (agentd.formats.wire.WIRE_REASONS), never from a sender."""
        self._drop(reason)

    def _drop(self, reason: str) -> str:
        self.dropped += 1
        self.drop_reasons[reason] = self.drop_reasons.get(reason, 0) + 1
        return reason

    def missing(self) -> str | None:
        """The first in-neighbour whose value the current point still needs, if any."""
        tag = self.tag
        if tag > self.final or (tag != self.final and not self._mask[tag % STAGES]):
            return None
        for j, inbox, _ in self._lanes:
            if tag not in inbox:
                return j
        return None

    def _lanes_of(self) -> tuple[tuple[str, dict, list], ...]:
        """(neighbour, its inbox, its ring of used values), in neighbour order."""
        return tuple((j, self._inbox[j], self._used[j]) for j in self.neighbours)

    def advance(self) -> bool:
        """Evaluate the current point (every needed value is in) and move to the next;
        True if a telemetry batch is ready (take_batches)."""
        tag = self.tag
        stage = tag % STAGES
        last = tag == self.final
        if last or self._mask[stage]:
            if self._sent < tag:
                raise RuntimeError("advance() before the own stage value was handed out")
            values = []
            slot = tag % self.window_size
            for _, inbox, used in self._lanes:
                value = used[slot] = inbox.pop(tag)
                values.append(value)
            self._held = values
        else:
            values = self._held
        integ = self.integrator
        try:
            if stage:                          # stages 1-3: no sample, never the final point
                integ.advance(values)
            else:
                y_n = integ.y
                signals = integ.advance(values, not last)
        except NonFiniteState as exc:
            exc.agent = self.id
            raise
        self.tag = tag + 1
        if stage:
            return False
        log = self.log
        log.append((tag // STAGES) * self.settings.dt, y_n, signals)
        if tag // STAGES + 1 - self._batch_first == self._batch_size or last:
            self._batches.append(log.cut(self.id, self._batch_first, last, self.dropped))
            self._batch_first = tag // STAGES + 1
            return True
        return False

    def poll(self) -> list[StageValue]:
        """Advance as far as the delivered values allow; the own values to publish."""
        out = []
        while self.tag <= self.final:
            value = self.outgoing()
            if value is not None:
                out.append(value)
            if self.missing() is not None:
                break
            self.advance()
        return out

    def failed_batch(self, reason: str) -> TelemetryBatch:
        """The samples since the last batch, cut as the agent's last batch with the reason
        it failed, so the recording goes up to the failure and marks it."""
        return self.log.cut(self.id, self._batch_first, False, self.dropped, reason)

    def take_batches(self) -> list[TelemetryBatch]:
        batches, self._batches = self._batches, []
        return batches

    def served(self, tag: int) -> StageValue | None:
        """The own stage value of `tag` if it is still in the window (for recovery)."""
        value = self._window[tag % self.window_size]
        if value is None or tag_of(value.step, value.stage) != tag:
            return None
        return value

    @property
    def output_size(self) -> int:
        """Components of the plant output this node exchanges."""
        return self._value_size - 2

    @property
    def step(self) -> int:
        return self.tag // STAGES

    @property
    def state(self) -> list[float]:
        return list(self.integrator.y)

    # -- snapshot / restore ----------------------------------------------------------------
    def snapshot(self) -> dict:
        """The node's complete state as plain data (restore() gives back the same node)."""
        log = self.log
        return {
            "version": SNAPSHOT_VERSION, "id": self.id, "tag": self.tag, "sent": self._sent,
            "integrator": self.integrator.snapshot(),
            "inbox": {j: [[t, *value[2:]] for t, value in sorted(slot.items())]
                      for j, slot in self._inbox.items()},
            "held": [list(value) for value in self._held],
            "used": {j: [[tag_of(e.step, e.stage), *e[2:]] for e in self._recent(ring)]
                     for j, ring in self._used.items()},
            "window": [list(e) for e in self._recent(self._window)],
            "log": {k: list(c) for k, c in log.columns.items()},
            "batch_first": self._batch_first,
            "dropped": self.dropped, "drop_reasons": dict(self.drop_reasons),
        }

    def _recent(self, ring: list) -> list:
        """The entries of a tag-indexed ring within the snapshot span, oldest first."""
        size, out = self.window_size, []
        for tag in range(max(0, self.tag - self.snapshot_span), self.tag + 1):
            e = ring[tag % size]
            if e is not None and e.step * STAGES + e.stage == tag:
                out.append(e)
        return out

    def restore(self, snap: dict) -> None:
        if snap.get("version") != SNAPSHOT_VERSION or snap.get("id") != self.id:
            raise ValueError(f"not a snapshot of agent {self.id!r} (version "
                             f"{SNAPSHOT_VERSION})")
        self.tag, self._sent = snap["tag"], snap["sent"]
        self.integrator.restore(snap["integrator"])
        self._inbox = {j: {t: StageValue(*divmod(t, STAGES), *out)
                           for t, *out in snap["inbox"][j]} for j in self.neighbours}
        self._held = [StageValue(*value) for value in snap["held"]]
        size = self.window_size
        self._used = {j: [None] * size for j in self.neighbours}
        for j in self.neighbours:
            for tag, *out in snap["used"][j]:
                self._used[j][tag % size] = StageValue(*divmod(tag, STAGES), *out)
        self._window = [None] * size
        for step, stage, *out in snap["window"]:
            self._window[(step * STAGES + stage) % size] = StageValue(step, stage, *out)
        for k, col in self.log.columns.items():
            del col[:]
            col.extend(snap["log"][k])
        self._batch_first = snap["batch_first"]
        self.dropped = snap["dropped"]
        self.drop_reasons = {**dict.fromkeys(DROP_REASONS, 0), **snap["drop_reasons"]}
        self._batches = []
        self._lanes = self._lanes_of()


def build_node(topo: Topology, agent_id: str) -> AgentNode:
    """The node of one agent of a topology, as every runner builds it. An honest neighbour
    is never more than N steps ahead (strongly connected lockstep), and an agent restarted
    from a checkpoint is at most checkpoint_every steps behind, so the lead bound and the
    served window are max(64, N + 1) + checkpoint_every steps."""
    lead = max(64, len(topo.agents) + 1)
    steps = lead + topo.deployment.checkpoint_every
    return AgentNode(topo.agent(agent_id), topo.graph.in_neighbours(agent_id), topo.settings,
                     telemetry_batch=topo.deployment.telemetry_batch,
                     max_lead_steps=steps, window_steps=steps, snapshot_steps=lead)
