"""`agentd sweep FILE --set PATH=V1,V2,... [--set ...] -o DIR [-j N] [--launch]`: every
point of the grid run, a row of metrics per point (agentd.core.metrics) in DIR/sweep.csv
and DIR/sweep.parquet, and the plots (agentd.formats.sweep).

Each point runs as `agentd simulate` would (the simulated twin of a realtime topology, the
reference solver of a lockstep one) in a pool of N worker processes; with --launch, as
`agentd launch` would, one point at a time, its metrics read back from its recording.
Every point's topology is validated before any runs: a bad value is one line, exit 2.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from agentd.formats.sweep import grid
from agentd.formats.topology import Limits, TopologyError, load
from agentd.runtime.lifecycle import say

DASK_CONNECT_S = 10.0


@dataclass(frozen=True)
class Point:
    index: int
    sets: tuple[str, ...]              # the fixed overrides, then this point's values
    values: dict[str, str]             # swept path -> value


def plan(path: str, sets: Sequence[str], limits: Limits) -> tuple[list[str], list[Point]]:
    """The swept paths and the grid's points, each point's topology validated (a
    TopologyError lists every bad point's problems)."""
    fixed = [s for s in sets if len(_values(s)) == 1]
    swept = [s for s in sets if len(_values(s)) > 1]
    paths, combos = grid(swept) if swept else ([], [()])
    points, problems = [], []
    for k, combo in enumerate(combos):
        values = dict(zip(paths, combo, strict=True))
        point = Point(k, (*fixed, *(f"{p}={v}" for p, v in values.items())), values)
        try:
            load(path, limits, point.sets)
        except TopologyError as exc:
            label = ", ".join(f"{p}={v}" for p, v in values.items())
            problems += [f"{p} (grid point {label})" if label else p for p in exc.problems]
        points.append(point)
    if problems:
        raise TopologyError(list(dict.fromkeys(problems)))
    return paths, points


def _values(item: str) -> list[str]:
    from agentd.formats.sweep import split_values
    return split_values(item.partition("=")[2])


def simulate_point(path: str, limits: Limits, point: Point, raw: bytes | None = None) -> dict:
    """One point in this process, as `agentd simulate` runs it: its row. `raw`: the file's
    bytes, for a worker on another machine (it needs agentd and the plug-ins, not the file)."""
    from agentd.core.closed_loop import NonFiniteState
    from agentd.core.metrics import trajectory_metrics
    from agentd.core.reference import simulate
    from agentd.core.summary import summarize
    from agentd.core.twin import link_report
    from agentd.formats.topology import from_bytes
    topo = load(path, limits, point.sets) if raw is None else from_bytes(raw, path, limits,
                                                                         point.sets)
    row: dict = {"point": point.index, **point.values}
    try:
        traj = simulate(topo)
    except NonFiniteState as exc:
        return {**row, "status": "failed", "reason": f"agent {exc.agent}: {exc}"}
    finals = {i: topo.agent(i).output_of(y) for i, y in traj.final_state.items()}
    row["status"] = "reached" if summarize(topo, finals)["reached"] else "not-reached"
    row.update(trajectory_metrics(topo, {i: log.columns for i, log in traj.samples.items()}))
    links = link_report(traj.links) if traj.links else {}
    row.update(lost=sum(r["lost"] for r in links.values()),
               late=sum(r["late"] for r in links.values()), skipped=0)
    return row


def launch_point(path: str, limits: Limits, point: Point, work: Path) -> dict:
    """One point as agent processes (`agentd launch --record`), its metrics from the
    recording."""
    from agentd.core.metrics import trajectory_metrics
    from agentd.formats import rrd
    rec, out = work / f"point-{point.index}.rrd", work / f"point-{point.index}.json"
    argv = [sys.executable, "-m", "agentd", "launch", path, "--quiet", "--record", str(rec),
            "--json", str(out), "--max-steps", str(limits.max_steps), "--max-agents",
            str(limits.max_agents), *(a for s in point.sets for a in ("--set", s))]
    done = subprocess.run(argv, capture_output=True, text=True)
    row: dict = {"point": point.index, **point.values}
    data = json.loads(out.read_text()) if out.exists() else {}
    if done.returncode not in (0, 1) or data.get("status") not in ("reached", "not-reached"):
        reason = (data.get("reasons") or [done.stderr.strip().splitlines()[-1:] or ["?"]])[0]
        return {**row, "status": "failed", "reason": str(reason)}
    topo = load(path, limits, point.sets)
    recording = rrd.checked(str(rec), rrd.read_isolated(str(rec)))
    samples = {}
    for a in topo.agents:
        pairs = recording.agent_columns(a.id)
        samples[a.id] = {k: recording.values(e) for k, e in pairs}
        samples[a.id]["t"] = recording.times[pairs[0][1]]
    realtime = data.get("realtime") or {"links": {}, "agents": {}}
    row.update(status=data["status"], **trajectory_metrics(topo, samples),
               lost=sum(r["lost"] for r in realtime["links"].values()),
               late=sum(r["late"] for r in realtime["links"].values()),
               skipped=sum(r["skipped"] for r in realtime["agents"].values()))
    return row


def run(path: str, sets: Sequence[str], out_dir: str, *, jobs: int, launch: bool,
        limits: Limits, quiet: bool = False, dask: str | None = None
        ) -> tuple[list[str], list[dict]]:
    """Every point of the grid; (swept paths, rows in point order). `dask`: the address of
    a Dask distributed scheduler to submit the points to instead of a local pool."""
    paths, points = plan(path, sets, limits)
    rows: list[dict] = []
    if dask:
        return paths, on_dask(dask, path, limits, points, quiet)
    if launch:
        Path(out_dir).mkdir(parents=True, exist_ok=True)     # validated: now it may exist
        with tempfile.TemporaryDirectory(prefix="agentd-sweep-", dir=out_dir) as work:
            for point in points:
                rows.append(launch_point(path, limits, point, Path(work)))
                _progress(rows, len(points), quiet)
        return paths, rows
    with ProcessPoolExecutor(max_workers=max(1, min(jobs, len(points)))) as pool:
        futures = [pool.submit(simulate_point, path, limits, p) for p in points]
        for future in futures:
            rows.append(future.result())
            _progress(rows, len(points), quiet)
    return paths, rows


def on_dask(address: str, path: str, limits: Limits, points: list[Point], quiet: bool
            ) -> list[dict]:
    """The points on an existing Dask distributed cluster (the `dask` extra): each worker
    gets the topology's bytes, and needs agentd and the topology's plug-ins installed."""
    try:
        from distributed import Client
    except ImportError:
        raise SweepError("--dask: needs the dask extra (pip install -e '.[dask]')") from None
    raw = Path(path).read_bytes()
    try:
        client = Client(address, timeout=DASK_CONNECT_S)
    except (OSError, TimeoutError) as exc:
        raise SweepError(f"--dask {address}: no scheduler there ({exc})") from None
    rows: list[dict] = []
    with client:
        futures = client.map(simulate_point, [path] * len(points), [limits] * len(points),
                             points, [raw] * len(points), pure=False)
        for future in futures:
            rows.append(future.result())
            _progress(rows, len(points), quiet)
    return rows


class SweepError(ValueError):
    pass


def _progress(rows: list[dict], total: int, quiet: bool) -> None:
    if not quiet:
        row = rows[-1]
        say(f"point {len(rows)}/{total}: " + ", ".join(
            f"{k} = {row[k]}" for k in row if k not in ("point", "reason")
            and row[k] is not None and not isinstance(row[k], float)) + (
            f", final_error = {row['final_error']:.3g}" if row.get("final_error") is not None
            else ""))


def default_jobs() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 1
