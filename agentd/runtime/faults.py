"""Fault injection for tests only (`--test-drop-fraction`, `--test-publish-pause`,
`--test-signal`): a lossy or slow link inside an agent process, so that its recovery is
exercised over real Zenoh, and a process that kills or stops itself at a given step, so
that a test's faults land at the same point of the run on any machine. Nothing here runs
unless a test asks for it."""

from __future__ import annotations

import os
import signal
import time
from collections.abc import Callable, Sequence

PAUSE_EVERY = 16              # --test-publish-pause holds every 16th stage value


class Discarder:
    """Testing aid: discards a fixed, reproducible share of received stage values, as a
    lossy link or an overflowing buffer would, so that recovery is exercised."""

    def __init__(self, fraction: float, seed: str) -> None:
        import random
        self.fraction, self.count = fraction, 0
        self._rng = random.Random(seed)

    def __call__(self, payload: bytes) -> bool:
        if self.fraction <= 0.0 or self._rng.random() >= self.fraction:
            return False
        self.count += 1
        return True


SIGNALS = {"KILL": signal.SIGKILL, "STOP": signal.SIGSTOP, "TERM": signal.SIGTERM}


class SignalAt:
    """Testing aid: the process sends itself each (step, signal name) of `plan` once it has
    passed that step (an agent: its telemetry batch that ends at or after it; the observer:
    the first batch it records that does). A process started again (resumed) is given no
    plan: each fault happens once."""

    def __init__(self, plan: Sequence[tuple[int, str]]) -> None:
        self._plan = sorted((step, SIGNALS[name]) for step, name in plan)

    def __bool__(self) -> bool:
        return bool(self._plan)

    def __call__(self, step: int) -> None:
        while self._plan and step >= self._plan[0][0]:
            _, signum = self._plan.pop(0)
            os.kill(os.getpid(), signum)


def signal_plan(entries: Sequence[tuple[str, int, str]], who: str) -> list[tuple[int, str]]:
    """The (step, signal) entries of `--test-signal WHO@STEP=SIG` for this process."""
    return [(step, name) for w, step, name in entries if w == who]


class Holder:
    """Testing aid: holds every PAUSE_EVERY-th stage value for `seconds` after it entered
    the served window and before it is sent, as a slow link or a starved CPU would: the
    value comes late but is not lost."""

    def __init__(self, put: Callable[[bytes], None], seconds: float) -> None:
        self.put, self.seconds, self.count = put, seconds, 0

    def __call__(self, payload: bytes) -> None:
        self.count += 1
        if self.count % PAUSE_EVERY == 0:
            time.sleep(self.seconds)
        self.put(payload)
