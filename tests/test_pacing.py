"""--pace: the lockstep held to a wall-clock schedule (agentd.runtime.pacing), and a paced
run that takes its schedule's time and computes the same values."""

from __future__ import annotations

import pytest

from agentd.core.reference import simulate
from agentd.formats.topology import load, with_overrides
from agentd.runtime.pacing import LATE_S, Pacer

from conftest import FIRST, in_process, launch


class FakeClock:
    def __init__(self) -> None:
        self.now, self.slept = 100.0, []

    def __call__(self) -> float:
        return self.now

    def sleep(self, s: float) -> None:
        self.slept.append(s)
        self.now += s


def test_each_step_starts_on_its_schedule_and_a_little_lateness_is_caught_up():
    clock = FakeClock()
    pacer = Pacer(0.01, 0.5, clock=clock, sleep=clock.sleep)       # 20 ms per step
    pacer.wait_for(7)                                              # anchors at (100, 7)
    assert clock.slept == []
    pacer.wait_for(8)
    assert clock.now == pytest.approx(100.02)
    clock.now += 0.031                                             # late by 11 ms: jitter
    pacer.wait_for(9)
    pacer.wait_for(10)                                             # due at 100.06
    assert clock.now == pytest.approx(100.06) and pacer.reanchored == 0


def test_a_stall_starts_a_new_schedule_instead_of_a_burst():
    clock = FakeClock()
    pacer = Pacer(0.001, 1.0, clock=clock, sleep=clock.sleep)      # 1 ms per step
    for step in range(5):
        pacer.wait_for(step)
    clock.now += 2 * LATE_S                                        # a neighbour's restart
    pacer.wait_for(5)
    assert pacer.reanchored == 1 and pacer.anchor == (clock.now, 5)
    start = clock.now
    pacer.wait_for(6)
    assert clock.now == pytest.approx(start + 0.001)               # one step, not zero


def test_a_long_wait_is_sliced_and_ends_when_the_run_stops():
    clock = FakeClock()
    pacer = Pacer(5.0, 1.0, clock=clock, sleep=clock.sleep)        # 5 s per step
    pacer.wait_for(0)
    pacer.wait_for(1, stopping=lambda: len(clock.slept) >= 3)
    assert clock.slept == [pytest.approx(0.1)] * 3


@pytest.mark.process
def test_a_paced_run_takes_its_schedule_and_equals_the_unpaced_mathematics(tmp_path):
    topo = with_overrides(load(FIRST), t_end=2.0)
    result, data = launch(FIRST, tmp_path, "--t-end", "2", "--pace", "1")
    assert result.returncode == 1, result.stderr            # 2 s: no consensus yet
    reference = simulate(topo)
    for agent_id, agent in data["agents"].items():
        assert agent["state"] == reference.final_state[agent_id]
        assert agent["run_s"] >= 2.0 - 0.01, agent          # 200 steps of 10 ms (step 0 free)


def test_a_pace_or_a_stall_timeout_that_cannot_work_is_refused_before_anything_starts():
    result = in_process("launch", FIRST, "--pace", "0.0005")
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == [
        f"error: {FIRST}: --pace: one step (dt = 0.01 s) would take 20 s of wall time, more "
        "than 10 s (a third of the stall timeout, 30 s)"]
    shorter = in_process("launch", FIRST, "--pace", "0.002", "--stall-timeout", "6")
    assert shorter.returncode == 2
    assert shorter.stderr.strip().splitlines() == [
        f"error: {FIRST}: --pace: one step (dt = 0.01 s) would take 5 s of wall time, more "
        "than 2 s (a third of the stall timeout, 6 s)"]
    too_short = in_process("launch", FIRST, "--stall-timeout", "0.5")
    assert too_short.returncode == 2
    assert "--stall-timeout: must be in [1, 86400] s, got 0.5" in too_short.stderr
