"""What an agent serves to others during the run: queries answered from the control plane
with bounded work each (at most wire.MAX_PER_QUERY replies), one reply key per item so that
no consolidation merges them, and a bounded history of telemetry batches."""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable

import zenoh

from agentd.formats import wire

QUERIES_PER_TICK = 64
HISTORY_BATCHES = 256     # telemetry batches kept for the observer (25 600 steps by default)


def serve_queries(queryable: zenoh.Queryable,
                  replies: Callable[[zenoh.Query], list[tuple[str, bytes]]]) -> None:
    """Answer the queries waiting in a ring-channel queryable, at most QUERIES_PER_TICK."""
    for _ in range(QUERIES_PER_TICK):
        query = queryable.try_recv()
        if query is None:
            return
        try:
            for key, payload in replies(query):
                query.reply(key, payload)
        except zenoh.ZError:
            pass                       # the querier went away, or a reply key is not its
        finally:
            query.drop()


class BatchHistory:
    """The newest HISTORY_BATCHES encoded telemetry batches of one agent; memory does not
    grow with t_end. Written by the lockstep thread, read by the control plane."""

    def __init__(self, capacity: int = HISTORY_BATCHES) -> None:
        self.capacity = capacity
        self._batches: OrderedDict[int, tuple[str, bytes]] = OrderedDict()
        self._lock = threading.Lock()

    def add(self, index: int, key: str, payload: bytes) -> None:
        with self._lock:
            self._batches[index] = (key, payload)
            while len(self._batches) > self.capacity:
                self._batches.popitem(last=False)

    def replies(self, query: zenoh.Query) -> list[tuple[str, bytes]]:
        wanted = wire.history_request(query.parameters)
        with self._lock:
            return [self._batches[k] for k in wanted if k in self._batches]

    def __len__(self) -> int:
        return len(self._batches)
