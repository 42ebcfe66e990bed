"""The realtime driver: one agent's sampled node (agentd.core.sampled) on the host's clock,
in its own thread, the lockstep driver's sibling (agentd.runtime.lockstep).

Tick k is due at t0 + k h (t0 the start time the launcher handed every agent, h the period
in seconds). At each tick the driver publishes its own sample stamped k, takes every sample
that has arrived from its in-neighbours (a sample that arrives after the tick it was usable
at is *late*: the node uses it from this tick on and counts it), steps the node (its law
once, the period integrated) and publishes its telemetry. It never waits for a neighbour.
Woken a period or more after a tick was due (the machine was busy, the step overran), it
skips the ticks it missed: the node holds u over them (no burst to catch up) and counts
them. Per tick it records the lateness of its wake and its compute time (`Deadlines`).

The clock and the sleep are parameters: tests drive a ticker with a fake clock.
"""

from __future__ import annotations

import math
import os
import threading
import time
from array import array
from collections.abc import Callable
from dataclasses import dataclass, field

from agentd.core.sampled import SampledNode
from agentd.formats import wire
from agentd.runtime.lifecycle import name_thread
from agentd.runtime.lockstep import WAKE
from agentd.runtime.placement import pin_lockstep_thread

SLICE_S = 0.05                 # the longest sleep between two looks at the stop flag
RT_PRIORITY = 10               # SCHED_FIFO priority of the driver thread, where allowed
DRAIN_MAX = 1024               # messages taken per in-neighbour per tick (its ring's size)


@dataclass
class Deadlines:
    """Per tick: how late the driver woke, and how long the tick's work took (seconds)."""

    lateness: array = field(default_factory=lambda: array("d"))
    compute: array = field(default_factory=lambda: array("d"))
    skipped: int = 0

    def report(self, period: float) -> dict:
        def q(values: array, p: float) -> float | None:
            if not values:
                return None
            ordered = sorted(values)
            return ordered[min(len(ordered) - 1, math.ceil(p * len(ordered)) - 1)]
        return {"ticks": len(self.lateness), "skipped": self.skipped, "period_s": period,
                "lateness_p50_s": q(self.lateness, 0.5), "lateness_p99_s": q(self.lateness, 0.99),
                "lateness_max_s": max(self.lateness, default=None),
                "compute_p50_s": q(self.compute, 0.5), "compute_p99_s": q(self.compute, 0.99),
                "compute_max_s": max(self.compute, default=None)}


class Ticker:
    """When tick k is due and what happened when the driver got there."""

    def __init__(self, t0: float, period: float, *,
                 clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        self.t0, self.period, self.clock, self.sleep = t0, period, clock, sleep

    def wait(self, k: int, stopping: Callable[[], bool]) -> tuple[float, int]:
        """Sleep until tick k is due; (lateness of the wake [s], ticks missed: 0 on time,
        n when woken n periods or more late)."""
        due = self.t0 + k * self.period
        now = self.clock()
        while now < due and not stopping():
            self.sleep(min(due - now, SLICE_S))
            now = self.clock()
        late = max(0.0, now - due)
        return late, int(late // self.period)


def realtime_priority() -> bool:
    """Run the calling thread at SCHED_FIFO priority RT_PRIORITY (Linux, root or
    CAP_SYS_NICE); False where not allowed. It sleeps most of each period, so it takes
    nothing from the rest of the machine, and its wakes are not delayed by busy threads."""
    try:
        os.sched_setscheduler(threading.get_native_id(), os.SCHED_FIFO,
                              os.sched_param(RT_PRIORITY))
    except (AttributeError, OSError):
        return False
    return True


class RealtimeDriver:
    def __init__(self, node: SampledNode, *, put: Callable[[bytes], None], rings: dict,
                 publish_batches: Callable[[], None], period: float,
                 clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        self.node, self.put, self.rings = node, put, rings
        self.publish_batches, self.period = publish_batches, period
        self.clock, self.sleep = clock, sleep
        self.deadlines = Deadlines()
        self.failure: BaseException | None = None   # set by the control plane: stop
        self.t0: float | None = None                 # set before run(): tick 0 is due then
        self.priority = False
        self.cpu = 0.0

    def run(self) -> None:
        """In the driver's thread: every tick to the last."""
        name_thread("realtime")
        pin_lockstep_thread()            # --placement split: beside the other drivers
        self.priority = realtime_priority()
        cpu0 = time.thread_time()
        try:
            self._drive()
        finally:
            self.cpu = time.thread_time() - cpu0

    def _drive(self) -> None:
        node, deadlines = self.node, self.deadlines
        ticker = Ticker(self.t0, self.period, clock=self.clock, sleep=self.sleep)
        encode, size = wire.stage_encoder(node.output_size), node.output_size
        me, clock = node.id, self.clock

        def stopping() -> bool:
            return self.failure is not None

        while not node.finished:
            late, missed = ticker.wait(node.tick, stopping)
            if self.failure is not None:
                raise self.failure
            node.tick_late = late                # recorded with the ticks it spans
            for _ in range(min(missed, node.final_tick - node.tick)):
                node.step(skip=True)             # held: the plant runs on, u unchanged
                deadlines.skipped += 1
            if missed:
                self.publish_batches()
                late -= missed * self.period
                node.tick_late = late
            start = clock()
            k, output = node.sample()
            self.put(encode(me, k, 0, *output))
            for j, ring in self.rings.items():
                for _ in range(DRAIN_MAX):      # bounded: a flood cannot hold the tick
                    sample = ring.try_recv()
                    if sample is None:
                        break
                    self._take(j, sample.payload.to_bytes(), k, size)
            node.step()
            self.publish_batches()
            deadlines.lateness.append(late)
            deadlines.compute.append(clock() - start)

    def _take(self, sender: str, payload: bytes, k: int, size: int) -> None:
        if payload == WAKE:                    # the control plane's, for the lockstep
            return
        try:
            value = wire.decode_stage(payload, sender, size)
        except wire.WireError as exc:
            self.node.dropped += 1
            reasons = self.node.drop_reasons
            reasons[exc.reason] = reasons.get(exc.reason, 0) + 1
            return
        self.node.receive(sender, value[0], value[2:], arrived_at=k)
