"""The floor: a ring of N Zenoh Python processes that only exchange agentd's stage records in
lockstep (no mathematics, no recording), with agentd's session settings and codec.

    python tools/floor.py --agents 4 --rounds 20000
        [--recv fifo|ring|ring-poll|queue|asyncio|direct] [--express | --no-express]
        [--lowlatency] [--runtime RON|one-worker|zenoh] [--placement auto|split|spread|none]
        [--links unix|tcp] [--hub-routed | --sparse] [--graph TOPOLOGY.toml]

Process i listens to process i-1 only (or, with `--graph`, to its agent's in-neighbours in a
topology file: agentd's subscriptions without agentd). In every round each process
publishes a stage record (agentd.formats.wire, step = round) and waits for its
neighbours' records of the same round.
Prints one JSON line: agent-stage exchanges per second (from the last member past its start
to the last one done, as tools/bench.py times agentd) and CPU microseconds per agent-stage
(all threads of the ring's processes).
Receive mechanisms: `fifo` (Zenoh FIFO channel, blocking recv), `ring` (Zenoh ring channel,
blocking recv: what agentd uses), `ring-poll` (ring channel, try_recv in a loop), `queue`
(Python callback into a SimpleQueue), `asyncio` (callback + call_soon_threadsafe), `direct`
(the whole round in a callback on Zenoh's receive thread, `indirect=False`: no handoff to a
Python thread; the publish happens on Zenoh's thread).
Process configurations (issue #12's levers): publisher `--express`/`--no-express`
(default: as agentd's stage publisher, placement.py), Zenoh's low-latency
transport (`--lowlatency`), Zenoh's runtime threads (`--runtime`, the ZENOH_RUNTIME value;
by default agentd's, placement.HANDOVER_RUNTIME),
CPU placement (`--placement`, as agentd's: by default `split` up to MESH_LIMIT members, the
rounds' thread on one half of the CPUs and Zenoh's threads on the other; `spread`: one CPU
per member; `none`), loopback TCP links instead of Unix sockets
(`--links tcp`; agentd's local links are Unix sockets), and how the members link: a peer
mesh that meets at a hub by gossip (default; agentd up to MESH_LIMIT), `--sparse` (a link
per edge of the graph, no gossip, no hub: agentd above MESH_LIMIT) or `--hub-routed`
(clients of one router).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import queue
import resource
import shutil
import subprocess
import sys
import tempfile
import threading
import time

import zenoh

from agentd.formats import wire
from agentd.runtime.launcher import free_loopback_endpoint
from agentd.runtime.placement import (
    EXPRESS_ENV,
    MESH_LIMIT,
    ONE_WORKER,
    PLACEMENTS,
    RUNTIME_ENV,
    child_environment,
    pin_lockstep_thread,
    pin_self,
    resolve,
    runtime_environment,
    sparse_links,
)
from agentd.runtime.zenoh_config import NetworkOptions, open_session


def wait_for_members(session: zenoh.Session, run: str, n: int, timeout: float = 60.0,
                     only: set[int] | None = None) -> None:
    """Until every member's ready token is seen (`only`: these members', the sparse mesh's
    neighbours: a peer there sees no others)."""
    tokens = session.liveliness().declare_subscriber(
        f"floor/{run}/ready/*", zenoh.handlers.FifoChannel(1024), history=True)
    seen: set[str] = set()
    want = {f"floor/{run}/ready/{k}" for k in (range(n) if only is None else only)}
    deadline = time.monotonic() + timeout
    while not want <= seen:
        sample = tokens.try_recv()
        if sample is None:
            if time.monotonic() > deadline:
                raise SystemExit(f"floor: only {len(seen)}/{n} members present")
            time.sleep(0.001)
        else:
            seen.add(str(sample.key_expr))
    tokens.undeclare()


def member(run: str, i: int, n: int, rounds: int, connect: str, recv: str,
           opts: argparse.Namespace) -> dict:
    pin_self()                 # agentd's placement, from the environment ring() set
    socket = f"unixsock-stream/{opts.unix_dir}/m{{}}.sock"
    listen = (socket.format(i),) if opts.unix_dir and not opts.hub_routed else ()
    ids, edges = graph_edges(n, opts.graph)   # the topology file is read once per member
    neighbours = None
    if opts.sparse:            # agentd above MESH_LIMIT: a link per edge, no hub, no gossip
        linked = sparse_links(ids, edges)
        net = NetworkOptions(connect=tuple(socket.format(j) for j in linked[i]),
                             listen=listen, gossip=False, tuning=tuning(opts))
        neighbours = {k for k, before in enumerate(linked) if i in before} | set(linked[i])
    else:
        net = NetworkOptions(connect=(connect,), listen=listen, tuning=tuning(opts),
                             mode="client" if opts.hub_routed else "peer")
    session = open_session(net)
    me, senders = in_neighbours(i, ids, edges)
    pub = session.declare_publisher(f"floor/{run}/{me}", express=opts.express,
                                    congestion_control=zenoh.CongestionControl.BLOCK)
    sender = senders[0]
    left = f"floor/{run}/{sender}"
    pending: set[int] = set()
    loop = asyncio.new_event_loop()
    wake: dict[str, asyncio.Future | None] = {"future": None}
    inbox: queue.SimpleQueue = queue.SimpleQueue()

    def deliver(payload: bytes) -> None:          # asyncio mode, on the loop
        pending.add(wire.decode_stage(payload, sender, len(OUTPUT)).step)
        future = wake["future"]
        if future is not None and not future.done():
            future.set_result(None)

    if recv == "fifo":
        sub = session.declare_subscriber(left, zenoh.handlers.FifoChannel(1 << 14))
    elif recv in ("ring", "ring-poll"):
        sub = session.declare_subscriber(left, zenoh.handlers.RingChannel(1 << 10))
    elif recv == "direct":
        sub = session.declare_subscriber(
            left, zenoh.handlers.Callback(lambda s: on_zenoh_thread(s.payload.to_bytes()),
                                          indirect=False))
    elif recv == "queue":
        sub = session.declare_subscriber(left, lambda s: inbox.put(s.payload.to_bytes()))
    else:
        sub = session.declare_subscriber(
            left, lambda s: loop.call_soon_threadsafe(deliver, s.payload.to_bytes()))
    # The other in-neighbours (--graph), each on its own ring, as agentd's subscriptions.
    lanes = [(sender, sub, pending)] + [
        (j, session.declare_subscriber(f"floor/{run}/{j}",
                                       zenoh.handlers.RingChannel(1 << 10)), set())
        for j in senders[1:]]
    direct = {"next": 0, "lock": threading.Lock(), "done": threading.Event()}

    def on_zenoh_thread(raw: bytes) -> None:      # direct mode: the round on Zenoh's thread
        with direct["lock"]:
            pending.add(wire.decode_stage(raw, sender, len(OUTPUT)).step)
            while direct["next"] in pending and not direct["done"].is_set():
                pending.discard(direct["next"])
                direct["next"] += 1
                if direct["next"] == rounds:
                    direct["done"].set()
                else:
                    pub.put(wire.encode_stage(me, direct["next"], 0, *OUTPUT))

    token = session.liveliness().declare_token(f"floor/{run}/ready/{i}")
    wait_for_members(session, run, n, only=neighbours)

    received = [0]              # records decoded by the blocking receivers

    def blocking() -> None:
        for r in range(rounds):
            pub.put(wire.encode_stage(me, r, 0, *OUTPUT))
            for j, lane, seen in lanes:          # block on the first lane still missing r
                while r not in seen:
                    if recv == "ring-poll":
                        sample = lane.try_recv()
                        if sample is None:
                            continue
                        raw = sample.payload.to_bytes()
                    else:
                        raw = lane.recv().payload.to_bytes() if recv != "queue" \
                            else inbox.get()
                    seen.add(wire.decode_stage(raw, j, len(OUTPUT)).step)
                    received[0] += 1
                seen.discard(r)

    async def with_asyncio() -> None:
        for r in range(rounds):
            pub.put(wire.encode_stage(me, r, 0, *OUTPUT))
            while r not in pending:
                wake["future"] = loop.create_future()
                await wake["future"]
            pending.discard(r)

    pin_lockstep_thread()      # split: the rounds' thread onto the lockstep CPUs
    cpu0, started = time.process_time(), time.monotonic()
    if recv == "asyncio":
        loop.run_until_complete(with_asyncio())
    elif recv == "direct":
        pub.put(wire.encode_stage(me, 0, 0, *OUTPUT))
        direct["done"].wait()
    else:
        blocking()
    cpu, ended = time.process_time() - cpu0, time.monotonic()
    time.sleep(0.2)   # the right neighbour still needs our last message
    token.undeclare()
    for _, lane, _ in lanes[1:]:
        lane.undeclare()
    sub.undeclare()
    pub.undeclare()
    session.close()
    return {"cpu_s": cpu, "received": received[0], "started": started, "ended": ended,
            "rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def in_neighbours(i: int, ids: list[str], edges: list[tuple[str, str]]
                  ) -> tuple[str, list[str]]:
    """Member i's name and the members it listens to, in the order of `ids` (as
    agentd's Graph.in_neighbours orders them)."""
    me = ids[i]
    order = {name: k for k, name in enumerate(ids)}
    return me, sorted((s for s, listener in edges if listener == me), key=order.__getitem__)


