"""Network impairments in logical time, for sampled (execution = "realtime") runs: what
happens to the sample an in-neighbour sends at tick k, as a pure function of (seed, edge,
tick). The receiver evaluates it, so a distributed run and its simulated twin draw the
same fates; nothing here has a clock or does I/O.

A sample stamped k over an edge with delay d (seconds, at least one period h), jitter J and
loss is lost with the link's loss probability, or else becomes usable at tick
k + ceil((d + J) / h), J = 0 without jitter, drawn from [0, width) (uniform) or with mean
width (exponential). Bursty loss is the Gilbert-Elliott chain: a good and a bad state, left
with probabilities p_enter (good -> bad) and p_leave (bad -> good) at each tick, losing
with `loss` in the good state and `burst_loss` in the bad one.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass

JITTERS = ("uniform", "exponential")
LOSS_MODELS = ("bernoulli", "gilbert-elliott")
_SCALE = 2.0 ** -53


@dataclass(frozen=True)
class LinkModel:
    """One directed edge's impairments (the topology's [network] table and its overrides)."""

    delay: float                     # seconds, >= one period
    jitter: float = 0.0              # seconds: the width (uniform) or the mean (exponential)
    jitter_kind: str = "uniform"
    loss: float = 0.0                # per sample (in the good state, for gilbert-elliott)
    loss_model: str = "bernoulli"
    p_enter: float = 0.0             # gilbert-elliott: good -> bad, per tick
    p_leave: float = 1.0             # gilbert-elliott: bad -> good, per tick
    burst_loss: float = 1.0          # gilbert-elliott: loss in the bad state


@dataclass(frozen=True)
class NetworkModel:
    """Every edge's impairments: a default and per-edge overrides, and the seed."""

    default: LinkModel
    edges: tuple[tuple[tuple[str, str], LinkModel], ...] = ()   # ((from, to), model)
    seed: int = 0

    def link(self, source: str, listener: str) -> LinkModel:
        return dict(self.edges).get((source, listener), self.default)


def uniforms(seed: int, source: str, listener: str, tick: int) -> tuple[float, float, float]:
    """Three independent uniforms in [0, 1) for the sample of `tick` on edge
    source -> listener: the same on every machine and in every process."""
    digest = hashlib.blake2b(f"{seed}\0{source}\0{listener}\0{tick}".encode(),
                             digest_size=24).digest()
    a, b, c = (int.from_bytes(digest[k:k + 8], "little") for k in (0, 8, 16))
    return (a >> 11) * _SCALE, (b >> 11) * _SCALE, (c >> 11) * _SCALE


def ticks_for(seconds: float, period: float) -> int:
    """ceil(seconds / period), where a whole number of periods given in decimal (0.05 s of
    0.01 s) counts as whole despite its binary rounding."""
    q = seconds / period
    nearest = round(q)
    return int(nearest) if abs(q - nearest) <= 1e-9 * max(1.0, abs(q)) else math.ceil(q)


@dataclass
class Link:
    """The fate of every sample on one edge, as its receiver sees it."""

    model: LinkModel
    seed: int
    source: str
    listener: str
    period: float
    _at: int = 0                     # the Gilbert-Elliott chain: its tick and state
    _bad: bool = False

    def __post_init__(self) -> None:
        self.base = ticks_for(self.model.delay, self.period)

    def usable_at(self, tick: int) -> int | None:
        """The tick at which the sample stamped `tick` becomes usable; None: lost."""
        m = self.model
        u_loss, u_jitter, _ = uniforms(self.seed, self.source, self.listener, tick)
        loss = m.loss
        if m.loss_model == "gilbert-elliott":
            loss = m.burst_loss if self._state(tick) else m.loss
        if u_loss < loss:
            return None
        if m.jitter <= 0.0:
            return tick + self.base
        extra = (u_jitter * m.jitter if m.jitter_kind == "uniform"
                 else -m.jitter * math.log1p(-u_jitter))
        return tick + ticks_for(m.delay + extra, self.period)

    def _state(self, tick: int) -> bool:
        """The Gilbert-Elliott state at `tick` (True: bad): the chain from tick 0 (good),
        each tick's transition drawn from that tick's third uniform. Asked in tick order
        it moves forward only (an earlier tick runs it again from 0: the same states)."""
        if tick < self._at:
            self._at, self._bad = 0, False
        m = self.model
        while self._at < tick:
            self._at += 1
            u = uniforms(self.seed, self.source, self.listener, self._at)[2]
            self._bad = u >= m.p_leave if self._bad else u < m.p_enter
        return self._bad
