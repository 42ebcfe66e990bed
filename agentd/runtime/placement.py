"""Where the launcher's children run on this machine: how they link (a peer mesh up to
MESH_LIMIT processes, above it a sparse mesh along the graph's edges, `sparse_links`) and
on which CPUs (`launch --placement`).

- `split`: every agent's lockstep thread on one half of the CPUs, every other thread of
  every child (Zenoh's runtime threads, the asyncio control plane, the observer) on the
  other half. On 2 cores: the lockstep threads share CPU 1, the rest CPU 0.
- `spread`: each child on one CPU, round robin, all its threads together.
- `none`: the kernel places every thread.
- `auto` (default): `split` when this host starts at most MESH_LIMIT processes (its
  children form a peer mesh) and has 2 CPUs or more; `none` above that.
Under `split` with few agents per lockstep CPU the stage publishers are also express
(EXPRESS_AGENTS_PER_CPU below).

Measured on 2 cores (BENCHMARKS.md, "fourth pass"), paper case 1, exact: `split` ran the
lockstep 1.3-1.4x as fast as `none` with ~25 % less CPU per agent-stage (the Python threads
and Zenoh's threads stop evicting each other's caches; each half runs the same code for
every process), `spread` like `none`; a 16-agent ring with chords 1.15-1.25x; at 64 agents
(clients of a router) no gain, hence `none` there. Pinning changes no arithmetic: results
are bit-identical under every placement. Zenoh's acceptor and network runtimes are handed
over to its rx workers (HANDOVER_RUNTIME below) unless the user sets ZENOH_RUNTIME, which
is then passed through to the children as it is. AGENTD_PIN_CPUS=0 turns all pinning off.

Measured, not used (BENCHMARKS.md, section 8): handing Zenoh's rx/acc/net work to one app
worker thread (ONE_WORKER below) raised the lockstep rate by ~30 %, but a peer that stops
reading (an observer under SIGSTOP, tests/test_failures.py) then blocks that one thread,
the process stops sending keep-alives, and its neighbours drop it after the lease (2 of 5
runs failed; 0 of 3 with Zenoh's default threads). Robustness first.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Sequence

# Above this many local processes the children do not form a full mesh of peers (n - 1
# links each) but a sparse mesh along the graph (`sparse_links`): one hop per message, no
# router on the path (BENCHMARKS.md, "Decisions").
MESH_LIMIT = 16
PLACEMENTS = ("auto", "split", "spread", "none")
# Under split with at most this many agents per lockstep CPU, the agents' stage publishers
# are express (each put written to the socket by the lockstep thread itself, no hand-over
# to Zenoh's tx thread on the other CPUs); with more, batched is as fast or faster
# (BENCHMARKS.md, "Decisions").
EXPRESS_AGENTS_PER_CPU = 4
EXPRESS_ENV = "AGENTD_EXPRESS_STAGES"
CPU_ENV = "AGENTD_CPU"             # spread: the CPU a child pins itself to
SPLIT_ENV = "AGENTD_CPU_SPLIT"     # split: "<other CPUs>/<lockstep CPUs>", e.g. "0/1"
PIN_ENV = "AGENTD_PIN_CPUS"
# Zenoh's runtime threads in every child (ZENOH_RUNTIME, unless the user sets it): Zenoh's
# acceptor and network tasks run on its two rx workers instead of a thread each, 4 Zenoh
# threads per process instead of 6 (faster on the floor: BENCHMARKS.md, "Decisions").
# Nothing that can block runs on those workers: every handler is a ring channel, and the
# puts that may wait (towards a stopped peer) are made by agentd's own threads.
RUNTIME_ENV = "ZENOH_RUNTIME"
HANDOVER_RUNTIME = "(net: (handover: rx), acc: (handover: rx))"
# Measured, not used (see above): one Zenoh worker thread doing rx, acc and net.
ONE_WORKER = ("(rx: (handover: app), net: (handover: app), acc: (handover: app), "
              "app: (worker_threads: 1))")


def resolve(placement: str, processes: int, mesh_limit: int, realtime: bool = False) -> str:
    """The placement `auto` stands for on this host (others unchanged). A realtime run's
    drivers all wake at each tick: on one half of the CPUs they queue behind each other
    (tools/realtime_scaling.py: p99 lateness 1.6 ms for 4 agents on 2 cores, against 0.9 ms
    with the kernel placing them), so `auto` is `none` there."""
    if placement != "auto":
        return placement
    if realtime:
        return "none"
    return "split" if processes <= mesh_limit and len(_cpus()) > 1 else "none"


def split_halves(cpus: list[int]) -> tuple[list[int], list[int]]:
    """(CPUs for everything but the lockstep, CPUs for the lockstep threads)."""
    half = len(cpus) // 2
    return cpus[:half], cpus[half:]


def child_environment(index: int, placement: str, role: str, agents: int
                      ) -> dict[str, str]:
    """Environment entries for the launcher's `index`-th child (`role`: agent/observer;
    `agents`: how many agents this host starts)."""
    cpus = _cpus()
    if len(cpus) < 2 or os.environ.get(PIN_ENV, "1") == "0":
        return {}
    if placement == "spread":
        return {CPU_ENV: str(cpus[index % len(cpus)])}
    if placement == "split":
        rest, lockstep = split_halves(cpus)
        env = {SPLIT_ENV: f"{_text(rest)}/{_text(lockstep if role == 'agent' else rest)}"}
        if express_for(agents, len(lockstep)):
            env[EXPRESS_ENV] = "1"
        return env
    return {}


def runtime_environment() -> dict[str, str]:
    """ZENOH_RUNTIME for a child: the user's, if set, else HANDOVER_RUNTIME."""
    return {RUNTIME_ENV: os.environ.get(RUNTIME_ENV, HANDOVER_RUNTIME)}


