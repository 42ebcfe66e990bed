"""The lockstep's Python per point, with warm caches and with the caches evicted between
points, as they are in a run (BENCHMARKS.md, thirteenth pass: why the same code costs
2-12x as much in a loaded process as in isolation).

    python tools/cold_cache.py [--points 2000] [--reps 3] [--evict-mb 0 2 8] [--json]

One agent of paper case 1 (agent 1, two in-neighbours) is driven in memory, no Zenoh: per
point its outgoing value is encoded, one record per in-neighbour is decoded and delivered,
and the point is evaluated (`AgentNode.outgoing/deliver/missing/advance`, the lockstep
thread's Python in `agentd.runtime.agent`). Between two points the tool touches M MB of
other memory (it copies M/2 MB into another M/2 MB), as the other processes sharing a CPU
do between two points of one agent (at N = 4 under `--placement split`, three other
lockstep threads run between them); only the point itself is timed. Parts: the wire codec
alone, the integrator alone (law, plant, RK4 stage), the node with values already decoded,
the whole point. Each figure is the best of --reps runs (the least disturbed), in
microseconds per point.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from agentd.core.node import StageValue, build_node
from agentd.core.rk4 import STAGES
from agentd.formats import wire
from agentd.formats.topology import load

ROOT = Path(__file__).resolve().parent.parent
PAPER_CASE_1 = ROOT / "topologies" / "psillakis-first-order.toml"
AGENT = "1"
PARTS = ("codec", "integrator", "node", "point")


def _evictor(mb: int):
    """A function that moves `mb` MB through the caches (memcpy of mb/2 MB into another
    mb/2 MB: every line of both is touched), or None for 0."""
    if mb <= 0:
        return None
    half = mb * 1024 * 1024 // 2
    source, target = bytes(half), bytearray(half)

    def evict() -> None:
        target[:] = source
    return evict


def per_point(part: str, evict_mb: int, points: int) -> float:
    """Microseconds per point of `part`, `evict_mb` MB touched between points."""
    topo = load(PAPER_CASE_1)
    node = build_node(topo, AGENT)
    nbrs = node.neighbours
    records = {j: [wire.encode_stage(j, *divmod(t, STAGES), 0.1) for t in range(points + 1)]
               for j in nbrs}                           # case 1: the output is (x,)
    values = [StageValue(*divmod(t, STAGES), 0.1) for t in range(points + 1)]
    outgoing, deliver, missing, advance = node.outgoing, node.deliver, node.missing, node.advance
    encode, decode = wire.stage_encoder(1), wire.decode_stage
    integ = node.integrator
    received = [StageValue(0, 0, 0.1)] * len(nbrs)
    evict = _evictor(evict_mb)
    clock, spent = time.perf_counter, 0.0
    for k in range(points):
        if evict is not None:
            evict()
        t0 = clock()
        if part == "point":
            value = outgoing()
            if value is not None:
                encode(AGENT, *value)
            for j in nbrs:
                deliver(j, decode(records[j][k], j, 1))
            missing()
            advance()
        elif part == "node":
            outgoing()
            for j in nbrs:
                deliver(j, values[k])
            missing()
            advance()
        elif part == "codec":
            for j in nbrs:
                decode(records[j][k], j, 1)
            encode(AGENT, *divmod(k, STAGES), 0.1)
        elif part == "integrator":
            integ.stage_output()
            integ.advance(received)
        else:
            raise ValueError(f"unknown part {part!r}")
        spent += clock() - t0
    return 1e6 * spent / points


def measure(evict_mb: list[int], points: int = 2000, reps: int = 3) -> dict:
    """{part: {str(mb): best us per point}}; sizes alternate within each repetition."""
    best: dict[str, dict[str, float]] = {p: {} for p in PARTS}
    for _ in range(reps):
        for part in PARTS:
            for mb in evict_mb:
                us = per_point(part, mb, points)
                key = str(mb)
                best[part][key] = min(best[part].get(key, us), us)
    return {"agent": AGENT, "points": points, "reps": reps, "evict_mb": evict_mb,
            "us_per_point": best}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--points", type=int, default=2000)
    p.add_argument("--reps", type=int, default=3)
    p.add_argument("--evict-mb", type=int, nargs="+", default=[0, 2, 8])
    p.add_argument("--json", action="store_true")
    a = p.parse_args()
    if a.points < 1 or a.reps < 1 or any(mb < 0 for mb in a.evict_mb):
        p.error("--points and --reps must be >= 1, --evict-mb >= 0")
    result = measure(a.evict_mb, a.points, a.reps)
    if a.json:
        print(json.dumps(result))
        return
    print(f"us per point (best of {a.reps}), MB touched between points: "
          + " ".join(map(str, a.evict_mb)))
    for part, row in result["us_per_point"].items():
        print(f"{part:<11}" + "".join(f"{row[str(mb)]:9.2f}" for mb in a.evict_mb))


if __name__ == "__main__":
    main()
