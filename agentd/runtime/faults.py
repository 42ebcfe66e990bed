"""Fault injection for tests only (`--test-drop-fraction`, `--test-publish-pause`): a lossy
or slow link inside an agent process, so that its recovery is exercised over real Zenoh.
Nothing here runs unless a test asks for it."""

from __future__ import annotations

import time
from collections.abc import Callable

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
