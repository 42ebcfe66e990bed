"""Lockstep mailbox: stage values from in-neighbours, keyed by (step, stage).

It lives in the agent's lockstep thread and pulls payloads from one blocking receive function
per neighbour (a Zenoh FIFO channel in the agent). Early messages are buffered; messages that
are malformed, stale, duplicated or too far ahead are dropped and counted. Another thread
stops a blocked `collect` with `abort(error)` followed by a wake-up payload.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

from agentd.wire import WireError, decode_stage

STAGES = 4


class NeighbourLost(RuntimeError):
    pass


class Mailbox:
    def __init__(self, neighbours: Sequence[str], max_lead_steps: int,
                 receive: Callable[[str], bytes]) -> None:
        self.neighbours = tuple(neighbours)
        self.max_lead = max_lead_steps * STAGES
        self.dropped = 0
        self.drop_reasons: dict[str, int] = {}
        self.current = 0                     # tag step * 4 + stage being collected
        self.waiting_on: str | None = None   # neighbour `collect` is blocked on, if any
        self._receive = receive
        self._buffer: dict[str, dict[int, tuple[float, float]]] = {j: {} for j in neighbours}
        self._failure: Exception | None = None

    def _drop(self, reason: str) -> None:
        self.dropped += 1
        self.drop_reasons[reason] = self.drop_reasons.get(reason, 0) + 1

    def deliver(self, sender: str, payload: bytes) -> None:
        try:
            value = decode_stage(payload, sender)
        except WireError as exc:
            self._drop(str(exc)[:80])
            return
        tag = value.step * STAGES + value.stage
        if tag < self.current:
            self._drop("stale tag")
        elif tag > self.current + self.max_lead:
            self._drop("tag too far ahead")
        elif tag in self._buffer[sender]:
            self._drop("duplicate tag")
        else:
            self._buffer[sender][tag] = (value.x, value.v)

    def abort(self, error: Exception) -> None:
        """Make the next (or the blocked) collect raise `error`; the caller then wakes the
        receive function the mailbox is blocked on."""
        self._failure = error

    def collect(self, step: int, stage: int) -> tuple[list[float], list[float]]:
        """Neighbours' (x, v) for this tag, in neighbour order; blocks until all are in."""
        tag = step * STAGES + stage
        self.current = tag
        xs, vs = [], []
        for j in self.neighbours:
            slot = self._buffer[j]
            while tag not in slot:
                if self._failure is not None:
                    raise self._failure
                self.waiting_on = j
                payload = self._receive(j)
                if self._failure is not None:
                    raise self._failure
                self.deliver(j, payload)
            x, v = slot.pop(tag)
            xs.append(x)
            vs.append(v)
        self.waiting_on = None
        self.current = tag + 1
        return xs, vs
