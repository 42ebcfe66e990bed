"""What an agent serves to others during the run: queries answered from the control plane
with bounded work each (at most wire.MAX_PER_QUERY replies), one reply key per item so that
no consolidation merges them, and a bounded history of telemetry batches."""

from __future__ import annotations

import contextlib
import errno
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
SPILL_BATCHES = 2048      # ... of which the spill file keeps (204 800 steps by default)
SLOT_MARGIN = 64          # a slot's room beyond the first batch (the dropped count grows)
SPILL_MAGIC = b"AGENTD-SPILL-2\n\0"
_FILE_HEAD = struct.Struct("<16sII")   # magic, slot size, slots
_HEAD = struct.Struct("<II")   # slot: batch index + 1 (0: empty), payload length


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
    (the run directory) the newest SPILL_BATCHES are also kept there, so older ones, and
    those of an earlier incarnation of a restarted agent, can still be served. The spill
    file is a ring of fixed-size slots (batch k in slot k mod SPILL_BATCHES), so its size
    is bounded whatever t_end. A spill that cannot be written (a full disk) is given up,
    with one message; the batches in memory are still served. Written by the lockstep
    thread, read by the control plane."""

    def __init__(self, key_of: Callable[[int], str], capacity: int = HISTORY_BATCHES,
                 spill: Path | None = None, spill_batches: int = SPILL_BATCHES,
                 on_spill_error: Callable[[str], None] | None = None) -> None:
        self.capacity, self._key_of = capacity, key_of
        self._batches: OrderedDict[int, bytes] = OrderedDict()
        self._slots: dict[int, int] = {}        # batch index -> its slot in the spill file
        self._in_slot: dict[int, int] = {}      # slot -> the batch index it holds
        self._lock = threading.Lock()
        self._slot_size = 0                     # bytes of a slot's payload (0: no header yet)
        self._spill_batches = spill_batches
        self._on_spill_error = on_spill_error
        self.spill_error: str | None = None     # why spilling stopped
        self._fd: int | None = None            # the spill file (read and written in place)
        self._spill_path = spill
        if spill is not None:
            try:
                spill.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
                self._fd = os.open(spill, os.O_RDWR | os.O_CREAT, 0o600)
                self._load()
            except OSError as exc:
                self._give_up(spill, exc)

    def _load(self) -> None:
        """Index the batches an earlier incarnation spilled (a file of another layout, or
        a torn header, is started afresh)."""
        fd = self._fd
        head = os.pread(fd, _FILE_HEAD.size, 0)
        if len(head) == _FILE_HEAD.size:
            magic, slot_size, slots = _FILE_HEAD.unpack(head)
            if magic == SPILL_MAGIC and slots == self._spill_batches and slot_size > 0:
                self._slot_size = slot_size
                for slot in range(slots):
                    raw = os.pread(fd, _HEAD.size, self._slot_at(slot))
                    if len(raw) < _HEAD.size:
                        break
                    index, size = _HEAD.unpack(raw)
                    if index and size <= slot_size and index - 1 not in self._slots:
                        self._slots[index - 1] = slot
                        self._in_slot[slot] = index - 1
                return
        os.ftruncate(fd, 0)

    def _slot_at(self, slot: int) -> int:
        return _FILE_HEAD.size + slot * (_HEAD.size + self._slot_size)

    def _give_up(self, path: object, exc: OSError) -> None:
        self.spill_error = f"{path}: {exc.strerror or exc}"
        self.close()
        self._slots.clear()
        self._in_slot.clear()
        if self._on_spill_error is not None:
            self._on_spill_error(self.spill_error)

    def add(self, index: int, payload: bytes) -> None:
        with self._lock:
            self._batches[index] = payload
            while len(self._batches) > self.capacity:
                self._batches.popitem(last=False)
            if self._fd is None:
                return
            try:
                self._spill(index, payload)
            except OSError as exc:
                self._give_up(self._spill_path, exc)

    def _spill(self, index: int, payload: bytes) -> None:
        fd = self._fd
        if not self._slot_size:             # the first batch sets the slot size
            self._slot_size = len(payload) + SLOT_MARGIN
            os.ftruncate(fd, 0)
            os.pwrite(fd, _FILE_HEAD.pack(SPILL_MAGIC, self._slot_size, self._spill_batches),
                      0)
        if len(payload) > self._slot_size:
            return                          # not spilled (memory only); cannot happen
        slot = index % self._spill_batches
        old = self._in_slot.pop(slot, None)
        if old is not None:
            self._slots.pop(old, None)
        record = _HEAD.pack(index + 1, len(payload)) + payload
        if os.pwrite(fd, record, self._slot_at(slot)) != len(record):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        self._slots[index] = slot
        self._in_slot[slot] = index

    def _get(self, index: int) -> bytes | None:
        if index in self._batches:
            return self._batches[index]
        slot = self._slots.get(index)
        if slot is None or self._fd is None:
            return None
        try:
            raw = os.pread(self._fd, _HEAD.size + self._slot_size,
                           self._slot_at(slot))
        except OSError:
            return None
        if len(raw) < _HEAD.size:
            return None
        stored, size = _HEAD.unpack_from(raw)
        if stored != index + 1 or len(raw) < _HEAD.size + size:
            return None
        return raw[_HEAD.size:_HEAD.size + size]

    def replies(self, query: zenoh.Query) -> list[tuple[str, bytes]]:
        wanted = wire.history_request(query.parameters)
        with self._lock:
            found = [(k, self._get(k)) for k in wanted]
        return [(self._key_of(k), p) for k, p in found if p is not None]

    def close(self) -> None:
        if self._fd is not None:
            with contextlib.suppress(OSError):
                os.close(self._fd)
            self._fd = None

    def __len__(self) -> int:
        return len(self._batches)
