"""CPU by thread of every process a command starts, over a window of its run (Linux /proc).

    python tools/cpu_by_thread.py [--after S] [--for S] [--json] -- COMMAND...

e.g. `python tools/cpu_by_thread.py --after 3 --for 6 -- agentd launch
topologies/psillakis-first-order.toml`: starts COMMAND, samples the CPU time (user +
system) of every thread of it and of its descendants at --after seconds and again --for
seconds later (the window must end before the command does: a process that ends inside it
is not fully counted, and this is said), and prints the difference as a share of one CPU, summed by
process role
(`agent`, `observer`, `launch`, `zygote`, or the program's name) and thread name (Zenoh's
`rx`/`tx`/`net`/`acc`/`app` runtimes, `python3` for Python's threads). The command then
runs to its end; its output is discarded. This is the profile behind BENCHMARKS.md's
"where an agent-stage's CPU goes".
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import re
import subprocess
import sys
import time

TICK = os.sysconf("SC_CLK_TCK")


def descendants(root: int) -> list[int]:
    children: dict[int, list[int]] = collections.defaultdict(list)
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                stat = open(f"/proc/{entry}/stat").read()
            except OSError:
                continue
            children[int(stat.rsplit(")", 1)[1].split()[1])].append(int(entry))
    found, todo = [], [root]
    while todo:
        pid = todo.pop()
        found.append(pid)
        todo += children.get(pid, [])
    return found


def role(pid: int) -> str:
    argv = open(f"/proc/{pid}/cmdline", "rb").read().rstrip(b"\0").split(b"\0")
    words = [a.decode(errors="replace") for a in argv]
    for name in ("agent", "observer", "launch"):
        if name in words:
            return name
    if any("zygote" in w for w in words):
        return "zygote"
    return os.path.basename(words[0]) if words and words[0] else "?"


def sample(root: int, roles: dict[int, str]
           ) -> tuple[dict[tuple[int, str, int, str], float], set[int]]:
    """CPU seconds per (pid, role, tid, thread name), and the pids that have exited (not yet
    reaped). `roles` remembers each pid's role: an exited process has no command line."""
    out, exited = {}, set()
    for pid in descendants(root):
        try:
            if open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[0] == "Z":
                exited.add(pid)
            who = roles.setdefault(pid, role(pid))
            for tid in os.listdir(f"/proc/{pid}/task"):
                stat = open(f"/proc/{pid}/task/{tid}/stat").read()
                name = re.sub(r"-\d+$", "", stat[stat.index("(") + 1:stat.rindex(")")])
                fields = stat.rsplit(")", 1)[1].split()
                out[(pid, who, int(tid), name)] = (int(fields[11]) + int(fields[12])) / TICK
        except (OSError, ValueError):
            continue
    return out, exited


def profile(command: list[str], after: float, span: float) -> dict:
    proc = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    roles: dict[int, str] = {}
    try:
        time.sleep(after)
        (first, _), t0 = sample(proc.pid, roles), time.monotonic()
        time.sleep(span)
        (second, exited), elapsed = sample(proc.pid, roles), time.monotonic() - t0
        proc.wait()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    shares: dict[str, float] = collections.defaultdict(float)
    for key, cpu in second.items():
        shares[f"{key[1]} {key[3]}"] += (cpu - first.get(key, 0.0)) / elapsed
    # Ended inside the window: gone (its CPU since the first sample is lost) or exited and
    # not yet reaped (counted, but it did not run the whole window).
    ended = len(({k[0] for k in first} - {k[0] for k in second}) | exited)
    return {"seconds": elapsed, "cpu_share": dict(sorted(shares.items(), key=lambda kv: -kv[1])),
            "total": sum(shares.values()), "ended": ended, "exit": proc.returncode}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--after", type=float, default=3.0, help="start sampling after S s")
    p.add_argument("--for", dest="span", type=float, default=5.0, help="sample for S s")
    p.add_argument("--json", action="store_true")
    p.add_argument("command", nargs=argparse.REMAINDER)
    a = p.parse_args()
    command = a.command[1:] if a.command[:1] == ["--"] else a.command
    if not command:
        p.error("no command")
    result = profile(command, a.after, a.span)
    if a.json:
        print(json.dumps(result))
        return
    for name, share in result["cpu_share"].items():
        if share >= 0.001:
            print(f"{name:<28} {100 * share:6.1f} % of a CPU")
    print(f"{'total':<28} {100 * result['total']:6.1f} % of a CPU over "
          f"{result['seconds']:.1f} s")
    if result["ended"]:
        print(f"{result['ended']} process(es) ended inside the window: the figures above "
              "miss some of their CPU (end the window before the command ends)")


if __name__ == "__main__":
    sys.exit(main())
