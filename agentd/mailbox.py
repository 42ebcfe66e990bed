"""Lockstep mailbox: stage values from in-neighbours, keyed by (step, stage).

Early messages are buffered; messages that are malformed, stale, duplicated or too far
ahead are dropped and counted. Lives in the asyncio thread (no locks needed).
"""

from __future__ import annotations

import asyncio
from collections.abc import Sequence

from agentd.wire import WireError, decode_stage

STAGES = 4


class NeighbourLost(RuntimeError):
    pass


class Mailbox:
    def __init__(self, neighbours: Sequence[str], max_lead_steps: int) -> None:
        self.neighbours = tuple(neighbours)
        self.max_lead = max_lead_steps * STAGES
        self.dropped = 0
        self.drop_reasons: dict[str, int] = {}
        self._buffer: dict[int, dict[str, tuple[float, float]]] = {}
        self._current = 0                    # tag index step * 4 + stage being awaited
        self._waiter: asyncio.Future | None = None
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
        if tag < self._current:
            self._drop("stale tag")
            return
        if tag > self._current + self.max_lead:
            self._drop("tag too far ahead")
            return
        slot = self._buffer.setdefault(tag, {})
        if sender in slot:
            self._drop("duplicate tag")
            return
        slot[sender] = (value.x, value.v)
        if tag == self._current and len(slot) == len(self.neighbours):
            self._wake()

    def fail(self, error: Exception) -> None:
        """A neighbour left: the run cannot complete."""
        self._failure = error
        self._wake()

    def _wake(self) -> None:
        if self._waiter is not None and not self._waiter.done():
            self._waiter.set_result(None)

    async def collect(self, step: int, stage: int, timeout: float
                      ) -> tuple[list[float], list[float]]:
        """Neighbours' (x, v) for this tag, in neighbour order."""
        tag = step * STAGES + stage
        self._current = tag
        slot = self._buffer.get(tag)
        while slot is None or len(slot) < len(self.neighbours):
            if self._failure:
                raise self._failure
            self._waiter = asyncio.get_running_loop().create_future()
            try:
                await asyncio.wait_for(self._waiter, timeout)
            except TimeoutError:
                missing = [j for j in self.neighbours if j not in (slot or {})]
                raise NeighbourLost(f"no stage value from {missing} for step {step} stage "
                                    f"{stage} within {timeout:g} s") from None
            slot = self._buffer.get(tag)
        del self._buffer[tag]
        self._current = tag + 1
        return ([slot[j][0] for j in self.neighbours], [slot[j][1] for j in self.neighbours])
