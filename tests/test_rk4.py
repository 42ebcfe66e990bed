import itertools
import math

from agentd.core import rk4


def solve(dt: float, t_end: float = 2.0) -> float:
    # y' = -2 t y^2, y(0) = 1  ->  y(t) = 1 / (1 + t^2)
    y, t = [1.0], 0.0
    for _ in range(round(t_end / dt)):
        y = rk4.step(lambda t, y: [-2.0 * t * y[0] ** 2], t, y, dt)
        t += dt
    return abs(y[0] - 1.0 / (1.0 + t_end ** 2))


def test_rk4_is_fourth_order():
    errors = [solve(dt) for dt in (0.1, 0.05, 0.025, 0.0125)]
    orders = [math.log2(a / b) for a, b in itertools.pairwise(errors)]
    assert all(3.8 < p < 4.2 for p in orders), orders


def test_stage_functions_match_the_butcher_tableau():
    y, k = [1.0, 2.0], [10.0, 20.0]
    assert rk4.stage_input(y, None, 0, 0.1) == y
    assert rk4.stage_input(y, k, 1, 0.1) == [1.5, 3.0]
    assert rk4.stage_input(y, k, 3, 0.1) == [2.0, 4.0]
    assert rk4.combine([0.0], [[6.0], [6.0], [6.0], [6.0]], 1.0) == [6.0]
