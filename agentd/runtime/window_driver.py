"""The window driver: one agent's window node (agentd.core.window.WindowNode) driven over
Zenoh in its own thread, for `[run] exchange = "window"`. It publishes the node's window
messages (one per iteration) on the agent's stage key, takes each in-neighbour's from a ring
channel (never blocking Zenoh's threads), asks a sender for a message it lost (a later one
of it came: a gap) or that is late (a nudge from the control plane), and hands the node's
window-boundary snapshots to the checkpoint writer. The agent process
(agentd.runtime.agent) owns the session, the entities and the control plane.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import zenoh

from agentd.core.window import WindowNode
from agentd.formats import wire
from agentd.runtime import faults
from agentd.runtime.lifecycle import name_thread
from agentd.runtime.lockstep import WAKE, ConflictingValues
from agentd.runtime.placement import pin_lockstep_thread

FETCH_TIMEOUT_S = 1.0


def conflict_text(node: WindowNode) -> str:
    c = node.conflict
    return (f"two different window messages from {c.sender!r} for window {c.step} iteration "
            f"{c.stage}: a second publisher on its key (or a non-deterministic agent)")


class WindowDriver:
    def __init__(self, node: WindowNode, run_id: str, *,
                 checkpoint: Callable[[tuple[int, dict]], None],
                 publish_batches: Callable[[], None], discarder: faults.Discarder) -> None:
        self.node, self.id, self.run_id = node, node.id, run_id
        self.checkpoint, self.publish_batches, self.discarder = (checkpoint, publish_batches,
                                                                 discarder)
        self.failure: BaseException | None = None   # set by the control plane: stop
        self.recover_due = False         # set by the control plane: nudge at the next wake
        self.recovered = 0               # messages that came by a request and were new
        self.recovered_needlessly = 0    # not tracked here: the nudge patience of the
                                         # agent's watch (runtime.patience) stays at its start
        self.catching_up: set[str] = set()   # resumed: unused (a resumed node replays)
        self.caught_up_wall: float | None = None
        self.cpu = 0.0                   # CPU time of the driver thread (s)
        self._decode = None

    def attach(self, session: zenoh.Session, rings: dict, put: Callable[[bytes], None],
               window_q: zenoh.Queryable, window_replies: Callable) -> None:
        self.session, self.rings, self.put = session, rings, put
        self.window_q, self.window_replies = window_q, window_replies

    def run(self) -> None:
        name_thread("lockstep")
        pin_lockstep_thread()
        cpu0 = time.thread_time()
        try:
            self._drive()
        finally:
            self.cpu = time.thread_time() - cpu0

    def _decoder(self) -> Callable[[bytes, str], object]:
        node = self.node
        agents, size, most = len(node.agents), node.output_size, node.most_points

        def decode(payload: bytes, sender: str):
            return wire.decode_window(payload, sender, agents, size, most)
        return decode

    def _drive(self) -> None:
        node, me, rings, put = self.node, self.id, self.rings, self.put
        decode = self._decode = self._decoder()
        discard = self.discarder if self.discarder.fraction > 0 else None
        encode = wire.encode_window
        while not node.finished:
            for msg in node.poll():
                put(encode(me, msg))
            for item in node.take_snapshots():
                self.checkpoint(item)
            if node.batches_ready:
                self.publish_batches()
            if node.finished:
                break
            # Everything already in, from every in-neighbour, before waiting for one.
            if self._drain(decode, discard):
                continue
            want = node.missing()
            j = want[0] if want is not None else node.neighbours[0]
            payload = rings[j].recv().payload.to_bytes()
            if self.failure is not None:
                raise self.failure
            if payload == WAKE:
                if self.recover_due:
                    self.recover_due = False
                    if (want := node.missing()) is not None:
                        self._fetch(*want)
                continue
            self._take(j, payload, decode, discard)

    def _drain(self, decode, discard) -> bool:
        """Deliver what waits in the rings; True if any message was taken."""
        took = False
        for j, ring in self.rings.items():
            while (sample := ring.try_recv()) is not None:
                payload = sample.payload.to_bytes()
                if payload == WAKE:
                    if self.failure is not None:
                        raise self.failure
                    continue
                took = True
                self._take(j, payload, decode, discard)
        return took

    def _take(self, j: str, payload: bytes, decode, discard) -> None:
        node = self.node
        if discard is not None and discard(payload):
            return
        try:
            msg = decode(payload, j)
        except wire.WireError as exc:
            node.refuse(exc.reason)
            return
        node.deliver(j, msg)
        if node.conflict is not None:
            raise ConflictingValues(conflict_text(node))
        if node.waits_after_gap(j):              # a later message of j: the awaited lost
            want = node.missing()
            if want is not None:
                self._fetch(*want)

    def _fetch(self, j: str, window: int, iteration: int) -> int:
        """Ask in-neighbour j for its message of (window, iteration) (or its final values
        of the window); returns how many new messages came."""
        replies = self.session.get(
            f"{wire.window_key(self.run_id, j)}/**?"
            f"{wire.iteration_parameters(window, iteration)}",
            consolidation=zenoh.ConsolidationMode.NONE, timeout=FETCH_TIMEOUT_S)
        new = 0
        for reply in replies:
            if reply.ok is None:
                continue
            try:
                msg = self._decode(reply.ok.payload.to_bytes(), j)
            except wire.WireError as exc:
                self.node.refuse(exc.reason)
                continue
            new += self.node.deliver(j, msg) is None
        if self.node.conflict is not None:
            raise ConflictingValues(conflict_text(self.node))
        self.recovered += new
        return new
