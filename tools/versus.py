"""This work tree against an earlier commit, back to back on one machine: the lockstep rate of
one run through the launcher, the two alternating (ABBA...) so that a machine whose speed
drifts during the measurement does not favour either.

    python tools/versus.py 4df0ce7 [--reps 6] [--t-end 40] [--topology FILE]
                           [--this-args "ARGS"] [-- ARGS...]

The earlier commit is checked out in a temporary git worktree (removed at the end) and run
with this interpreter (PYTHONPATH points at its tree). ARGS after `--` go to both launches
(e.g. `--coupling hold`; both versions must know them); `--this-args` go to this tree's
launches only (e.g. "--local-links tcp", an option the earlier commit does not have). Prints
one line per run, the medians and the median of the ratios of the runs made back to back;
exit 1 if a run fails. A topology given as an absolute path is used by both trees. Runs
stay on loopback like every agentd run.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from agentd.core.schedule import exchanges_per_run

ROOT = Path(__file__).resolve().parent.parent


def run(tree: Path, topology: str, t_end: str, args: list[str]) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run.json"
        proc = subprocess.run(
            [sys.executable, "-m", "agentd", "launch", str(tree / topology), "--quiet",
             "--json", str(out), "--t-end", t_end, *args],
            cwd=tmp, env={**os.environ, "PYTHONPATH": str(tree)}, capture_output=True,
            text=True, timeout=1800)
        if proc.returncode not in (0, 1) or not out.exists():
            raise SystemExit(f"versus: run in {tree} failed ({proc.returncode}):\n"
                             f"{proc.stderr[-2000:]}")
        data = json.loads(out.read_text())
    agents = data["agents"].values()
    # The run's coupling as it ran (older commits' JSON lacks it: then what was asked for).
    coupling = data.get("run", {}).get("coupling") or ("hold" if "hold" in args else "exact")
    stages = exchanges_per_run(data["summary"]["steps"], coupling)
    run_s = max(a["run_s"] for a in agents)
    return {"agent_stages_per_s": len(agents) * stages / run_s,
            "cpu_us_per_agent_stage": 1e6 * sum(a["run_cpu_s"] for a in agents)
            / (len(agents) * stages)}


def parse(argv: list[str]) -> argparse.Namespace:
    """The options, and in `args` whatever follows `--` (for both launches). argparse
    itself cannot take a second positional list after options that follow the commit."""
    both: list[str] = []
    if "--" in argv:
        k = argv.index("--")
        argv, both = argv[:k], argv[k + 1:]
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                epilog="after --: arguments for both launches")
    p.add_argument("commit")
    p.add_argument("--reps", type=int, default=6)
    p.add_argument("--t-end", default="40")
    p.add_argument("--topology", default="topologies/psillakis-first-order.toml")
    p.add_argument("--this-args", default="", help="arguments for this tree's launches only")
    a = p.parse_args(argv)
    a.args = both
    return a


def main() -> None:
    a = parse(sys.argv[1:])
    with tempfile.TemporaryDirectory(prefix="agentd-versus-") as tmp:
        old = Path(tmp) / "old"
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(old),
                        a.commit], check=True, capture_output=True)
        try:
            trees = {"old": old, "new": ROOT}
            extra = {"old": [], "new": a.this_args.split()}
            got: dict[str, list[dict]] = {"old": [], "new": []}
            for k in range(a.reps):
                order = ("old", "new") if k % 4 in (0, 3) else ("new", "old")
                for name in order:
                    r = run(trees[name], a.topology, a.t_end, a.args + extra[name])
                    got[name].append(r)
                    print(f"{name} {r['agent_stages_per_s']:.4g} agent-stages/s "
                          f"{r['cpu_us_per_agent_stage']:.0f} us CPU per agent-stage",
                          flush=True)
        finally:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force",
                            str(old)], capture_output=True)
    med = {n: statistics.median(r["agent_stages_per_s"] for r in rs) for n, rs in got.items()}
    cpu = {n: statistics.median(r["cpu_us_per_agent_stage"] for r in rs)
           for n, rs in got.items()}
    for n in ("old", "new"):
        print(f"{n}: median {med[n]:.4g} agent-stages/s, {cpu[n]:.0f} us CPU per agent-stage")
    pairs = [n["agent_stages_per_s"] / o["agent_stages_per_s"]
             for n, o in zip(got["new"], got["old"], strict=True)]
    print(f"new/old: {med['new'] / med['old']:.3f} ({a.commit} -> work tree, {a.reps} each); "
          f"median of back-to-back ratios {statistics.median(pairs):.3f}")


if __name__ == "__main__":
    main()
