"""Small fixed-order vector helpers on plain floats (same summation order in every runner)."""

from __future__ import annotations

from collections.abc import Sequence


def dot(a: Sequence[float], b: Sequence[float]) -> float:
    total = 0.0
    for ai, bi in zip(a, b, strict=True):
        total += ai * bi
    return total


def weighted_disagreement(own: float, weights: Sequence[float],
                          others: Sequence[float]) -> float:
    """sum_j a_ij (own - other_j), summed in the given neighbour order (xi_i of Remark 2)."""
    total = 0.0
    for a, other in zip(weights, others, strict=True):
        total += a * (own - other)
    return total
