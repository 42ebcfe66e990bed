"""Which liveliness tokens of a run are present, polled by the asyncio control plane.

Tokens (see agentd/formats/wire.py): an agent's `alive` token, its `done` token, the
observer's `alive` token and its per-agent `recorded` tokens. Each watched key gets its own
liveliness subscriber (no wildcard over agents), with history so tokens declared earlier are
reported, on a small ring channel: Zenoh never runs Python code for us (no callback can hold
up a Zenoh thread or the session's close) and never waits for us; the newest sample of a key
is its state.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable, Iterable

import zenoh

RING = 16                     # liveliness samples kept per key between two polls
POLL_S = 0.01


class Presence:
    def __init__(self, session: zenoh.Session, keys: Iterable[str],
                 on_change: Callable[[str, bool], None] | None = None) -> None:
        self.present: set[str] = set()
        self.seen: set[str] = set()          # keys that were present at some point
        self._on_change = on_change
        self._subscribers = [
            session.liveliness().declare_subscriber(key, zenoh.handlers.RingChannel(RING),
                                                    history=True)
            for key in dict.fromkeys(keys)
        ]

    def poll(self) -> bool:
        """Take in every liveliness change since the last poll; True if there was any."""
        changed = False
        for sub in self._subscribers:
            while (sample := sub.try_recv()) is not None:
                self._update(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)
                changed = True
        return changed

    def _update(self, key: str, alive: bool) -> None:
        if alive:
            self.present.add(key)
            self.seen.add(key)
        else:
            self.present.discard(key)
        if self._on_change:
            self._on_change(key, alive)

    async def wait_until(self, condition: Callable[[], bool], timeout: float,
                         poll: Callable[[], object] | None = None) -> bool:
        """Wait until condition() holds (checked after every poll, every 10 ms); False on
        timeout. `poll`, if given, runs as often (used to serve queries)."""
        return await wait_until(lambda: self, condition, timeout, poll)

    def close(self) -> None:
        for sub in self._subscribers:
            sub.undeclare()
        self._subscribers.clear()


async def wait_until(presence: Callable[[], Presence], condition: Callable[[], bool],
                     timeout: float, poll: Callable[[], object] | None = None) -> bool:
    """Presence.wait_until for a presence that may be replaced meanwhile (the observer's,
    when it rejoins): `presence()` gives the current one."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout
    while True:
        presence().poll()
        if condition():
            return True
        if loop.time() >= deadline:
            return False
        await asyncio.sleep(POLL_S)
        if poll:
            poll()
