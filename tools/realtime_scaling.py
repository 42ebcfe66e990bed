"""How many realtime agents this machine keeps on time: paper-law agents (ring with chords,
tools' generated topologies) as agent processes at a 10 ms period for a few seconds, N
doubling until the p99 lateness of the agents' wakes passes a tenth of the period.

    python tools/realtime_scaling.py [--period 0.01] [--seconds 5] [--max-agents 64]
        [--placement auto|split|spread|none] [--json]

Prints, per N, the p99 and max wake lateness over all agents (ms), the ticks missed and
the p99 compute time of a tick; then the largest N whose p99 lateness stayed under
period / 10 (README, "Real time, delay and loss").
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

from agentd.core.generate import ring_with_chords
from agentd.formats.topology import to_toml


def measure(n: int, period: float, seconds: float, work: Path, placement: str) -> dict:
    data = ring_with_chords(n, t_end=seconds, seed=1)
    data["run"].update(execution="realtime", period=period, dt=period)
    data["network"] = {"delay": period}
    path = work / f"ring{n}.toml"
    path.write_text(to_toml(data))
    out = work / f"ring{n}.json"
    done = subprocess.run([sys.executable, "-m", "agentd", "launch", str(path), "--quiet",
                           "--json", str(out), "--placement", placement],
                          capture_output=True, text=True)
    if not out.exists():
        return {"agents": n, "error": done.stderr.strip().splitlines()[-1:]}
    agents = json.loads(out.read_text())["agents"].values()
    rt = [a["realtime"] for a in agents]
    return {"agents": n,
            "lateness_p99_ms": 1e3 * max(r["lateness_p99_s"] for r in rt),
            "lateness_max_ms": 1e3 * max(r["lateness_max_s"] for r in rt),
            "missed": sum(r["skipped"] for r in rt),
            "compute_p99_ms": 1e3 * max(r["compute_p99_s"] for r in rt),
            "fifo": all(r["fifo_priority"] for r in rt)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--period", type=float, default=0.01)
    p.add_argument("--seconds", type=float, default=5.0)
    p.add_argument("--max-agents", type=int, default=64)
    p.add_argument("--placement", default="auto", help="launch --placement (default auto)")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    rows, best = [], None
    with tempfile.TemporaryDirectory() as work:
        n = 4
        while n <= args.max_agents:
            row = measure(n, args.period, args.seconds, Path(work), args.placement)
            rows.append(row)
            if "error" in row or row["lateness_p99_ms"] >= 1e3 * args.period / 10:
                break
            best = n
            n *= 2
    if args.json:
        print(json.dumps({"period_s": args.period, "rows": rows, "largest_on_time": best}))
        return 0
    for r in rows:
        print(r)
    print(f"largest N with p99 lateness < {1e3 * args.period / 10:g} ms: {best}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
