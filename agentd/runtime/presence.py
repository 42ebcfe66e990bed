"""Which liveliness tokens of a run are present, fed from Zenoh threads into asyncio.

Tokens (see agentd/formats/wire.py): an agent's `alive` token, its `done` token, the
observer's `alive` token and its per-agent `recorded` tokens. Each watched key gets its own
liveliness subscriber (no wildcard over agents), with history so tokens declared earlier are
reported.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable, Iterable

import zenoh


def post(loop: asyncio.AbstractEventLoop, fn: Callable, *args: object) -> None:
    """Hand work from a Zenoh callback thread to the asyncio loop; never blocks."""
    try:
        loop.call_soon_threadsafe(fn, *args)
    except RuntimeError:  # loop already closed during shutdown
        pass


class Presence:
    def __init__(self, session: zenoh.Session, loop: asyncio.AbstractEventLoop,
                 keys: Iterable[str], on_change: Callable[[str, bool], None] | None = None,
                 ) -> None:
        self.present: set[str] = set()
        self.seen: set[str] = set()          # keys that were present at some point
        self._gone_since: dict[str, float] = {}   # key -> monotonic time it went away
        self._on_change = on_change
        self._changed = asyncio.Event()
        self._closed = False
        self._subscribers = [
            session.liveliness().declare_subscriber(
                key, lambda sample: post(loop, self._update, str(sample.key_expr),
                                         sample.kind == zenoh.SampleKind.PUT),
                history=True)
            for key in dict.fromkeys(keys)
        ]

    def _update(self, key: str, alive: bool) -> None:
        if self._closed:             # posted before close(), run after: nothing to do
            return
        if alive:
            self.present.add(key)
            self.seen.add(key)
            self._gone_since.pop(key, None)
        else:
            self.present.discard(key)
            self._gone_since[key] = time.monotonic()
        self._changed.set()
        if self._on_change:
            self._on_change(key, alive)

    def gone_for(self, key: str) -> float:
        """Seconds since `key` went away (0 while present or never seen)."""
        since = self._gone_since.get(key)
        return 0.0 if since is None or key in self.present else time.monotonic() - since

    async def wait_until(self, condition: Callable[[], bool], timeout: float,
                         poll: Callable[[], None] | None = None) -> bool:
        """Wait until condition() holds (re-checked on every change); False on timeout.
        `poll`, if given, runs every 20 ms meanwhile (used to serve queries)."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout
        while not condition():
            remaining = deadline - loop.time()
            if remaining <= 0:
                return False
            self._changed.clear()
            try:
                await asyncio.wait_for(self._changed.wait(),
                                       min(remaining, 0.02 if poll else remaining))
            except TimeoutError:
                pass
            if poll:
                poll()
        return True

    def close(self) -> None:
        self._closed = True
        for sub in self._subscribers:
            sub.undeclare()
        self._subscribers.clear()
