"""agentd benchmarks, measured against a floor measured in the same run.

    python tools/bench.py            # 10-30 minutes on a 2-core machine
    python tools/bench.py --quick    # 3-8 minutes: 1 repetition, small sizes
    python tools/bench.py --full     # more graphs at N = 16, 64; the paper's cases 3 times
    python tools/bench.py --quick --json summary.json   # the JSON has a `targets` list

Writes the tables (Markdown) and the raw results (JSON) into --out-dir (default: a new
temporary directory, printed at the end); BENCHMARKS.md is rewritten only with
--update-benchmarks-md (its prose below the marker line is kept). Every figure is the
median of the repetitions, with min and max.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import cold_cache  # tools/cold_cache.py, beside this file
import latency  # tools/latency.py, beside this file

from agentd.core import reference, vectorised
from agentd.core.generate import random_strongly_connected, ring_with_chords
from agentd.formats import rrd
from agentd.formats.recording import signal_paths
from agentd.formats.topology import Limits, load, parse, to_toml, with_overrides
from agentd.runtime.placement import MESH_LIMIT

ROOT = Path(__file__).resolve().parent.parent
FLOOR = ROOT / "tools" / "floor.py"
PAPER = {1: ROOT / "topologies" / "psillakis-first-order.toml",
         2: ROOT / "topologies" / "psillakis-second-order.toml"}
COLD_MB, COLD_POINTS = [0, 2, 8], 1000     # tools/cold_cache.py: MB between points
MARKER = "<!-- generated tables end; text below is kept by tools/bench.py -->"


def stats(values: list[float]) -> dict:
    return {"median": statistics.median(values), "min": min(values), "max": max(values),
            "n": len(values)}


def fmt(s: dict, digits: int = 3) -> str:
    if s["n"] == 1:
        return f"{s['median']:.{digits}g} (1 rep)"
    return f"{s['median']:.{digits}g} [{s['min']:.{digits}g}, {s['max']:.{digits}g}]"


def repeat(reps: int, fn: Callable[[], dict]) -> list[dict]:
    return [fn() for _ in range(reps)]


# --- 1. the floor ---------------------------------------------------------------------

def floor(n: int, rounds: int, *levers: str) -> dict:
    """The floor with agentd's process configuration at this N (a peer mesh with the split
    placement up to MESH_LIMIT, the sparse mesh above), or with `levers` changed."""
    routed = ["--sparse"] if n > MESH_LIMIT and "--hub-routed" not in levers else []
    try:
        out = subprocess.run([sys.executable, str(FLOOR), "--agents", str(n), "--rounds",
                              str(rounds), "--timeout", "240", *routed, *levers],
                             capture_output=True, text=True, timeout=300)
    except subprocess.TimeoutExpired:
        return {"failed": ["floor.py did not return within 300 s"]}
    if out.returncode != 0:
        return {"failed": out.stderr.strip().splitlines()[-1:] or ["no output"]}
    return json.loads(out.stdout)


LEVERS = [("agentd's configuration (split placement, express stage publisher, Zenoh's "
           "acc and net handed over to its rx workers, ring channel, Unix sockets)", []),
          ("Zenoh's own runtime threads (acc and net each on their own thread)",
           ["--runtime", "zenoh"]),
          ("no CPU placement (the kernel places every thread; agentd: --placement none)",
           ["--placement", "none"]),
          ("one Zenoh worker thread for rx/acc/net (not used: see placement.py)",
           ["--runtime", "one-worker"]),
          ("each process pinned to one CPU (agentd: --placement spread)",
           ["--placement", "spread"]),
          ("stage publisher batched instead of express (agentd: express under split "
           "with up to 4 agents per lockstep CPU)", ["--no-express"]),
          ("FIFO channel instead of ring", ["--recv", "fifo"]),
          ("the round in a callback on Zenoh's receive thread (no handoff to Python's)",
           ["--recv", "direct", "--timeout", "60"]),
          ("receive by polling (try_recv loop)", ["--recv", "ring-poll"]),
          ("loopback TCP links instead of Unix sockets", ["--links", "tcp"]),
          ("clients of one router instead of a peer mesh", ["--hub-routed"]),
          ("Zenoh low-latency transport (QoS off)", ["--lowlatency"])]


def levers(reps: int, rounds: int) -> list[dict]:
    """The floor at N = 4 per process configuration (issue #12's levers)."""
    return [{"lever": name, "args": args,
             "reps": repeat(reps, lambda a=args: floor(4, rounds if "ring-poll" not in a
                                                       else rounds // 20, *a))}
            for name, args in LEVERS]


def mathematics(reps: int) -> dict:
    """Law + plant + RK4 stage per agent-stage, in isolation (no node, no I/O): traced into
    straight-line code (agentd), the laws as written with generated regressor functions
    (before the tracing), and with the closures those replaced (the issue's baseline).
    The three are measured in turn within each repetition, so a noisy phase hits all."""
    from agentd.core import expr
    from agentd.core.closed_loop import build_integrator

    def per_stage(traced: bool, closures: bool) -> float:
        original = expr._generated
        if closures:
            expr._generated = lambda texts, variables: None
        try:
            total, count = 0.0, 0
            for order in (1, 2):
                topo = load(PAPER[order])
                for a in topo.agents:
                    nbrs = topo.graph.in_neighbours(a.id)
                    integ = build_integrator(a, [w for _, w in nbrs], topo.settings.dt,
                                             traced)
                    xs, vs = [0.1 * k for k in range(len(nbrs))], [0.0] * len(nbrs)
                    t0 = time.perf_counter()
                    for _ in range(20000):
                        integ.stage_output()
                        integ.advance(xs, vs)
                    total += time.perf_counter() - t0
                    count += 20000
        finally:
            expr._generated = original
        return 1e6 * total / count
    out: dict = {"traced_us": [], "generated_us": [], "closures_us": []}
    for _ in range(reps):
        out["traced_us"].append(per_stage(True, False))
        out["generated_us"].append(per_stage(False, False))
        out["closures_us"].append(per_stage(False, True))
    return out


# --- 2. agentd through the launcher ---------------------------------------------------

def launch(path: Path, *args: str) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run.json"
        t0 = time.perf_counter()
        proc = subprocess.run([sys.executable, "-m", "agentd", "launch", str(path), "--quiet",
                               "--json", str(out), "--start-timeout", "120",
                               "--run-dir", str(Path(tmp) / "run"), *args],
                              capture_output=True, text=True, timeout=1800)
        wall = time.perf_counter() - t0
        if proc.returncode not in (0, 1):
            raise RuntimeError(f"launch {path} {args} failed ({proc.returncode}):\n"
                               f"{proc.stderr[-2000:]}")
        data = json.loads(out.read_text())
    agents = data["agents"].values()
    steps = data["summary"]["steps"]
    n = len(data["agents"])
    run_s = all_running_s(agents)
    coupling_stages = 4 if "hold" not in args else 1
    stages = steps * coupling_stages + 1
    return {"wall_s": wall, "run_s": run_s, "steps_per_s": steps / run_s,
            "agent_steps_per_s": n * steps / run_s,
            "agent_stages_per_s": n * stages / run_s,
            "cpu_us_per_agent_stage": 1e6 * sum(a["run_cpu_s"] for a in agents) / (n * stages),
            "lockstep_us_per_agent_stage": 1e6 * sum(a["lockstep_cpu_s"] for a in agents)
            / (n * stages),
            "rss_mb": max(a["rss_mb"] for a in agents), "startup_s": data["startup_s"],
            "reached": data["summary"]["reached"], "observer": data.get("observer"),
            "final": {i: a["state"] for i, a in data["agents"].items()}}


def paired(pairs: int, n: int, rounds: int, path: Path, *args: str,
           ring: Path | None = None) -> list[dict]:
    """The floor and agentd back to back, `pairs` times, alternating which goes first
    (ABBA): each pair's ratio compares two runs a few seconds apart, so a VM whose speed
    drifts between sections (by 2x here) cannot move the verdict. With `ring` (agentd on
    the floor's own graph, a ring of n) that run joins each pair too: its ratio separates
    agentd's own cost from the cost of the paper's graph (one more edge). A pair whose
    floor run failed is kept as {"failed": reason} (counted in the table, not in the
    ratio)."""
    out: list[dict] = []
    order = ("floor", "agentd") + (("ring",) if ring else ())
    for k in range(pairs):
        runs = {}
        for which in (order if k % 2 == 0 else order[::-1]):
            runs[which] = (floor(n, rounds) if which == "floor" else
                           launch(path if which == "agentd" else ring, *args))
        if "failed" in runs["floor"]:
            out.append({"failed": runs["floor"]["failed"]})
            continue
        base = runs["floor"]["agent_stages_per_s"]
        pair = {"floor": base, "agentd": runs["agentd"]["agent_stages_per_s"],
                "ratio": runs["agentd"]["agent_stages_per_s"] / base}
        if ring:
            pair.update(agentd_ring=runs["ring"]["agent_stages_per_s"],
                        ratio_ring=runs["ring"]["agent_stages_per_s"] / base)
        out.append(pair)
    return out


def all_running_s(agents) -> float:
    """The lockstep's run time once every agent runs: from the last agent past its start
    barrier to the last one done (launcher clock). An agent's own run_s also counts its
    wait for neighbours that started later (0.2-0.3 s at N = 64), which is start-up, not
    lockstep. The floor is timed the same way (tools/floor.py: from the last member past
    its start to the last one done). Both use the agents' own clocks: the launcher reads
    its children's lines late while it is still starting them."""
    agents = list(agents)
    if all("started_s" in a for a in agents):
        return (max(a["started_s"] + a["run_s"] for a in agents)
                - max(a["started_s"] for a in agents))
    return max(a["run_s"] for a in agents)


RECOVERY_T_END = 300.0     # the restart row's run (see its use)


def recovery(path: Path, t_end: str, kill_at: int, coupling: str = "exact") -> dict:
    """kill -9 of agent 2 at step `kill_at` under --restart on-failure: seconds from the kill
    until the restarted agent is back in lockstep (its catch-up from the neighbours' windows
    is over), and the run's total wall time."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run.json"
        t0 = time.perf_counter()
        proc = subprocess.Popen(
            [sys.executable, "-m", "agentd", "launch", str(path), "--t-end", t_end, "--json",
             str(out), "--restart", "on-failure", "--run-dir", str(Path(tmp) / "run"),
             "--coupling", coupling],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        killed = None
        for line in proc.stderr:
            if killed is None and line.startswith("step ") and \
                    int(line.split()[1].split("/")[0]) >= kill_at:
                victim = _child(proc.pid, "--id\x002\x00")
                killed = time.time()
                os.kill(victim, signal.SIGKILL)
        proc.wait(timeout=600)
        data = json.loads(out.read_text()) if out.exists() else {}
    agent = data.get("agents", {}).get("2")
    if killed is None or agent is None or agent.get("caught_up_wall") is None:
        return {"failed": f"the run ended before step {kill_at} was reported"
                if killed is None else f"agent 2 not back in lockstep ({data.get('status')})"}
    return {"recovery_s": agent["caught_up_wall"] - killed, "resumed_from": agent["resumed_from"],
            "by_nudge": agent["recovered_by_nudge"], "recovered": agent["recovered"],
            "wall_s": time.perf_counter() - t0, "status": data["status"]}


def _child(parent: int, text: str) -> int:
    for pid in os.listdir("/proc"):
        try:
            stat = Path(f"/proc/{pid}/stat").read_text()
            if int(stat.rsplit(")", 1)[1].split()[1]) == parent and \
                    text in Path(f"/proc/{pid}/cmdline").read_text():
                return int(pid)
        except (OSError, ValueError):
            continue
    raise RuntimeError(f"no child of {parent} with {text!r}")


def write_topology(tmp: Path, data: dict) -> Path:
    path = tmp / f"{data['name']}.toml"
    path.write_text(to_toml(data))
    return path


# --- 3. the observer ------------------------------------------------------------------

def observer_run(path: Path, tmp: Path) -> dict:
    rec = tmp / "observer.rrd"
    r = launch(path, "--record", str(rec), "--force")
    topo = load(path)
    recording = rrd.read(str(rec))
    expected = sum(len(signal_paths(topo, a.id)) for a in topo.agents) * \
        (topo.settings.n_steps + 1)
    recorded = sum(len(recording.steps(p)) for a in topo.agents
                   for p in signal_paths(topo, a.id))
    obs = r["observer"]
    r.update(scalars=obs["scalars"], observer_wall_s=obs["wall_s"],
             scalars_per_s=obs["scalars"] / r["run_s"], expected=expected, recorded=recorded)
    return r


# --- 7. secure mode -------------------------------------------------------------------

def split_run(tmp: Path, keydir: Path, t_end: str, secure: bool) -> dict:
    """Paper case 1 as two "hosts" (two launchers, agents 1, 2 and 3, 4) joined hub to hub
    on loopback: plain TCP, or mutual TLS with the access control (--keys)."""
    import socket
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    path = tmp / f"split-{secure}.toml"
    path.write_text(PAPER[1].read_text() + f"""
[hosts.alpha]
agents = ["1", "2"]
listen = "tls/127.0.0.1:{port}"

[hosts.beta]
agents = ["3", "4"]
""")
    run_id = f"bench-{os.getpid()}-{port}"
    sides = []
    for host, plain in (("alpha", ["--agents", "1,2", "--listen", f"tcp/127.0.0.1:{port}",
                                   "--insecure"]),
                        ("beta", ["--agents", "3,4", "--connect", f"tcp/127.0.0.1:{port}"])):
        out = tmp / f"{host}-{secure}.json"
        extra = ["--keys", str(keydir), "--host", host] if secure else plain
        sides.append((out, subprocess.Popen(
            [sys.executable, "-m", "agentd", "launch", str(path), "--quiet", "--json",
             str(out), "--t-end", t_end, "--run-id", run_id, "--start-timeout", "120",
             "--run-dir", str(tmp / f"run-{host}-{secure}"), "--force", *extra],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)))
    agents = {}
    for out, proc in sides:
        _, err = proc.communicate(timeout=1800)
        if proc.returncode not in (0, 1):
            raise RuntimeError(f"split run (secure={secure}) failed: {err[-2000:]}")
        agents.update(json.loads(out.read_text())["agents"])
    steps = round(float(t_end) / load(path).settings.dt)
    stages = steps * 4 + 1
    run_s = max(a["run_s"] for a in agents.values())
    return {"run_s": run_s, "agent_stages_per_s": len(agents) * stages / run_s,
            "cpu_us_per_agent_stage": 1e6 * sum(a["run_cpu_s"] for a in agents.values())
            / (len(agents) * stages),
            "final": {i: a["state"] for i, a in agents.items()}}


def secure_mode(tmp: Path, reps: int, t_end: str) -> dict:
    from agentd.runtime import keys
    kd = tmp / "keys"
    keys.init(str(kd))
    for host in ("alpha", "beta", "solo"):
        keys.issue(str(kd), host)
    out = {"t_end": float(t_end), "one_host": {}, "two_hosts": {}}
    for label, args in (("plain", []), ("secure", ["--keys", str(kd), "--host", "solo"])):
        out["one_host"][label] = repeat(reps, lambda a=args: launch(PAPER[1], "--t-end",
                                                                    t_end, *a))
    for label, secure in (("plain", False), ("secure", True)):
        out["two_hosts"][label] = repeat(reps, lambda s=secure: split_run(tmp, kd, t_end, s))
    return out


# --- 4. centralised solvers -----------------------------------------------------------

def centralised(topo, solver) -> dict:
    t0 = time.perf_counter()
    solver.simulate(topo)
    wall = time.perf_counter() - t0
    return {"wall_s": wall, "agent_steps_per_s": len(topo.agents) * topo.settings.n_steps / wall}


# --- the run --------------------------------------------------------------------------

def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true")
    p.add_argument("--full", action="store_true")
    p.add_argument("--out-dir", help="where to write bench.md and bench.json "
                   "(default: a new temporary directory); while it runs, bench.partial.json "
                   "there holds the sections done so far")
    p.add_argument("--json", help="also write the JSON results to this path")
    p.add_argument("--update-benchmarks-md", action="store_true",
                   help="rewrite the committed BENCHMARKS.md tables with this run's figures")
    a = p.parse_args()
    out_dir = Path(a.out_dir or tempfile.mkdtemp(prefix="agentd-bench-"))
    out_dir.mkdir(parents=True, exist_ok=True)
    reps = 1 if a.quick else 3
    subprocess.run([sys.executable, "-m", "rerun", "analytics", "disable"],
                   capture_output=True, check=False)
    t_begin = time.perf_counter()
    results: dict = {"machine": {"python": platform.python_version(),
                                 "cpus": _cpus(), "platform": platform.platform()},
                     "quick": a.quick, "reps": reps}
    partial = out_dir / "bench.partial.json"

    def section(title: str) -> None:
        """Keep what is measured so far (a harness cut off loses one section at most)."""
        partial.write_text(json.dumps(results, indent=1, default=str))
        log(title)

    sizes = [4, 16] if a.quick else [4, 16, 64]
    steps_for = {4: 500 if a.quick else 1500, 16: 100 if a.quick else 200, 64: 300}
    rounds_for = {n: 4 * steps_for[n] for n in sizes}

    section("floor")
    results["floor"] = {n: [floor(n, rounds_for[n]) for _ in range(reps)] for n in sizes}
    if max(sizes) > MESH_LIMIT:     # what the sparse mesh took off the floor
        top = max(sizes)
        results["floor_hub_routed"] = {top: [floor(top, rounds_for[top], "--hub-routed")
                                             for _ in range(reps)]}
    section("floor per process configuration (N = 4)")
    results["levers"] = levers(reps, 2000 if a.quick else 6000)
    section("mathematics per agent-stage")
    results["mathematics"] = mathematics(reps)
    section("the lockstep's Python per point, warm and with the caches evicted")
    results["cold_cache"] = cold_cache.measure(COLD_MB, COLD_POINTS, reps)

    with tempfile.TemporaryDirectory() as tmpdir:
        tmp = Path(tmpdir)
        section("agentd lockstep")
        configs = []
        for order in (1, 2):
            for coupling in ("exact", "hold"):
                configs.append(("paper", 4, order, coupling, PAPER[order]))
        for n in sizes[1:]:
            t_end = steps_for[n] * 0.01
            variants = [("ring+chords", 1, "exact"), ("random", 1, "exact"),
                        ("ring+chords", 1, "hold"), ("ring+chords", 2, "exact"),
                        ("random", 2, "exact"), ("ring+chords", 2, "hold")]
            if not a.full:   # the default stays near 5 minutes on 2 cores
                variants = variants[:3] if n == 16 else variants[:2]
            if n == 64:      # the floor's own graph: the like-for-like ratio
                variants = [("ring", 1, "exact"), *variants]
            for shape, order, coupling in variants:
                make = {"ring+chords": ring_with_chords, "random": random_strongly_connected,
                        "ring": lambda n, **kw: ring_with_chords(n, chords=0, **kw)}[shape]
                data = make(n, order=order, t_end=t_end, seed=n)
                configs.append((shape, n, order, coupling, write_topology(tmp, data)))
        runs = []
        for shape, n, order, coupling, path in configs:
            extra = ["--coupling", coupling]
            if shape == "paper":
                extra += ["--t-end", str(steps_for[4] * 0.01)]
            log(f"  {shape} N={n} order {order} {coupling}")
            runs.append({"shape": shape, "agents": n, "order": order, "coupling": coupling,
                         "reps": repeat(reps, lambda p=path, e=extra: launch(p, *e))})
        results["lockstep"] = runs

        section("floor and agentd in pairs (N = 4, paper case 1, exact)")
        ring4 = write_topology(tmp, ring_with_chords(4, chords=0, order=1, seed=4,
                                                     t_end=steps_for[4] * 0.01))
        results["paired"] = {"agents": 4, "pairs": paired(
            max(reps, 2) * 2, 4, rounds_for[4], PAPER[1], "--t-end", str(steps_for[4] * 0.01),
            ring=ring4)}

        section("floor on agentd's graphs")
        graphs = {(shape, n): path for shape, n, order, coupling, path in configs
                  if order == 1 and coupling == "exact"}
        results["floor_on_graph"] = [
            {"shape": shape, "agents": n, "reps": repeat(reps, lambda n=n, p=path: floor(
                n, rounds_for[n], "--graph", str(p)))}
            for (shape, n), path in graphs.items()]

        section("observer")
        n_obs = 16
        obs_path = write_topology(tmp, ring_with_chords(n_obs, t_end=(300 if not a.quick
                                                                      else 100) * 0.01))
        results["observer"] = {
            "agents": n_obs,
            "without": repeat(reps, lambda: launch(obs_path)),
            "with": repeat(reps, lambda: observer_run(obs_path, tmp))}

        section("centralised")
        cen = []
        paper = with_overrides(load(PAPER[1]), t_end=20.0)
        cen.append({"solver": "reference", "agents": 4,
                    "reps": repeat(reps, lambda: centralised(paper, reference))})
        cen.append({"solver": "vectorised", "agents": 4,
                    "reps": repeat(reps, lambda: centralised(paper, vectorised))})
        for n, t_end in ((1000, 10.0), (10000, 2.0 if a.quick else 10.0)):
            topo = parse(random_strongly_connected(n, order=1, degree=3, t_end=t_end, seed=1),
                         limits=Limits(max_agents=n))
            cen.append({"solver": "vectorised", "agents": n,
                        "reps": repeat(reps, lambda t=topo: centralised(t, vectorised))})
        results["centralised"] = cen

        section("hold vs exact at t_end (reference solver, bit-identical to a distributed run)")
        results["hold_deviation"] = []
        for order in () if a.quick else (1, 2):
            finals = {c: reference.simulate(with_overrides(load(PAPER[order]), coupling=c))
                      .final_state for c in ("exact", "hold")}
            topo = load(PAPER[order])
            results["hold_deviation"].append({
                "order": order, "t_end": topo.settings.t_end,
                "x_hold_minus_exact": max(abs(finals["hold"][i][0] - finals["exact"][i][0])
                                          for i in finals["exact"]),
                "x_hold_minus_predicted": max(abs(finals["hold"][i][0]
                                                  - topo.predicted_consensus())
                                              for i in finals["exact"])})

        if not a.quick:
            section("checkpoints and restart (paper case 1, t_end = 100 s)")
            results["restart"] = {
                "t_end": 100.0,
                "checkpoints": [{"every": k, "reps": repeat(reps, lambda k=k: launch(
                    PAPER[1], "--t-end", "100", "--checkpoint-every", str(k)))}
                    for k in (0, 100, 500)],
                # t_end 300 s: under hold 10 000 steps take ~2 s, too few of the launcher's
                # one-second progress lines to kill at step 4000 (the harness of 2026-12-19)
                "recovery_t_end": RECOVERY_T_END,
                "recovery": {c: repeat(reps, lambda c=c: recovery(
                    PAPER[1], repr(RECOVERY_T_END), 4000, c)) for c in ("exact", "hold")},
            }

        section("local links: Unix sockets vs loopback TCP (paper case 1)")
        t_links = "5" if a.quick else "15"
        results["local_links"] = {"t_end": float(t_links), **{
            links: repeat(reps, lambda k=links: launch(PAPER[1], "--t-end", t_links,
                                                       "--local-links", k,
                                                       *(["--insecure"] if k == "tcp"
                                                         else [])))
            for links in ("unix", "tcp")}}

        section("secure mode: TLS and access control vs plain (paper case 1)")
        results["secure"] = secure_mode(tmp, reps, "5" if a.quick else "15")

        section("exact runs across a slow link: lockstep vs window exchange (paper case 1)")
        results["latency"] = latency.measure(a.quick, log=log)

        if not a.quick:
            section("paper cases end to end, recorded")
            results["paper"] = []
            for order in (1, 2):
                rec = tmp / f"paper{order}.rrd"
                results["paper"].append({"order": order, "reps": repeat(
                    reps if a.full else 1,
                    lambda o=order, r=rec: launch(PAPER[o], "--record", str(r), "--force"))})

    results["targets"] = targets(results)

    results["bench_wall_s"] = time.perf_counter() - t_begin
    text = json.dumps(results, indent=1, default=str)
    written = [out_dir / "bench.json", out_dir / "bench.md"]
    written[0].write_text(text)
    write_markdown(results, written[1])
    if a.json:
        Path(a.json).write_text(text)
        written.append(Path(a.json))
    if a.update_benchmarks_md:
        write_markdown(results, ROOT / "BENCHMARKS.md")
        written.append(ROOT / "BENCHMARKS.md")
    partial.unlink(missing_ok=True)
    log(f"done in {results['bench_wall_s']:.0f} s: {', '.join(map(str, written))}")


def comparison_row(label: str, base: list[dict], other: list[dict]) -> str:
    """One table row: two sets of launches of the same run, and their rate ratio."""
    b = stats([x["agent_stages_per_s"] for x in base])
    o = stats([x["agent_stages_per_s"] for x in other])
    same = all(x["final"] == base[0]["final"] for x in base + other)
    cpu = [stats([x["cpu_us_per_agent_stage"] for x in runs])["median"]
           for runs in (base, other)]
    return (f"| {label} | {fmt(b)} | {fmt(o)} | {o['median'] / b['median']:.2f} | "
            f"{cpu[0]:.0f} / {cpu[1]:.0f} | {same} |")


def _median(values: list[float]) -> float | None:
    return statistics.median(values) if values else None


def targets(r: dict) -> list[dict]:
    """Issue #12's targets that this run measured: {name, measured, target, met}."""
    floor_rate = {int(n): _median([x["agent_stages_per_s"] for x in reps])
                  for n, reps in r["floor"].items()}
    out: list[dict] = []

    def add(name: str, measured: float | None, target: float, below: bool) -> None:
        if measured is not None:
            out.append({"name": name, "measured": round(measured, 4),
                        "target": f"{'<' if below else '>='} {target:g}",
                        "met": measured < target if below else measured >= target})

    # The ring floor at N = 64 is measured twice in a full run (section 1, and the ring in
    # 1b); this VM has given one of them half the other's rate. The N = 64 verdicts use the
    # faster of the two, so a slow floor sample cannot meet a target.
    if 64 in floor_rate:
        again = _median([x["agent_stages_per_s"] for g in r.get("floor_on_graph", [])
                         if g["agents"] == 64 and g["shape"] == "ring"
                         for x in g["reps"] if "agent_stages_per_s" in x])
        floor_rate[64] = max(floor_rate[64], again or 0.0)

    def ratio(n: int, shape: str) -> float | None:
        return _median([x["agent_stages_per_s"] / floor_rate[n] for run in r["lockstep"]
                        if run["agents"] == n and run["shape"] == shape
                        and run["order"] == 1 and run["coupling"] == "exact"
                        for x in run["reps"]])
    pairs = r.get("paired", {}).get("pairs")
    if pairs:
        add("exact lockstep / floor, N = 4 (paper case 1), median of back-to-back pairs",
            _median([x["ratio"] for x in pairs if "ratio" in x]), 0.70, False)
    else:                                  # JSON of runs before the pairs
        add("exact lockstep / floor, N = 4 (paper case 1)", ratio(4, "paper"), 0.70, False)
    if 64 in floor_rate:
        add("exact lockstep / floor, N = 64 (ring with chords; the faster ring floor of "
            "sections 1 and 1b)", ratio(64, "ring+chords"), 0.50, False)
        add("exact lockstep / floor, N = 64 (ring: the floor's own graph; the faster ring "
            "floor of sections 1 and 1b)", ratio(64, "ring"), 0.50, False)
    for c in r.get("paper", []):
        add(f"paper case {c['order']} end to end, recorded, exact [s]",
            _median([x["wall_s"] for x in c["reps"]]), 15.0 if c["order"] == 1 else 25.0, True)
    n64 = [x for run in r["lockstep"] if run["agents"] == 64 for x in run["reps"]]
    if n64:
        add("RSS per agent, N = 64 [MB]", max(x["rss_mb"] for x in n64), 50.0, True)
        add("start-up, N = 64: launch to the last agent past its barrier [s]",
            _median([x["startup_s"] for x in n64]), 8.0, True)
    cpu = {lever["lever"]: _median([x["cpu_us_per_agent_stage"] for x in lever["reps"]
                                    if "failed" not in x]) for lever in r["levers"]}
    best = min((v for v in cpu.values() if v), default=None)
    if best and cpu[LEVERS[0][0]]:
        add("floor CPU per agent-stage: agentd's configuration / the best lever measured "
            "(agentd uses the best: within 5 %)", cpu[LEVERS[0][0]] / best, 1.05, True)
    lat = r.get("latency")
    if lat:
        w = latency.DEFAULT_WINDOW
        add(f"window exchange (W = {w}) speed-up over the lockstep through the relay at 1 ms "
            "one-way, median of back-to-back pairs", _median(latency.speedups(
                [x for x in lat["relay"] if x["delay_ms"] == 1.0], w)), 5.0, False)
        add(f"window exchange (W = {w}) speed-up over the lockstep through the relay at 0 ms "
            "(no slower), median of pairs", _median(latency.speedups(
                [x for x in lat["relay"] if x["delay_ms"] == 0.0], w)), 1.0, False)
        # On one launcher without the relay the lockstep is faster (section 10's last rows:
        # its messages cost tens of microseconds, the window's iterations cost CPU): a
        # figure of the table, not a target.
        for size in latency.WINDOWS:
            mine = [x for x in lat["relay"] if x["window"] == size]
            add(f"messages per agent-step, window W = {size} (the lockstep: 4 + 1/steps)",
                _median([x["messages_per_step"] for x in mine]), 4.0, True)
            add(f"iterations per window, W = {size} (finite convergence: at most 4 W + 1 "
                "and the detection's hops)",
                _median([x["iterations_per_window"] for x in mine]), 4 * size + 1 + 4, True)
        add("window exchange runs bit-identical to the reference (1: all)",
            float(all(x["exact"] for x in lat["relay"] + lat["one_launcher"])), 1.0, False)
    m = r["mathematics"]
    fast = m.get("traced_us", m["generated_us"])     # JSON of runs before the tracing
    add("mathematics per agent-stage (law + plant + RK4 stage) [us]", _median(fast), 9.0,
        True)
    add("mathematics per agent-stage / the closures' (issue's baseline), same repetition",
        _median([a / b for a, b in zip(fast, m["closures_us"], strict=True)]), 0.5, True)
    return out


def _cpus() -> int:
    import os
    return len(os.sched_getaffinity(0))


def log(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def write_markdown(r: dict, path: Path) -> None:
    m = r["machine"]
    lines = ["# Benchmarks", "",
             f"Generated by `python tools/bench.py{' --quick' if r['quick'] else ''}` on "
             f"{time.strftime('%Y-%m-%d')}: {m['cpus']} CPUs, Python {m['python']}, "
             f"{m['platform']}; {r['reps']} repetition(s) per figure, shown as "
             f"median [min, max]; harness wall time {r['bench_wall_s']:.0f} s.", ""]

    lines += ["## 1. The floor (ring of N Zenoh processes, lockstep, no mathematics)", "",
              "| N | rounds | agent-stages/s | CPU us per agent-stage | RSS MB |",
              "|---|---|---|---|---|"]
    floor_rate = {}
    for n, reps in r["floor"].items():
        rate = stats([x["agent_stages_per_s"] for x in reps])
        floor_rate[int(n)] = rate["median"]
        lines.append(f"| {n} | {reps[0]['rounds']} | {fmt(rate)} | "
                     f"{fmt(stats([x['cpu_us_per_agent_stage'] for x in reps]))} | "
                     f"{fmt(stats([x['rss_mb'] for x in reps]))} |")
    for n, reps in r.get("floor_hub_routed", {}).items():
        ok = [x for x in reps if "failed" not in x]
        if ok:
            lines += ["", f"Above MESH_LIMIT the members form agentd's sparse mesh (a link "
                      f"per edge, no router). Through one router instead (clients of a hub, "
                      f"agentd's layout there until 2026-12-19), N = {n}: "
                      f"{fmt(stats([x['agent_stages_per_s'] for x in ok]))} agent-stages/s "
                      f"at {fmt(stats([x['cpu_us_per_agent_stage'] for x in ok]))} us CPU "
                      f"per agent-stage."]

    graph_rate = {}
    if r.get("floor_on_graph"):
        lines += ["", "### 1b. The floor on agentd's graphs", "",
                  "The same floor, but each member listens to its agent's in-neighbours in "
                  "the topology that section 2 runs (`tools/floor.py --graph`): agentd's "
                  "subscriptions and lockstep without agentd. Ratio: over the ring floor at "
                  "the same N.", "",
                  "| graph | N | rounds | agent-stages/s | ratio to the ring floor | "
                  "CPU us per agent-stage |", "|---|---|---|---|---|---|"]
        for g in r["floor_on_graph"]:
            reps = [x for x in g["reps"] if "failed" not in x]
            if not reps:
                lines.append(f"| {g['shape']} | {g['agents']} | failed: "
                             f"{g['reps'][0]['failed']} | | | |")
                continue
            rate = stats([x["agent_stages_per_s"] for x in reps])
            graph_rate[(g["shape"], g["agents"])] = rate["median"]
            lines.append(
                f"| {g['shape']} | {g['agents']} | {reps[0]['rounds']} | {fmt(rate)} | "
                f"{rate['median'] / floor_rate[g['agents']]:.2f} | "
                f"{fmt(stats([x['cpu_us_per_agent_stage'] for x in reps]))} |")

    lines += ["", "## 2. agentd lockstep through the launcher", "",
              "Ratio: agentd's agent-stage exchanges per second over the floor's at the same "
              "N (for `hold`, one exchange per step); the last ratio is over the floor on "
              "the same graph (1b). Steps/s are RK4 steps of the whole "
              "system per second of run time, from the last agent past its start barrier to "
              "the last one done (the floor is timed the same way: from the last member "
              "past its start to the last one done).", "",
              "| graph | N | order | coupling | steps/s | agent-steps/s | agent-stages/s | "
              "ratio to floor | CPU us per agent-stage | RSS MB per agent | "
              "ratio to the floor on its graph |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
    for run in r["lockstep"]:
        reps = run["reps"]
        stage_rate = stats([x["agent_stages_per_s"] for x in reps])
        ratio = stats([x["agent_stages_per_s"] / floor_rate[run["agents"]] for x in reps])
        on_graph = graph_rate.get((run["shape"], run["agents"]))
        lines.append(
            f"| {run['shape']} | {run['agents']} | {run['order']} | {run['coupling']} | "
            f"{fmt(stats([x['steps_per_s'] for x in reps]))} | "
            f"{fmt(stats([x['agent_steps_per_s'] for x in reps]))} | {fmt(stage_rate)} | "
            f"{fmt(ratio, 2)} | {fmt(stats([x['cpu_us_per_agent_stage'] for x in reps]))} | "
            f"{fmt(stats([x['rss_mb'] for x in reps]))} | "
            + (f"{fmt(stats([x['agent_stages_per_s'] / on_graph for x in reps]), 2)} |"
               if on_graph else " |"))

    pairs = r.get("paired", {}).get("pairs")
    if pairs:
        lines += ["", "### The N = 4 ratio in back-to-back pairs (paper case 1, exact)", "",
                  "The floor and agentd run one after the other, alternating which goes "
                  "first; the target uses the median of these ratios. Each pair also runs "
                  "agentd on the floor's own graph (a ring of 4, order 1, the same steps): "
                  "its ratio is agentd's own cost, without the paper graph's extra edge.",
                  "",
                  "| pair | floor agent-stages/s | agentd agent-stages/s | ratio | "
                  "agentd on the ring agent-stages/s | ratio on the ring |",
                  "|---|---|---|---|---|---|"]
        for k, x in enumerate(pairs, 1):
            if "ratio" not in x:
                lines.append(f"| {k} | failed: {' '.join(x['failed'])} | | | | |")
                continue
            ring = (f"{x['agentd_ring']:.3g} | {x['ratio_ring']:.3f}" if "ratio_ring" in x
                    else " | ")
            lines.append(f"| {k} | {x['floor']:.3g} | {x['agentd']:.3g} | "
                         f"{x['ratio']:.3f} | {ring} |")
        ring_ratios = [x["ratio_ring"] for x in pairs if "ratio_ring" in x]
        if ring_ratios:
            lines += ["", f"Median ratio on the ring: {statistics.median(ring_ratios):.3f} "
                      f"(paper graph: {_median([x['ratio'] for x in pairs if 'ratio' in x]):.3f})."]
    lines += ["", "### Start-up: launch to the last agent past its start barrier", "",
              "| N | seconds |", "|---|---|"]
    for n in sorted({run["agents"] for run in r["lockstep"]}):
        times = [x["startup_s"] for run in r["lockstep"] if run["agents"] == n
                 for x in run["reps"]]
        lines.append(f"| {n} | {fmt(stats(times))} |")

    lines += ["", "### hold vs exact: the paper's cases at t_end (dt = 0.01)", "",
              "| case | t_end s | max_i abs(x_hold - x_exact) | max_i abs(x_hold - omega^T xbar) |",
              "|---|---|---|---|"]
    if not r["hold_deviation"]:
        lines.append("| (not measured with --quick) | | | |")
    for h in r["hold_deviation"]:
        lines.append(f"| {h['order']} | {h['t_end']:g} | {h['x_hold_minus_exact']:.3e} | "
                     f"{h['x_hold_minus_predicted']:.3e} |")

    o = r["observer"]
    without = stats([x["run_s"] for x in o["without"]])
    with_ = stats([x["run_s"] for x in o["with"]])
    lost = [x["expected"] - x["recorded"] for x in o["with"]]
    lines += ["", f"## 3. The observer ({o['agents']} agents, ring with chords, exact)", "",
              "| run time without observer s | with observer s | slowdown | "
              "scalars recorded per s | scalars expected per run | lost |",
              "|---|---|---|---|---|---|",
              f"| {fmt(without)} | {fmt(with_)} | "
              f"{with_['median'] / without['median'] - 1:+.1%} | "
              f"{fmt(stats([x['scalars_per_s'] for x in o['with']]))} | "
              f"{o['with'][0]['expected']} | {max(lost)} |"]

    lines += ["", "## 4. Centralised solvers (one process, no Zenoh)", "",
              "| solver | N | agent-steps/s |", "|---|---|---|"]
    for c in r["centralised"]:
        lines.append(f"| {c['solver']} | {c['agents']} | "
                     f"{fmt(stats([x['agent_steps_per_s'] for x in c['reps']]))} |")

    if "restart" in r:
        rs = r["restart"]
        base = stats([x["run_s"] for x in rs["checkpoints"][0]["reps"]])
        lines += ["", f"## 6. Checkpoints and restart (paper case 1, t_end = {rs['t_end']:g} s, "
                  "exact, not recorded)", "",
                  "| checkpoint every (steps) | run s | overhead vs none |", "|---|---|---|"]
        for c in rs["checkpoints"]:
            st = stats([x["run_s"] for x in c["reps"]])
            over = "" if c["every"] == 0 else f"{100 * (st['median'] / base['median'] - 1):+.1f} %"
            lines.append(f"| {c['every'] or 'none'} | {fmt(st)} | {over} |")
        runs = rs["recovery"]
        if isinstance(runs, list):                   # a JSON from before the hold row
            runs = {"exact": runs}

        failed = [f"{c}: {x['failed']}" for c in runs for x in runs[c] if "failed" in x]
        runs = {c: [x for x in xs if "failed" not in x] for c, xs in runs.items()}
        runs = {c: xs for c, xs in runs.items() if xs}

        def row(label: str, cell) -> str:
            return f"| {label} | " + " | ".join(cell(runs[c]) for c in runs) + " |"
        lines += ["", f"| kill -9 of agent 2 at step 4000 (t_end = "
                  f"{rs.get('recovery_t_end', rs['t_end']):g} s), --restart on-failure | "
                  + " | ".join(f"{c} coupling" for c in runs) + " |",
                  "|---" * (len(runs) + 1) + "|",
                  row("recovery: kill to back in lockstep, s (median [min, max])",
                      lambda xs: fmt(stats([x["recovery_s"] for x in xs]))),
                  row("resumed from step", lambda xs: ", ".join(str(x["resumed_from"])
                                                                 for x in xs)),
                  row("values recovered from windows / of them by a nudge",
                      lambda xs: ", ".join(f"{x.get('recovered', '?')} / "
                                           f"{x.get('by_nudge', '?')}" for x in xs)),
                  row("run status", lambda xs: ", ".join(x["status"] for x in xs))]
        lines += [f"\nFailed repetition ({f})." for f in failed]

    if "secure" in r:
        sec = r["secure"]
        lines += ["", f"## 7. Secure mode: TLS and access control (paper case 1, t_end = "
                  f"{sec['t_end']:g} s, exact, not recorded)", "",
                  "Ratio: agent-stages/s of the secure run over the plain run, both measured "
                  "here. One host: the children reach the hub over a Unix socket under the "
                  "access control (secure) or are gossiping peers linked by Unix sockets "
                  "(plain). Two hosts: two launchers on this machine joined hub to hub on "
                  "loopback, over "
                  "mutual TLS with the access control (secure) or plain TCP (plain).", "",
                  "| set-up | plain agent-stages/s | secure agent-stages/s | ratio | "
                  "CPU us per agent-stage plain / secure | same final states |",
                  "|---|---|---|---|---|---|"]
        for label, key in (("one host", "one_host"), ("two hosts", "two_hosts")):
            lines.append(comparison_row(label, sec[key]["plain"], sec[key]["secure"]))

    if "local_links" in r:
        ll = r["local_links"]
        lines += ["", f"## 7b. Local links: Unix sockets vs loopback TCP (paper case 1, t_end "
                  f"= {ll['t_end']:g} s, exact, not recorded)", "",
                  "Ratio: agent-stages/s with Unix sockets (agentd's default) over loopback "
                  "TCP (`--local-links tcp`), both measured here.", "",
                  "| set-up | TCP agent-stages/s | Unix agent-stages/s | ratio | "
                  "CPU us per agent-stage TCP / Unix | same final states |",
                  "|---|---|---|---|---|---|",
                  comparison_row("one host, peer mesh", ll["tcp"], ll["unix"])]

    lines += ["", "## 8. The floor per process configuration (N = 4, issue #12's levers)", "",
              "One change at a time from agentd's configuration; CPU counts every thread of "
              "the ring's processes.", "",
              "| configuration | agent-stages/s | CPU us per agent-stage | failed runs |",
              "|---|---|---|---|"]
    for lever in r["levers"]:
        ok = [x for x in lever["reps"] if "failed" not in x]
        failed = len(lever["reps"]) - len(ok)
        if ok:
            lines.append(f"| {lever['lever']} | "
                         f"{fmt(stats([x['agent_stages_per_s'] for x in ok]))} | "
                         f"{fmt(stats([x['cpu_us_per_agent_stage'] for x in ok]))} | "
                         f"{failed} |")
        else:
            lines.append(f"| {lever['lever']} | | | {failed} |")
    m = r["mathematics"]
    lines += ["", "## 9. The mathematics per agent-stage (law + plant + RK4 stage, isolated)",
              "", "| code | us per agent-stage (both paper cases) |", "|---|---|"]
    if "traced_us" in m:
        lines.append(f"| traced into straight-line code (agentd) | {fmt(stats(m['traced_us']))} |")
    lines += [f"| the laws as written, generated regressor functions | "
              f"{fmt(stats(m['generated_us']))} |",
              f"| the laws as written, closures (the issue's baseline) | "
              f"{fmt(stats(m['closures_us']))} |"]
    if "cold_cache" in r:
        lines += cold_cache_table(r)
    if "latency" in r:
        lines += ["", "## 10. Exact runs across a slow link: lockstep vs window exchange "
                  "(paper case 1, 1000 steps)", "",
                  "Two launchers (agents 1, 2 and 3, 4) joined hub to hub through "
                  "tools/delay_relay.py on loopback, then one launcher alone. ms per step: "
                  "the slowest agent's run; speed-up: the lockstep's ms per step over this "
                  "row's (medians).", "", *latency.table(r["latency"])]
    lines += ["", "## Targets (issue #12), this run", "",
              "| target | measured | wanted | met |", "|---|---|---|---|"]
    for t in r["targets"]:
        lines.append(f"| {t['name']} | {t['measured']:g} | {t['target']} | "
                     f"{'yes' if t['met'] else 'NO'} |")

    if "paper" in r:
        lines += ["", "## 5. The paper's cases end to end (launcher, exact, recorded)", "",
                  "| case | wall s (launch to exit) | consensus reached |", "|---|---|---|"]
        for c in r["paper"]:
            lines.append(f"| {c['order']} | {fmt(stats([x['wall_s'] for x in c['reps']]))} | "
                         f"{all(x['reached'] for x in c['reps'])} |")

    kept = ""
    if path.exists() and MARKER in path.read_text():
        kept = path.read_text().split(MARKER, 1)[1]
    path.write_text("\n".join(lines) + "\n\n" + MARKER + kept)


def cold_cache_table(r: dict) -> list[str]:
    """Table 9b: tools/cold_cache.py's parts by MB touched between points, and the
    lockstep thread's CPU per agent-stage in section 2's paper case 1 run (exact)."""
    c = r["cold_cache"]
    sizes = [str(mb) for mb in c["evict_mb"]]
    names = {"codec": "the wire codec (2 records decoded, 1 encoded)",
             "integrator": "the integrator (law, plant, RK4 stage)",
             "node": "the node (outgoing, 2 deliveries, missing, advance)",
             "point": "the whole point (codec and node)"}
    lines = ["", "## 9b. The lockstep's Python per point, warm and with the caches evicted",
             "", f"`tools/cold_cache.py`: agent 1 of paper case 1 driven in memory (no Zenoh), "
             f"best of {c['reps']} runs of {c['points']} points; between two points it touches "
             "M MB of other memory (M/2 MB copied into another M/2 MB), as the other "
             "processes sharing a CPU do between two points of one agent. Microseconds per "
             "point (an agent-stage under exact coupling).", "",
             "| part | " + " | ".join(f"{mb} MB" for mb in sizes) + " |",
             "|---|" + "---|" * len(sizes)]
    for part, row in c["us_per_point"].items():
        lines.append(f"| {names.get(part, part)} | "
                     + " | ".join(f"{row[mb]:.3g}" for mb in sizes) + " |")
    row = next((x for x in r.get("lockstep", []) if x["shape"] == "paper"
                and x["order"] == 1 and x["coupling"] == "exact"), None)
    if row and all("lockstep_us_per_agent_stage" in x for x in row["reps"]):
        lockstep = stats([x["lockstep_us_per_agent_stage"] for x in row["reps"]])
        lines += ["", "In a run (section 2, paper case 1, exact) the lockstep thread used "
                  f"{fmt(lockstep)} us of CPU per agent-stage, Zenoh's `recv` and `put` "
                  "included."]
    return lines


if __name__ == "__main__":
    main()
