"""Exact runs across a slow link: the lockstep against the window exchange, paper case 1.

    python tools/latency.py                 # 3-5 minutes on a 2-core machine
    python tools/latency.py --quick --json latency.json

Two launchers on this machine play two hosts (agents 1, 2 and 3, 4), joined hub to hub on
loopback through tools/delay_relay.py, which delays every chunk by the one-way delay in each
direction (this kernel has no `tc netem`). For each delay: the lockstep, then the window
exchange with W = 10, 50, 200 steps, back to back (a pair per window size, repeated), each
checked bit-identical to the reference solver's final states. Then the same pairs on one
launcher without the relay (one machine). Reported per run: wall time per step of the
slowest agent, messages per agent per step, iterations per window. Also tools/bench.py's
"latency" section.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from agentd.core.reference import simulate
from agentd.formats.topology import load, with_overrides

ROOT = Path(__file__).resolve().parent.parent
CASE1 = ROOT / "topologies" / "psillakis-first-order.toml"
RELAY = ROOT / "tools" / "delay_relay.py"
DELAYS_MS = (0.0, 0.25, 1.0, 5.0)
WINDOWS = (10, 50, 200)
DEFAULT_WINDOW = 50            # agentd.core.window.DEFAULT_WINDOW


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def exchange_args(window: int | None) -> list[str]:
    return [] if window is None else ["--exchange", "window", "--window", str(window)]


def summary(agents: dict, steps: int, reference: dict, window: int | None) -> dict:
    run_s = max(a["run_s"] for a in agents.values())
    out = {"window": window, "run_s": run_s, "ms_per_step": 1e3 * run_s / steps,
           "exact": all(a["state"] == reference[i] for i, a in agents.items())}
    if window is None:
        out["messages_per_step"] = 4 + 1 / steps       # one per RK4 stage, and t_end's
        out["iterations_per_window"] = None
    else:
        w = [a["window"] for a in agents.values()]
        out["messages_per_step"] = statistics.mean(x["messages"] for x in w) / steps
        out["iterations_per_window"] = statistics.mean(x["iterations_mean"] for x in w)
        out["iterations_max"] = max(x["iterations_max"] for x in w)
    return out


def split_launch(tmp: Path, delay_ms: float, window: int | None, t_end: float,
                 reference: dict) -> dict:
    """Case 1 on two launchers joined through the delay relay; the run's figures."""
    hub, relay_port = free_port(), free_port()
    path = tmp / "split.toml"
    path.write_text(CASE1.read_text() + f"""
[hosts.alpha]
agents = ["1", "2"]
listen = "tls/127.0.0.1:{hub}"

[hosts.beta]
agents = ["3", "4"]
""")
    relay = subprocess.Popen([sys.executable, str(RELAY), "--listen", f"127.0.0.1:{relay_port}",
                              "--to", f"127.0.0.1:{hub}", "--delay", str(delay_ms),
                              "--jitter", "0"], stdout=subprocess.PIPE, text=True)
    try:
        if relay.stdout.readline().strip() != "ready":
            raise RuntimeError("the delay relay did not start")
        run_id = f"latency-{os.getpid()}-{hub}"
        sides = []
        for host, extra in (("alpha", ["--agents", "1,2", "--listen", f"tcp/127.0.0.1:{hub}",
                                       "--insecure"]),
                            ("beta", ["--agents", "3,4", "--connect",
                                      f"tcp/127.0.0.1:{relay_port}"])):
            out = tmp / f"{host}.json"
            out.unlink(missing_ok=True)
            sides.append((out, subprocess.Popen(
                [sys.executable, "-m", "agentd", "launch", str(path), "--quiet", "--json",
                 str(out), "--t-end", str(t_end), "--run-id", run_id, "--start-timeout",
                 "120", *exchange_args(window), *extra],
                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)))
        agents = {}
        for out, proc in sides:
            _, err = proc.communicate(timeout=1800)
            if proc.returncode not in (0, 1):
                raise RuntimeError(f"split run (delay {delay_ms} ms, window {window}) "
                                   f"failed: {err[-2000:]}")
            agents.update(json.loads(out.read_text())["agents"])
    finally:
        relay.kill()
        relay.wait()
    steps = round(t_end / load(CASE1).settings.dt)
    return {"delay_ms": delay_ms, **summary(agents, steps, reference, window)}


