"""How the launcher places its children on this machine: Zenoh's runtime threads, and
optionally a CPU each. Measured with tools/floor.py and tools/bench.py (BENCHMARKS.md, "The
floor per process configuration"): on 2 cores, one Zenoh worker thread per process with
rx/acc/net handed over to it raises both the floor's and agentd's rate by ~20-30 % and
lowers their CPU per agent-stage; pinning each process to one CPU helps the floor but slows
agentd (whose processes have more threads), so it is opt-in (`--pin-cpus`).

A user's own ZENOH_RUNTIME wins; AGENTD_PIN_CPUS=0 disables pinning even when asked for.
"""

from __future__ import annotations

import os

RUNTIME_ENV = "ZENOH_RUNTIME"
CPU_ENV = "AGENTD_CPU"                 # the CPU a child pins itself to, set by the launcher
PIN_ENV = "AGENTD_PIN_CPUS"
ONE_WORKER = ("(rx: (handover: app), net: (handover: app), acc: (handover: app), "
              "app: (worker_threads: 1), tx: (worker_threads: 1))")


def child_environment(index: int, pin: bool) -> dict[str, str]:
    """Environment entries for the launcher's `index`-th child."""
    env = {RUNTIME_ENV: os.environ.get(RUNTIME_ENV, ONE_WORKER)}
    cpus = sorted(os.sched_getaffinity(0))
    if pin and len(cpus) > 1 and os.environ.get(PIN_ENV, "1") != "0":
        env[CPU_ENV] = str(cpus[index % len(cpus)])
    return env


def pin_self() -> None:
    """In a child, before any thread starts: keep to the CPU the launcher chose."""
    cpu = os.environ.get(CPU_ENV)
    if cpu is None or not cpu.isdigit():
        return
    try:
        os.sched_setaffinity(0, {int(cpu)})
    except OSError:
        pass                            # that CPU is not ours (cgroup changed): run anywhere