def graph_edges(n: int, graph: str | None) -> tuple[list[str], list[tuple[str, str]]]:
    """The members' names in order and the (sender, listener) pairs: the ring, or the
    topology file's edges."""
    if graph is None:
        return [str(k) for k in range(n)], [(str((k - 1) % n), str(k)) for k in range(n)]
    from agentd.formats.topology import load
    topo = load(graph)
    return [a.id for a in topo.agents], [(e.source, e.listener) for e in topo.graph.edges]


# Zenoh's low-latency transport (it needs QoS off), as NetworkOptions.tuning.
OUTPUT = (1.0,)        # the stage value of a paper case 1 agent: its output (x,)
LOWLATENCY = json.dumps({"transport/unicast/lowlatency": True,
                         "transport/unicast/qos/enabled": False})


def tuning(opts: argparse.Namespace) -> str | None:
    return LOWLATENCY if opts.lowlatency else None


def ring(n: int, rounds: int, recv: str = "ring", opts: argparse.Namespace | None = None
         ) -> dict:
    """Run the floor once; figures over all members (opts: the command line's levers;
    with opts.graph, the topology file's agents and in-neighbours instead of a ring of n)."""
    opts = opts or parser().parse_args([])
    if opts.graph is not None:                # the file's agents, whatever n says
        if recv not in ("ring", "fifo", "ring-poll"):
            raise SystemExit("floor: --graph takes --recv ring, fifo or ring-poll")
        from agentd.formats.topology import TopologyError, load
        try:
            n = len(load(opts.graph).agents)
        except (OSError, TopologyError) as exc:   # one line per problem, exit 2
            print(f"floor: --graph: {exc}", file=sys.stderr)
            raise SystemExit(2) from None
    opts.placement = resolve(opts.placement, n, MESH_LIMIT)
    placed = [child_environment(i, opts.placement, "agent", n) for i in range(n)]
    if opts.express is None:                  # as the launcher would set it for agents
        opts.express = EXPRESS_ENV in placed[0]
    run = f"{time.time_ns()}"
    private = tempfile.mkdtemp(prefix="agentd-floor-") if opts.links == "unix" else None
    endpoint = f"unixsock-stream/{private}/hub.sock" if private else free_loopback_endpoint()
    hub = open_session(NetworkOptions(listen=(endpoint,), tuning=tuning(opts),
                                      **({"mode": "router", "gossip": False}
                                         if opts.hub_routed else {})))
    flags = [*(["--express"] if opts.express else ["--no-express"]),
             *(["--lowlatency"] if opts.lowlatency else []),
             *(["--unix-dir", private] if private else []),
             *(["--hub-routed"] if opts.hub_routed else []),
             *(["--sparse"] if opts.sparse else []),
             *(["--graph", opts.graph] if opts.graph else [])]
    env = {**os.environ, **runtime_environment()}          # agentd's, as its launcher sets it
    if opts.runtime == "zenoh":
        env.pop(RUNTIME_ENV)                                # Zenoh's own threads
    elif opts.runtime:
        env[RUNTIME_ENV] = ONE_WORKER if opts.runtime == "one-worker" else opts.runtime
    procs: list[subprocess.Popen] = []
    try:
        procs += [subprocess.Popen(
            [sys.executable, __file__, "--member", str(i), "--agents", str(n), "--rounds",
             str(rounds), "--run", run, "--connect", endpoint, "--recv", recv, *flags],
            stdout=subprocess.PIPE, text=True, env={**env, **placed[i]}) for i in range(n)]
        results = _collect(procs, time.monotonic() + opts.timeout)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
        hub.close()
        if private:
            shutil.rmtree(private, ignore_errors=True)
    wall = lockstep_wall(results)
    cpu = sum(r["cpu_s"] for r in results)
    return {"recv": recv, "express": opts.express, "lowlatency": opts.lowlatency,
            "runtime": opts.runtime or "agentd", "placement": opts.placement,
            "links": opts.links, "hub_routed": opts.hub_routed, "sparse": opts.sparse,
            "graph": opts.graph, "agents": n, "rounds": rounds, "wall_s": wall,
            "received": sum(r["received"] for r in results),
            "agent_stages_per_s": n * rounds / wall,
            "cpu_us_per_agent_stage": 1e6 * cpu / (n * rounds),
            "rss_mb": max(r["rss_mb"] for r in results)}


