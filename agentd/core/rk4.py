"""Classical fixed-step fourth-order Runge-Kutta, split into stages.

The distributed agents exchange their stage values between stages, so the method is written
as `stage_input` / `combine` over plain lists of floats. Every runner calls these same
functions, so the arithmetic (and its rounding) is identical everywhere.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

# c_s of the Butcher tableau: stage s is evaluated at y + c_s * dt * k_{s-1}.
STAGE_OFFSETS = (0.0, 0.5, 0.5, 1.0)
STAGES = len(STAGE_OFFSETS)


def stage_input(y: Sequence[float], k_prev: Sequence[float] | None, stage: int,
                dt: float) -> list[float]:
    """The state at which stage `stage` (0..3) evaluates the derivative."""
    if stage == 0 or k_prev is None:
        return list(y)
    h = STAGE_OFFSETS[stage] * dt
    return [yi + h * ki for yi, ki in zip(y, k_prev, strict=True)]


def combine(y: Sequence[float], k: Sequence[Sequence[float]], dt: float) -> list[float]:
    """y_{n+1} = y_n + dt/6 (k1 + 2 k2 + 2 k3 + k4)."""
    k1, k2, k3, k4 = k
    h6 = dt / 6.0
    return [yi + h6 * (a + 2.0 * b + 2.0 * c + d)
            for yi, a, b, c, d in zip(y, k1, k2, k3, k4, strict=True)]


def step(f: Callable[[float, Sequence[float]], Sequence[float]], t: float,
         y: Sequence[float], dt: float) -> list[float]:
    """One RK4 step of y' = f(t, y), built from the same stage functions."""
    ks: list[Sequence[float]] = []
    for s in range(STAGES):
        ys = stage_input(y, ks[-1] if ks else None, s, dt)
        ks.append(f(t + STAGE_OFFSETS[s] * dt, ys))
    return combine(y, ks, dt)
