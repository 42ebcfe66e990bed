"""How the launcher places its children on this machine: optionally one CPU each
(`--pin-cpus`, round robin). Zenoh's runtime threads stay Zenoh's own unless the user sets
ZENOH_RUNTIME (passed through to the children).

Measured with tools/floor.py and tools/bench.py (BENCHMARKS.md, section 8) on 2 cores:
- Handing Zenoh's rx/acc/net work to one app worker thread (ONE_WORKER below) raised
  agentd's lockstep rate by ~30 % on paper case 1, but it is not used: a peer that stops
  reading (an observer under SIGSTOP, tests/test_failures.py) then blocks that one thread,
  the process stops sending keep-alives, and its neighbours drop it after the lease (2 of 5
  runs failed; 0 of 3 with Zenoh's default threads). Robustness first.
- Pinning each process to one CPU helps the floor but slows agentd (whose processes have
  more threads), so it is opt-in.
AGENTD_PIN_CPUS=0 disables pinning even when asked for.
"""

from __future__ import annotations

import os

CPU_ENV = "AGENTD_CPU"                 # the CPU a child pins itself to, set by the launcher
PIN_ENV = "AGENTD_PIN_CPUS"
# Measured, not used (see above): one Zenoh worker thread doing rx, acc and net.
ONE_WORKER = ("(rx: (handover: app), net: (handover: app), acc: (handover: app), "
              "app: (worker_threads: 1))")


def child_environment(index: int, pin: bool) -> dict[str, str]:
    """Environment entries for the launcher's `index`-th child."""
    cpus = sorted(os.sched_getaffinity(0))
    if pin and len(cpus) > 1 and os.environ.get(PIN_ENV, "1") != "0":
        return {CPU_ENV: str(cpus[index % len(cpus)])}
    return {}


def pin_self() -> None:
    """In a child, before any thread starts: keep to the CPU the launcher chose."""
    cpu = os.environ.get(CPU_ENV)
    if cpu is None or not cpu.isdigit():
        return
    try:
        os.sched_setaffinity(0, {int(cpu)})
    except OSError:
        pass                            # that CPU is not ours (cgroup changed): run anywhere
