"""The lockstep driver: one agent's node (agentd.core.node.AgentNode) driven over Zenoh, one
point per pass, in its own thread. It publishes the node's own stage values, takes each
in-neighbour's from a ring channel (never blocking Zenoh's threads), asks a sender's served
window when a value is lost (agentd.core.recovery) or late (a nudge from the control
plane), answers a few window queries per step itself, paces the run (--pace) and hands
snapshots to the checkpoint writer. The agent process (agentd.runtime.agent) owns the
session, the entities and the control plane; this is the only code on the hot path.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import zenoh

from agentd.core.node import AgentNode
from agentd.core.recovery import Recovery, Request
from agentd.core.schedule import STAGES, exchanges_among, tag_of
from agentd.formats import wire
from agentd.runtime import faults
from agentd.runtime.lifecycle import name_thread
from agentd.runtime.pacing import Pacer
from agentd.runtime.placement import pin_lockstep_thread
from agentd.runtime.served import serve_queries

WAKE = b"agentd-wake"         # session-local payload that wakes the lockstep thread
NUDGE_MEMORY = 4096           # (sender, tag) fetched by nudges, to recognise needless ones
NUDGE_FETCH = 8               # tags a nudge asks for: a late value's successors are late
FETCH_TIMEOUT_S = 1.0
LOCKSTEP_QUERIES = 2          # window queries the lockstep thread answers per step


class NeighbourLost(RuntimeError):
    pass


class ConflictingValues(NeighbourLost):
    """Two different values for one stage of one sender: a second publisher on its key."""


def conflict_text(node: AgentNode) -> str:
    c = node.conflict
    return (f"two different stage values from {c.sender!r} for step {c.step} stage "
            f"{c.stage}: a second publisher on its key (or a non-deterministic agent)")


class LockstepDriver:
    def __init__(self, node: AgentNode, run_id: str, *, pacer: Pacer | None,
                 checkpoint_every: int, checkpoint: Callable[[tuple[int, dict]], None],
                 publish_batches: Callable[[], None], discarder: faults.Discarder,
                 publish_pause: float = 0.0) -> None:
        self.node, self.id, self.run_id = node, node.id, run_id
        self.pacer, self.checkpoint_every = pacer, checkpoint_every   # 0: no checkpoints
        self.checkpoint, self.publish_batches = checkpoint, publish_batches
        self.discarder, self.publish_pause = discarder, publish_pause
        self.recovery = Recovery(node, gap_chunk=wire.MAX_PER_QUERY, stall_chunk=NUDGE_FETCH)
        self.recovered_by_nudge = 0      # values recovered by a nudge (the value was late)
        self.recovered_needlessly = 0    # ... and then also arrived as sent
        self._nudge_fetched: set[tuple[str, int]] = set()
        self.failure: BaseException | None = None   # set by the control plane: stop
        self.recover_due = False         # set by the control plane: nudge at the next wake
        self.catching_up: set[str] = set()   # resumed: in-neighbours still to catch up on
        self.caught_up_wall: float | None = None    # when a resumed agent was back in step
        self.lockstep_cpu = 0.0          # CPU time of the lockstep thread (s)

    def attach(self, session: zenoh.Session, rings: dict, put: Callable[[bytes], None],
               window_q: zenoh.Queryable, window_replies: Callable) -> None:
        """The agent's Zenoh entities: its session, the in-neighbours' ring channels, its
        stage publisher and its window queryable with the function that answers it."""
        self.session, self.rings, self.put = session, rings, put
        self.window_q, self.window_replies = window_q, window_replies

    def run(self) -> None:
        """In the lockstep thread: drive the node until its last point; its CPU time is
        reported in the result (lockstep_cpu_s)."""
        name_thread("lockstep")          # as /proc/PID/task/*/comm shows it
        pin_lockstep_thread()            # --placement split: onto the lockstep CPUs
        cpu0 = time.thread_time()
        try:
            self._drive()
        finally:
            self.lockstep_cpu = time.thread_time() - cpu0

    def _drive(self) -> None:
        node, me, rings = self.node, self.id, self.rings
        size = node.output_size
        put, encode = self.put, wire.stage_encoder(size)
        decode = wire.decode_stage
        if self.publish_pause > 0:
            put = faults.Holder(put, self.publish_pause)
        nudge_fetched, recovery_after = self._nudge_fetched, self.recovery.after
        outgoing, missing, advance = node.outgoing, node.missing, node.advance
        discard = self.discarder if self.discarder.fraction > 0 else None
        every = STAGES * self.checkpoint_every
        final = node.final
        n_steps, coupling = node.settings.n_steps, node.settings.coupling
        pacer = self.pacer

        def stopping() -> bool:
            return self.failure is not None

        # A neighbour's window query (a nudge, a catch-up) is answered here too, a few per
        # step, instead of waiting for the control plane's next tick (up to 100 ms while
        # the lockstep runs); a flood stays the control plane's, bounded per tick.
        window_q, window_replies = self.window_q, self.window_replies
        while node.tag <= final:                 # one point per pass: advance() moves on
            if pacer is not None and node.tag % STAGES == 0:
                if self.catching_up:        # resumed: catch up at full speed, then pace
                    pacer.restart()
                else:
                    pacer.wait_for(node.step, stopping)
            value = outgoing()
            if value is not None:
                put(encode(me, *value))
            j = missing()
            while j is not None:
                if j in self.catching_up:
                    # Resumed from a checkpoint: take the values we need from each sender's
                    # window in chunks of tags until a chunk comes back short of the values
                    # its tags hold (the sender's frontier; under hold coupling a chunk of
                    # 64 tags holds 16 values).
                    tag = node.tag
                    if self._fetch(Request(j, tag, wire.MAX_PER_QUERY)) < exchanges_among(
                            tag, wire.MAX_PER_QUERY, n_steps, coupling):
                        self.catching_up.discard(j)
                        if not self.catching_up:
                            self.caught_up_wall = time.time()
                    j = missing()
                    continue
                payload = rings[j].recv().payload.to_bytes()
                if self.failure is not None:
                    raise self.failure
                if payload == WAKE:
                    if self.recover_due:
                        self.recover_due = False
                        request = self.recovery.stalled()
                        if request is not None:
                            self._fetch(request, nudge=True)
                elif discard is None or not discard(payload):
                    try:
                        value = decode(payload, j, size)
                    except wire.WireError as exc:
                        node.refuse(exc.reason)
                    else:
                        reason = node.deliver(j, value)
                        if reason is not None:          # a conflict is always a drop too
                            if node.conflict is not None:
                                raise ConflictingValues(conflict_text(self.node))
                            if nudge_fetched and reason == "stale tag":
                                self._note_twin(j, tag_of(value[0], value[1]))
                        tag = tag_of(value[0], value[1])
                        if tag > node.tag:          # ahead of the point: maybe a gap
                            request = recovery_after(j, tag)
                            if request is not None:         # the awaited one was lost
                                self._fetch(request)
                j = missing()
            if advance():
                self.publish_batches()
            if node.tag % STAGES == 0:
                serve_queries(window_q, window_replies, LOCKSTEP_QUERIES)
            if every and node.tag % every == 0 and node.tag <= final:
                self.checkpoint((node.step, node.snapshot()))

    def _note_twin(self, j: str, tag: int) -> None:
        """A stale value arrived as sent: needless if a nudge had already fetched it."""
        if (j, tag) in self._nudge_fetched:
            self._nudge_fetched.discard((j, tag))
            self.recovered_needlessly += 1

    def _fetch(self, request: Request, nudge: bool = False) -> int:
        """Ask an in-neighbour's served window for the request's values (lockstep thread);
        returns how many were new. A nudge's fetches are remembered (bounded) so that their
        twins arriving later are recognised (patience.py)."""
        j, size = request.sender, self.node.output_size
        replies = self.session.get(
            f"{wire.window_key(self.run_id, j)}/**?"
            f"{wire.window_parameters(request.first, request.count)}",
            consolidation=zenoh.ConsolidationMode.NONE, timeout=FETCH_TIMEOUT_S)
        values = []
        for reply in replies:
            if reply.ok is None:
                continue
            try:
                values.append(wire.decode_stage(reply.ok.payload.to_bytes(), j, size))
            except wire.WireError as exc:
                self.node.refuse(exc.reason)
        new = self.recovery.take(j, values)
        if self.node.conflict is not None:
            raise ConflictingValues(conflict_text(self.node))
        if nudge:
            self.recovered_by_nudge += len(new)
            for value in new:
                if len(self._nudge_fetched) >= NUDGE_MEMORY:
                    self._nudge_fetched.clear()
                self._nudge_fetched.add((j, tag_of(value[0], value[1])))
        return len(new)
