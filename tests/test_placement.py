"""CPU placement of the launcher's children (`launch --placement`): which CPUs each thread
of a real agent process may run on, as the kernel reports it, and that no placement changes
a bit of the results."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from agentd.core.reference import simulate
from agentd.formats.topology import load, with_overrides
from agentd.runtime import placement

from conftest import FIRST, launch, processes

TWO_CPUS = pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2,
                              reason="placement needs 2 CPUs or more")


def test_auto_is_split_for_a_peer_mesh_and_none_above_it(monkeypatch):
    monkeypatch.setattr(placement, "_cpus", lambda: [0, 1])
    assert placement.resolve("auto", 5, 16) == "split"
    assert placement.resolve("auto", 16, 16) == "split"
    assert placement.resolve("auto", 17, 16) == "none"
    assert placement.resolve("spread", 64, 16) == "spread"
    assert placement.resolve("auto", 5, 16, realtime=True) == "none"   # drivers wake at once
    assert placement.resolve("split", 5, 16, realtime=True) == "split"
    monkeypatch.setattr(placement, "_cpus", lambda: [3])
    assert placement.resolve("auto", 4, 16) == "none"       # one CPU: nothing to split


def test_the_sparse_mesh_links_every_edge_once_from_its_later_end():
    ids = ["a", "b", "c", "d", "e"]
    # a ring a->b->c->d->a, a pair in both directions (a<->b), a chord, a self-loop, and an
    # edge to an agent started on another host (not in ids): e has no neighbour here
    edges = [("a", "b"), ("b", "c"), ("c", "d"), ("d", "a"), ("b", "a"), ("a", "c"),
             ("c", "c"), ("e", "x")]
    links = placement.sparse_links(ids, edges)
    assert links == [[], [0], [0, 1], [0, 2], []]
    made = sorted((ids[j], ids[k]) for k, before in enumerate(links) for j in before)
    assert made == [("a", "b"), ("a", "c"), ("a", "d"), ("b", "c"), ("c", "d")]


def test_child_environments(monkeypatch):
    monkeypatch.setattr(placement, "_cpus", lambda: [0, 1, 2, 5])
    monkeypatch.delenv(placement.PIN_ENV, raising=False)
    assert placement.split_halves([0, 1]) == ([0], [1])
    assert placement.split_halves([0, 1, 2]) == ([0], [1, 2])
    split, express = placement.SPLIT_ENV, placement.EXPRESS_ENV
    env = placement.child_environment
    assert env(0, "split", "agent", 16) == {split: "0,1/2,5"}
    assert env(0, "split", "observer", 16) == {split: "0,1/0,1"}
    # Few agents per lockstep CPU (2 here): express stage publishers too.
    assert env(0, "split", "agent", 8) == {split: "0,1/2,5", express: "1"}
    assert env(5, "spread", "agent", 4) == {placement.CPU_ENV: "1"}
    assert env(0, "none", "agent", 4) == {}
    monkeypatch.setenv(placement.PIN_ENV, "0")              # the user's off switch
    assert env(0, "split", "agent", 4) == {}


def _threads(pid: int) -> dict[str, set[str]]:
    """Thread name -> the CPU lists its threads may run on (Cpus_allowed_list)."""
    out: dict[str, set[str]] = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            name = (task / "comm").read_text().strip()
            status = (task / "status").read_text()
        except OSError:
            continue                      # a thread that ended meanwhile
        cpus = next(line.split()[1] for line in status.splitlines()
                    if line.startswith("Cpus_allowed_list"))
        out.setdefault(name, set()).add(cpus)
    return out


def test_children_get_the_handover_runtime_unless_the_user_sets_zenoh_runtime(monkeypatch):
    monkeypatch.delenv(placement.RUNTIME_ENV, raising=False)
    assert placement.runtime_environment() == {"ZENOH_RUNTIME": placement.HANDOVER_RUNTIME}
    monkeypatch.setenv(placement.RUNTIME_ENV, "(rx: (worker_threads: 1))")
    assert placement.runtime_environment() == {"ZENOH_RUNTIME": "(rx: (worker_threads: 1))"}


@TWO_CPUS
@pytest.mark.process
@pytest.mark.parametrize("mode", ["split", "none"])
def test_split_puts_the_lockstep_thread_alone_on_its_half(tmp_path, mode):
    cpus = sorted(os.sched_getaffinity(0))
    rest, lockstep = (",".join(map(str, c)) for c in placement.split_halves(cpus))
    run_id = f"placement-{mode}-{os.getpid()}"
    proc = subprocess.Popen([sys.executable, "-m", "agentd", "launch", str(FIRST),
                             "--t-end", "60", "--run-id", run_id, "--quiet",
                             "--placement", mode, "--run-dir", str(tmp_path / "run")],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            env={k: v for k, v in os.environ.items()
                                 if k != placement.RUNTIME_ENV})
    try:
        seen: dict[str, set[str]] = {}
        deadline = time.monotonic() + 60
        while "lockstep" not in seen and time.monotonic() < deadline:
            agents = processes(run_id, proc.pid)
            seen = _threads(agents[0]) if agents else {}
            time.sleep(0.05)
        assert "lockstep" in seen, seen
        assert any(name.startswith("rx") for name in seen), seen       # Zenoh's threads
        # its acceptor and network runtimes handed over to rx (placement.HANDOVER_RUNTIME;
        # the launcher's own session, with Zenoh's defaults, has acc-0 and net-0)
        assert not any(name.startswith(("acc-", "net-")) for name in seen), seen
        everything = {c for lists in seen.values() for c in lists}
        if mode == "split":
            assert seen["lockstep"] == {_as_list(lockstep)}
            others = {c for name, lists in seen.items() if name != "lockstep" for c in lists}
            assert others == {_as_list(rest)}
        else:
            assert len(everything) == 1 and everything != {_as_list(rest)}
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=60)
    assert "Traceback" not in err


def _as_list(cpus: str) -> str:
    """'0,1,2' as the kernel writes it ('0-2')."""
    ids = [int(c) for c in cpus.split(",")]
    if len(ids) > 1 and ids == list(range(ids[0], ids[-1] + 1)):
        return f"{ids[0]}-{ids[-1]}"
    return cpus


@pytest.mark.process
def test_every_placement_gives_the_reference_bits(tmp_path):
    topo = with_overrides(load(FIRST), t_end=3.0)
    want = {a.id: simulate(topo).final_state[a.id] for a in topo.agents}
    for mode in ("split", "spread", "none"):
        (tmp_path / mode).mkdir()
        result, data = launch(FIRST, tmp_path / mode, "--t-end", "3", "--placement", mode)
        assert result.returncode == 1, result.stderr          # not at consensus at t = 3
        assert {a: data["agents"][a]["state"] for a in data["agents"]} == want, mode
