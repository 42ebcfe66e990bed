"""The lockstep schedule of a run, defined once for every runner.

A run of n_steps RK4 steps is a sequence of points, one per RK4 stage, numbered by their tag
`step * STAGES + stage`, plus one final point at t_end (tag n_steps * STAGES) that evaluates
the law for the last sample's signals without integrating. At an exchange point every agent
publishes its stage output (x_i, v_i at the stage input) and uses its in-neighbours' values
of the same tag; between exchanges ("hold") the last received values are held. The sample of
step n is taken at its stage 0 (t_n = n dt, state y_n).
"""

from __future__ import annotations

from typing import NamedTuple

from agentd.core.rk4 import STAGES

# Which RK4 stages exchange neighbour values, per coupling mode. "exact": every stage (the
# coupled ODE integrated exactly as one system); "hold": stage 0 only, neighbours' values held
# constant within the step (zero-order hold, a digital controller sampling once per period).
EXCHANGES: dict[str, tuple[bool, ...]] = {
    "exact": (True,) * STAGES,
    "hold": (True,) + (False,) * (STAGES - 1),
}


class Point(NamedTuple):
    step: int
    stage: int
    exchange: bool    # publish own stage output, use the in-neighbours' of this tag
    integrate: bool   # False only at the final point: signals at t_end, state unchanged
    sample: bool      # the step's sample (t_n, y_n, signals) is taken here


def tag_of(step: int, stage: int) -> int:
    return step * STAGES + stage


def final_tag(n_steps: int) -> int:
    return n_steps * STAGES


def point(tag: int, n_steps: int, coupling: str) -> Point:
    """The point with this tag (0 <= tag <= final_tag(n_steps))."""
    step, stage = divmod(tag, STAGES)
    if step == n_steps:
        return Point(step, 0, True, False, True)
    return Point(step, stage, EXCHANGES[coupling][stage], True, stage == 0)


def exchanges_per_run(n_steps: int, coupling: str) -> int:
    """Stage values one agent publishes in a whole run."""
    return n_steps * sum(EXCHANGES[coupling]) + 1


def exchanges_among(first: int, count: int, n_steps: int, coupling: str) -> int:
    """Exchange points among the `count` tags from `first` on (up to the final point): how
    many stage values a sender's window holds for them once the sender is past them."""
    last = min(first + count, final_tag(n_steps) + 1)
    return sum(point(tag, n_steps, coupling).exchange for tag in range(max(first, 0), last))