def one_launch(tmp: Path, window: int | None, t_end: float, reference: dict) -> dict:
    out = tmp / "one.json"
    proc = subprocess.run([sys.executable, "-m", "agentd", "launch", str(CASE1), "--quiet",
                           "--json", str(out), "--force", "--t-end", str(t_end),
                           *exchange_args(window)],
                          capture_output=True, text=True, timeout=1800)
    if proc.returncode not in (0, 1):
        raise RuntimeError(f"one-launcher run (window {window}) failed: {proc.stderr[-2000:]}")
    steps = round(t_end / load(CASE1).settings.dt)
    return summary(json.loads(out.read_text())["agents"], steps, reference, window)


def measure(quick: bool = False, log=print) -> dict:
    """The section: per delay, `pairs` rounds of (lockstep, W = 10, 50, 200) back to back;
    3 rounds at 0 and 1 ms (the verdicts' delays), 1 elsewhere (1 everywhere with quick)."""
    t_end = 10.0
    reference = simulate(with_overrides(load(CASE1), t_end=t_end)).final_state
    result: dict = {"t_end": t_end, "steps": round(t_end / load(CASE1).settings.dt),
                    "relay": [], "one_launcher": []}
    with tempfile.TemporaryDirectory() as tmpdir:
        tmp = Path(tmpdir)
        for delay in DELAYS_MS:
            rounds = 1 if quick or delay not in (0.0, 1.0) else 3
            for k in range(rounds):
                for window in (None, *WINDOWS):
                    run = split_launch(tmp, delay, window, t_end, reference)
                    run["round"] = k
                    result["relay"].append(run)
                    log(f"  relay {delay:g} ms, {'lockstep' if window is None else f'W = {window}'}"
                        f": {run['ms_per_step']:.2f} ms/step, exact {run['exact']}")
        for k in range(1 if quick else 3):
            for window in (None, 10, DEFAULT_WINDOW):
                run = one_launch(tmp, window, t_end, reference)
                run["round"] = k
                result["one_launcher"].append(run)
                log(f"  one launcher, {'lockstep' if window is None else f'W = {window}'}: "
                    f"{run['ms_per_step']:.2f} ms/step, exact {run['exact']}")
    return result


def speedups(runs: list[dict], window: int, delay: float | None = None) -> list[float]:
    """Lockstep time / window time, per round (a back-to-back pair each)."""
    out = []
    rounds = {r["round"] for r in runs}
    for k in sorted(rounds):
        same = [r for r in runs if r["round"] == k and (delay is None or r["delay_ms"] == delay)]
        lock = [r for r in same if r["window"] is None]
        win = [r for r in same if r["window"] == window]
        if lock and win:
            out.append(lock[0]["ms_per_step"] / win[0]["ms_per_step"])
    return out


def table(result: dict) -> list[str]:
    """Markdown: per delay and exchange, ms per step, messages per step, iterations."""
    lines = ["| one-way delay | exchange | ms per step | speed-up | messages per agent-step "
             "| iterations per window (max) | bit-identical |", "|---|---|---|---|---|---|---|"]
    groups = [(f"{d:g} ms (relay)", [r for r in result["relay"] if r["delay_ms"] == d], d)
              for d in sorted({r["delay_ms"] for r in result["relay"]})]
    groups.append(("one launcher", result["one_launcher"], None))
    for label, runs, _ in groups:
        lock = statistics.median(r["ms_per_step"] for r in runs if r["window"] is None)
        for window in (None, *WINDOWS):
            mine = [r for r in runs if r["window"] == window]
            if not mine:
                continue
            ms = statistics.median(r["ms_per_step"] for r in mine)
            its = ("-" if window is None else
                   f"{statistics.median(r['iterations_per_window'] for r in mine):.1f} "
                   f"({max(r['iterations_max'] for r in mine)})")
            lines.append(f"| {label} | {'lockstep' if window is None else f'window, W = {window}'}"
                         f" | {ms:.2f} | {lock / ms:.1f}x | "
                         f"{statistics.median(r['messages_per_step'] for r in mine):.3f} | "
                         f"{its} | {all(r['exact'] for r in mine)} |")
    return lines


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="one round per delay")
    p.add_argument("--json", help="write the results here")
    a = p.parse_args()
    result = measure(a.quick)
    print("\n".join(table(result)))
    if a.json:
        Path(a.json).write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
