"""What an agent serves to others during the run: queries answered from the control plane
with bounded work each (at most wire.MAX_PER_QUERY replies), one reply key per item so that
no consolidation merges them, and a bounded history of telemetry batches."""

from __future__ import annotations

import os
import struct
import threading
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path

import zenoh

from agentd.formats import wire

QUERIES_PER_TICK = 64
HISTORY_BATCHES = 256     # telemetry batches kept for the observer (25 600 steps by default)
_HEAD = struct.Struct("<II")   # spill record: batch index, payload length


def serve_queries(queryable: zenoh.Queryable,
                  replies: Callable[[zenoh.Query], list[tuple[str, bytes]]],
                  most: int = QUERIES_PER_TICK) -> int:
    """Answer the queries waiting in a ring-channel queryable, at most `most`; returns how
    many were answered."""
    for answered in range(most):
        query = queryable.try_recv()
        if query is None:
            return answered
        try:
            for key, payload in replies(query):
                query.reply(key, payload)
        except zenoh.ZError:
            pass                       # the querier went away, or a reply key is not its
        finally:
            query.drop()
    return most


class BatchHistory:
    """An agent's encoded telemetry batches, for the observer to ask again. The newest
    HISTORY_BATCHES are kept in memory (memory does not grow with t_end); with a spill file
    (the run directory) every batch is also appended there, so older ones, and those of an
    earlier incarnation of a restarted agent, can still be served. Written by the lockstep
    thread, read by the control plane."""

    def __init__(self, key_of: Callable[[int], str], capacity: int = HISTORY_BATCHES,
                 spill: Path | None = None) -> None:
        self.capacity, self._key_of = capacity, key_of
        self._batches: OrderedDict[int, bytes] = OrderedDict()
        self._offsets: dict[int, tuple[int, int]] = {}
        self._lock = threading.Lock()
        self._spill = spill
        self._file = None
        if spill is not None:
            spill.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
            self._file = open(spill, "a+b")
            self._load()

    def _load(self) -> None:
        """Index the batches an earlier incarnation spilled; drop a torn last record."""
        fh, pos = self._file, 0
        fh.seek(0)
        while len(head := fh.read(_HEAD.size)) == _HEAD.size:
            index, size = _HEAD.unpack(head)
            if len(fh.read(size)) != size:
                break
            self._offsets[index] = (pos + _HEAD.size, size)
            pos += _HEAD.size + size
        fh.truncate(pos)
        fh.seek(pos)

    def add(self, index: int, payload: bytes) -> None:
        with self._lock:
            self._batches[index] = payload
            while len(self._batches) > self.capacity:
                self._batches.popitem(last=False)
            if self._file is not None:
                pos = self._file.seek(0, os.SEEK_END)
                self._file.write(_HEAD.pack(index, len(payload)) + payload)
                self._file.flush()
                self._offsets[index] = (pos + _HEAD.size, len(payload))

    def _get(self, index: int) -> bytes | None:
        if index in self._batches:
            return self._batches[index]
        where = self._offsets.get(index)
        if where is None or self._file is None:
            return None
        self._file.seek(where[0])
        data = self._file.read(where[1])
        self._file.seek(0, os.SEEK_END)
        return data

    def replies(self, query: zenoh.Query) -> list[tuple[str, bytes]]:
        wanted = wire.history_request(query.parameters)
        with self._lock:
            found = [(k, self._get(k)) for k in wanted]
        return [(self._key_of(k), p) for k, p in found if p is not None]

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None

    def __len__(self) -> int:
        return len(self._batches)
