"""The floor: a ring of N Zenoh Python processes that only exchange small msgpack messages in
lockstep (no mathematics, no recording), with agentd's session settings.

    python tools/floor.py --agents 4 --rounds 20000 [--mode queue|asyncio|fifo]

Process i listens to process i-1 only. Each round every process publishes {round, x} and
waits for its neighbour's message of the same round. Prints one JSON line: agent-stage
exchanges per second and CPU microseconds per agent-stage.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import queue
import resource
import subprocess
import sys
import time

import msgpack
import os

import zenoh

EXPRESS = os.environ.get("FLOOR_EXPRESS", "1") == "1"

sys.path.insert(0, __file__.rsplit("/tools/", 1)[0])
from agentd.launcher import free_loopback_endpoint  # noqa: E402
from agentd.zconfig import NetworkOptions, open_session  # noqa: E402


def key(run: str, i: int) -> str:
    return f"floor/{run}/{i}"


def ready_key(run: str, i: int) -> str:
    return f"floor/{run}/ready/{i}"


def wait_ready(session: zenoh.Session, run: str, n: int, timeout: float = 30.0) -> None:
    seen: set[str] = set()
    sub = session.liveliness().declare_subscriber(f"floor/{run}/ready/*",
                                                  lambda s: seen.add(str(s.key_expr)),
                                                  history=True)
    deadline = time.monotonic() + timeout
    while len(seen) < n:
        if time.monotonic() > deadline:
            raise SystemExit(f"floor: only {len(seen)}/{n} ready")
        time.sleep(0.002)
    sub.undeclare()


def member(run: str, i: int, n: int, rounds: int, connect: str, mode: str) -> None:
    session = open_session(NetworkOptions(connect=(connect,)))
    pub = session.declare_publisher(key(run, i), express=EXPRESS,
                                    congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE)
    left = (i - 1) % n
    pending: dict[int, float] = {}
    if mode == "fifo":
        sub = session.declare_subscriber(key(run, left), zenoh.handlers.FifoChannel(1 << 16))
    elif mode == "queue":
        inbox: queue.SimpleQueue = queue.SimpleQueue()
        sub = session.declare_subscriber(key(run, left),
                                         lambda s: inbox.put(s.payload.to_bytes()))
    else:
        loop = asyncio.new_event_loop()
        state: dict = {"fut": None}

        def deliver(payload: bytes) -> None:
            m = msgpack.unpackb(payload)
            pending[m["r"]] = m["x"]
            fut = state["fut"]
            if fut is not None and not fut.done() and m["r"] in pending:
                fut.set_result(None)

        sub = session.declare_subscriber(
            key(run, left), lambda s: loop.call_soon_threadsafe(deliver, s.payload.to_bytes()))
    token = session.liveliness().declare_token(ready_key(run, i))
    wait_ready(session, run, n)

    def receive_blocking(r: int) -> float:
        while r not in pending:
            raw = sub.recv().payload.to_bytes() if mode == "fifo" else inbox.get(timeout=30)
            m = msgpack.unpackb(raw)
            pending[m["r"]] = m["x"]
        return pending.pop(r)

    async def run_async() -> None:
        for r in range(rounds):
            pub.put(msgpack.packb({"r": r, "x": 1.0}))
            while r not in pending:
                state["fut"] = loop.create_future()
                await state["fut"]
            pending.pop(r)

    cpu0, t0 = time.process_time(), time.perf_counter()
    if mode == "asyncio":
        loop.run_until_complete(run_async())
    elif os.environ.get("FLOOR_THREAD") == "1":
        import threading

        def body() -> None:
            for r in range(rounds):
                pub.put(msgpack.packb({"r": r, "x": 1.0}))
                receive_blocking(r)
        th = threading.Thread(target=body)
        th.start()
        th.join()
    else:
        for r in range(rounds):
            pub.put(msgpack.packb({"r": r, "x": 1.0}))
            receive_blocking(r)
    wall, cpu = time.perf_counter() - t0, time.process_time() - cpu0
    time.sleep(0.2)   # let the right neighbour take our last message
    token.undeclare()
    sub.undeclare()
    pub.undeclare()
    session.close()
    print(json.dumps({"wall_s": wall, "cpu_s": cpu,
                      "rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))


def ring(n: int, rounds: int, mode: str) -> dict:
    run = f"{time.time_ns()}"
    endpoint = free_loopback_endpoint()
    hub = open_session(NetworkOptions(listen=(endpoint,)))
    procs = [subprocess.Popen([sys.executable, __file__, "--member", str(i), "--agents", str(n),
                               "--rounds", str(rounds), "--run", run, "--connect", endpoint,
                               "--mode", mode], stdout=subprocess.PIPE, text=True)
             for i in range(n)]
    results = [json.loads(p.communicate()[0]) for p in procs]
    hub.close()
    wall = max(r["wall_s"] for r in results)
    cpu = sum(r["cpu_s"] for r in results)
    return {"mode": mode, "agents": n, "rounds": rounds, "wall_s": wall,
            "agent_stages_per_s": n * rounds / wall, "cpu_us_per_agent_stage":
            1e6 * cpu / (n * rounds), "rss_mb": max(r["rss_mb"] for r in results)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--agents", type=int, default=4)
    p.add_argument("--rounds", type=int, default=20000)
    p.add_argument("--mode", choices=["queue", "asyncio", "fifo"], default="queue")
    p.add_argument("--member", type=int)
    p.add_argument("--run")
    p.add_argument("--connect")
    a = p.parse_args()
    if a.member is not None:
        member(a.run, a.member, a.agents, a.rounds, a.connect, a.mode)
    else:
        print(json.dumps(ring(a.agents, a.rounds, a.mode)))


if __name__ == "__main__":
    main()