def express_for(agents: int, lockstep_cpus: int) -> bool:
    """Whether split placement makes the agents' stage publishers express."""
    return agents <= EXPRESS_AGENTS_PER_CPU * lockstep_cpus


def express_stages() -> bool:
    """In an agent: publish stage values express (set by the launcher under split)."""
    return os.environ.get(EXPRESS_ENV) == "1"


def pin_self() -> None:
    """In a child, before any thread starts: keep to the CPUs the launcher chose (threads
    started later inherit them)."""
    spread = os.environ.get(CPU_ENV)
    if spread is not None:
        _pin(_parse(spread))
    _pin(_split_half(0))


def pin_lockstep_thread() -> None:
    """In the lockstep thread, first thing: move this thread alone (Linux affinity is per
    thread) to the lockstep CPUs under `split`."""
    _pin(_split_half(1))


def _split_half(k: int) -> set[int]:
    """Under split, the CPUs of SPLIT_ENV's half `k` (0: the rest, 1: the lockstep)."""
    halves = os.environ.get(SPLIT_ENV, "").split("/", 1)
    return _parse(halves[k]) if len(halves) == 2 else set()


def _pin(cpus: set[int]) -> None:
    if not cpus:
        return
    try:
        os.sched_setaffinity(0, cpus)      # 0: the calling thread
    except OSError:
        pass                               # not ours (cgroup changed): run anywhere


def _parse(text: str) -> set[int]:
    return {int(c) for c in text.split(",") if c.isdigit()}


def _text(cpus: list[int]) -> str:
    return ",".join(str(c) for c in cpus)


def _cpus() -> list[int]:
    return sorted(os.sched_getaffinity(0))


def sparse_links(ids: Sequence[str], edges: Iterable[tuple[str, str]]) -> list[list[int]]:
    """The sparse mesh: for the agent started k-th (`ids` in start order), the indices of
    the agents it connects to, each graph neighbour (sender or listener, `edges` as
    (source, listener)) started before it. Every edge is then one link, made by its later
    end, and only agents that exchange values are linked: no gossip, no router between
    them (the observer links to every agent)."""
    index = {a: k for k, a in enumerate(ids)}
    linked: list[set[int]] = [set() for _ in ids]
    for source, listener in edges:
        if source in index and listener in index and source != listener:
            early, late = sorted((index[source], index[listener]))
            linked[late].add(early)
    return [sorted(s) for s in linked]