def lockstep_wall(results: list[dict]) -> float:
    """From the last member past its start (its neighbours up) to the last one done, on
    the host's monotonic clock, as tools/bench.py times agentd. With --sparse a member
    waits for its neighbours only, so the first ones' own wall also counts the seconds
    until the whole ring is up (at N = 64 it halved the measured rate)."""
    return max(r["ended"] for r in results) - max(r["started"] for r in results)


def _collect(procs: list[subprocess.Popen], deadline: float) -> list[dict]:
    """Every member's result line, or SystemExit naming what went wrong (a ring that lost
    a member or wedged must not hang the harness)."""
    results = []
    for i, p in enumerate(procs):
        try:
            out = p.communicate(timeout=max(0.1, deadline - time.monotonic()))[0]
        except subprocess.TimeoutExpired:
            raise SystemExit(f"floor: member {i} did not finish in time (the ring wedged)")\
                from None
        try:
            results.append(json.loads(out))
        except ValueError:
            raise SystemExit(f"floor: member {i} failed (exit {p.returncode})") from None
    return results


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--agents", type=int, default=4)
    p.add_argument("--rounds", type=int, default=20000)
    p.add_argument("--recv", choices=["fifo", "ring", "ring-poll", "queue", "asyncio", "direct"],
                   default="ring")
    p.add_argument("--express", action=argparse.BooleanOptionalAction, default=None,
                   help="express publisher (default: as agentd's stage publisher, express "
                        "under the split placement with few members per CPU)")
    p.add_argument("--lowlatency", action="store_true")
    p.add_argument("--runtime", help="ZENOH_RUNTIME for the members (RON; 'one-worker'; "
                   "'zenoh': Zenoh's own threads; without: agentd's, placement.py)")
    links = p.add_mutually_exclusive_group()
    links.add_argument("--hub-routed", action="store_true",
                       help="members are clients of one router (agentd above MESH_LIMIT "
                            "until 2026-12-19, and with --local-links tcp)")
    links.add_argument("--sparse", action="store_true",
                       help="members are peers linked along the graph's edges only, no "
                            "gossip (agentd above MESH_LIMIT with Unix sockets)")
    p.add_argument("--placement", choices=PLACEMENTS, default="auto",
                   help="CPU placement of the members' threads, as agentd's --placement "
                        "(default auto: split up to MESH_LIMIT members, none above)")
    p.add_argument("--links", choices=["unix", "tcp"], default="unix",
                   help="Unix sockets in a private directory (as agentd) or loopback TCP")
    p.add_argument("--graph", help="listen as the agents of this topology file do (its "
                   "in-neighbours; --agents is taken from the file) instead of a ring")
    p.add_argument("--unix-dir", help=argparse.SUPPRESS)
    p.add_argument("--timeout", type=float, default=300.0,
                   help="seconds the whole ring may take (default 300)")
    p.add_argument("--member", type=int, help=argparse.SUPPRESS)
    p.add_argument("--run", help=argparse.SUPPRESS)
    p.add_argument("--connect", help=argparse.SUPPRESS)
    return p


def main() -> None:
    p = parser()
    a = p.parse_args()
    if a.sparse and a.links != "unix":
        p.error("--sparse links the members by their Unix sockets: not with --links tcp")
    if a.member is not None:
        print(json.dumps(member(a.run, a.member, a.agents, a.rounds, a.connect, a.recv, a)))
    else:
        print(json.dumps(ring(a.agents, a.rounds, a.recv, a)))


if __name__ == "__main__":
    main()
