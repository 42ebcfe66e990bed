"""Real-time pacing of the lockstep (`--pace`): at most `pace` simulated seconds per
wall-clock second, as a real plant in the loop or a live view needs. Timing only: the values
computed do not depend on it."""

from __future__ import annotations

import time
from collections.abc import Callable

SLICE_S = 0.1        # a long wait is cut into slices so that a stop is seen within one
LATE_S = 0.05        # late by up to this (or one step, if longer): catch up on schedule


class Pacer:
    """Step s starts no earlier than t0 + (s - s0) * dt / pace, where (t0, s0) is where the
    schedule was anchored. A little late (jitter: up to LATE_S or one step) it catches up,
    so the mean rate is `pace`; later than that (a stall, a neighbour's restart) the
    schedule is anchored anew where it is, so a late run does not burst to catch up."""

    def __init__(self, dt: float, pace: float, *, clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        self.period = dt / pace
        self.late = max(self.period, LATE_S)
        self.clock, self.sleep = clock, sleep
        self.anchor: tuple[float, int] | None = None
        self.reanchored = 0          # how often the schedule was given up (too late)

    def restart(self) -> None:
        """Forget the schedule (e.g. after an unpaced catch-up); the next step anchors it."""
        self.anchor = None

    def wait_for(self, step: int, stopping: Callable[[], bool] = lambda: False) -> None:
        """Return when step `step` may start (at once if it is due or late)."""
        now = self.clock()
        if self.anchor is None:
            self.anchor = (now, step)
            return
        t0, s0 = self.anchor
        due = t0 + (step - s0) * self.period
        if now > due + self.late:
            self.anchor = (now, step)
            self.reanchored += 1
            return
        while now < due and not stopping():
            self.sleep(min(due - now, SLICE_S))
            now = self.clock()
