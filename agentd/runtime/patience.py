"""How long an agent waits for an in-neighbour's stage value before it asks the sender's
served window for it (the recovery nudge), adapted to the run. Pure: no clock of its own.

A value that never comes (lost on a link, evicted from a full ring) must be fetched soon,
or the lockstep waits for nothing. A value that is merely late (64 agents sharing 2 CPUs,
a slow link) arrives anyway, and fetching it is needless work: a query through the network,
an answer, and the same value dropped as stale when it lands. The agent counts those
needless fetches; each of them doubles the patience (up to a cap), and without them it decays
back to the base with a fixed half-life; each needless fetch counts, so the patience
adapts within a few ticks however many come at once. A lost value after quiet times is
fetched within the base time; under sustained lateness a loss costs at most the cap.
"""

from __future__ import annotations


class Patience:
    def __init__(self, base_s: float, max_s: float, half_life_s: float) -> None:
        self.base_s, self.max_s, self.half_life_s = base_s, max_s, half_life_s
        self.seconds = base_s
        self._needless = 0
        self._last: float | None = None

    def update(self, needless_total: int, now: float) -> float:
        """The patience after a tick at `now` (seconds, any monotonic clock), given the
        number of needless fetches so far."""
        if needless_total > self._needless:
            grown = min(needless_total - self._needless, 64)     # 2**64: past any cap
            self.seconds = min(self.max_s, self.seconds * 2.0 ** grown)
        elif self._last is not None and self.seconds > self.base_s:
            decay = 0.5 ** ((now - self._last) / self.half_life_s)
            self.seconds = max(self.base_s, self.seconds * decay)
        self._needless, self._last = needless_total, now
        return self.seconds
