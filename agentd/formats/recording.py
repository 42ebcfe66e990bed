"""Rerun layout of a run: entity paths, the graph, a blueprint like the paper's figures, and
columnar writes of telemetry batches. Used by the observer and by `agentd simulate --record`.

Entities (one per declared series and agent, timelines `sim_time` (seconds) and `step`):
  /<series>/<id> for a scalar, /<series>/<id>/<k> for a vector's components: the plant's
  state (psillakis on the paper's plants: /x /v), then the law's signals (/z /s /zeta
  /N_zeta /u /theta_hat); agentd.core.model.Series
  /plane/<id>    a planar plant's path (x_0, x_1) as a line strip, at the run's end
  /dropped/<id>  malformed wire messages the agent has dropped so far
  /digest/<id>   each telemetry batch's digest and length, at its first step (rrd.read checks)
  /failure/<id>  why the agent failed (TextLog), at the step after its last sample
  /digest/run, /digest/contents  digest of the run facts; batches per agent (written last)
  /graph         GraphNodes + GraphEdges (directed, information flow j -> i when a_ij > 0)
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from agentd.core.samples import TelemetryBatch
from agentd.core.spec import Topology
from agentd.core.telemetry_check import batch_digest, facts_digest


def series_columns(topo: Topology, agent_id: str) -> list[tuple[str, str]]:
    """(sample column, entity path) of every per-step series of one agent, in sample
    order (what a complete recording must hold)."""
    out = []
    for series in topo.agent(agent_id).series:
        out += zip(series.keys(), series.entities(agent_id), strict=True)
    return out


def signal_paths(topo: Topology, agent_id: str) -> list[str]:
    """Every per-step entity of one agent, in sample order."""
    return [entity for _, entity in series_columns(topo, agent_id)]


def panels(topo: Topology) -> list[tuple[str, str]]:
    """(entity prefix, title) of every declared series, first seen first (one panel each)."""
    seen: dict[str, str] = {}
    for a in topo.agents:
        for series in a.series:
            seen.setdefault(series.entity, series.label)
    return list(seen.items())


# One colour per agent, by its position in the topology, in every panel and every plot
# (matplotlib's tab10, then tab20's other shades).
PALETTE = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2",
           "#7f7f7f", "#bcbd22", "#17becf", "#aec7e8", "#ffbb78", "#98df8a", "#ff9896",
           "#c5b0d5", "#c49c94", "#f7b6d2", "#c7c7c7", "#dbdb8d", "#9edae5"]
TIMELINE = "sim_time"


def agent_colour(index: int) -> str:
    return PALETTE[index % len(PALETTE)]


def _rgb(colour: str) -> tuple[int, int, int]:
    return tuple(int(colour[k:k + 2], 16) for k in (1, 3, 5))


def whole_run() -> rr.TimeRange:
    """Both ends unbounded: a plot shows the whole run, not a window around the cursor."""
    return rr.TimeRange(start=rr.TimeRangeBoundary.infinite(),
                        end=rr.TimeRangeBoundary.infinite())


def _series_view(origin: str, name: str) -> rrb.TimeSeriesView:
    return rrb.TimeSeriesView(origin=origin, name=name,
                              axis_x=rrb.archetypes.TimeAxis(view_range=whole_run()))


def blueprint(topo: Topology) -> rrb.Blueprint:
    """A panel per declared series over the whole run on the sim_time timeline. For the
    paper's law, its figures in a 2 x 2 grid (positions, velocities or PI errors,
    estimates, Nussbaum parameters) and the other signals and the graph in tabs; for
    another law, its first four series in the grid and the rest in tabs. A planar plant
    (dim = 2) also gets its paths in the plane."""
    names = dict(panels(topo))
    if {"x", "theta_hat", "zeta"} <= set(names):           # psillakis: the paper's figures
        first = ["x", "v" if "v" in names else "z", "theta_hat", "zeta"]
    else:
        first = list(names)[:4]
    figures = [_series_view(f"/{e}", names[e]) for e in first]
    details = [rrb.GraphView(origin="/graph", name="graph")]
    if _planar(topo):
        details.insert(0, rrb.Spatial2DView(
            origin="/plane", name="paths in the plane",
            time_ranges=rrb.VisibleTimeRange(TIMELINE, whole_run())))
    details += [_series_view(f"/{e}", label) for e, label in names.items() if e not in first]
    details.append(_series_view("/dropped", "dropped"))
    return rrb.Blueprint(rrb.Horizontal(rrb.Grid(*figures, grid_columns=2),
                                        rrb.Tabs(*details), column_shares=[2, 1]),
                         rrb.TimePanel(timeline=TIMELINE), collapse_panels=True)


def _planar(topo: Topology) -> bool:
    return all(a.plant.dim == 2 for a in topo.agents)


def _style_series(rec: rr.RecordingStream, topo: Topology) -> None:
    """Each agent's series in its colour, named after it (static, once per entity)."""
    for k, a in enumerate(topo.agents):
        colour = _rgb(agent_colour(k))
        for path in [*signal_paths(topo, a.id), f"dropped/{a.id}"]:
            suffix = path.rsplit("/", 1)[1] if path.count("/") > 1 else ""
            name = f"agent {a.id}" + (f"[{suffix}]" if suffix else "")
            rec.log(path, rr.SeriesLines(colors=[colour], names=[name]), static=True)


def open_recording(path: str, topo: Topology, run_id: str) -> rr.RecordingStream:
    rec = rr.RecordingStream("agentd", recording_id=run_id)
    rec.save(path, default_blueprint=blueprint(topo))
    ids = list(topo.graph.ids)
    angles = [2 * math.pi * k / len(ids) for k in range(len(ids))]
    rec.log("graph", rr.GraphNodes(ids, labels=[f"agent {i}" for i in ids],
                                   colors=[_rgb(agent_colour(k)) for k in range(len(ids))],
                                   positions=[(100 * math.cos(a), 100 * math.sin(a))
                                              for a in angles]), static=True)
    rec.log("graph", rr.GraphEdges([(e.source, e.listener) for e in topo.graph.edges],
                                   graph_type="directed"), static=True)
    facts = run_facts(topo)
    rec.log("run", rr.AnyValues(**facts), static=True)
    rec.log("digest/run", rr.AnyValues(blake2b=facts_digest(facts)), static=True)
    _style_series(rec, topo)
    return rec


def run_facts(topo: Topology) -> dict:
    """What a plot or an export of the recording needs to know about the run (static
    `/run`): the laws and plants (name, distribution, version), every agent's series
    (`<entity>/<id>[/<k>]`, sample order) and its export column, the predicted point
    (nan: none), and the effective topology (after overrides) as TOML."""
    from agentd.core.graph import omega
    s = topo.settings
    predicted = topo.predicted_outputs()
    return {"name": topo.name, "order": s.order, "dt": s.dt, "t_end": s.t_end,
            "coupling": s.coupling, "execution": s.execution,
            **({"period": s.period} if s.execution == "realtime" else {}),
            "agents": list(topo.graph.ids),
            "outputs": list(topo.outputs),
            "predicted": math.nan if predicted is None else predicted[0],
            "omega": [float(w) for w in omega(topo.graph)],
            "laws": sorted({_named(a.law_name) for a in topo.agents}),
            "plants": sorted({_named(a.plant_name) for a in topo.agents}),
            "series": [e for a in topo.agents for _, e in series_columns(topo, a.id)],
            "columns": [k for a in topo.agents for k, _ in series_columns(topo, a.id)],
            "topology": topo.effective or "?",
            **({"notes": notes} if (notes := [f"{a.id}: {k} = {v:g}" for a in topo.agents
                                              for k, v in a.plant.notes().items()]) else {}),
            **({} if predicted is None else {      # (an empty list is not recorded)
                "predicted_outputs": list(predicted),
                "predicted_start": list(topo.predicted_outputs(0.0))})}


def _named(name) -> str:
    """"psillakis (agentd 0.2.0)": a plug-in's name, distribution and version."""
    return f"{name.name} ({name.distribution} {name.version})".replace(" ()", "").strip()


def batch_series(topo: Topology, batch: TelemetryBatch) -> list[tuple[str, np.ndarray]]:
    """(entity path, values) of every per-step entity of one telemetry batch."""
    cols = batch.columns
    out = [(entity, np.frombuffer(cols[key], dtype=np.float64))
           for key, entity in series_columns(topo, batch.agent)]
    out.append((f"dropped/{batch.agent}", np.full(batch.count, float(batch.dropped))))
    return out


def sim_time_ns(seconds: np.ndarray) -> np.ndarray:
    """Sample times t = step dt as whole nanoseconds, rounded (Rerun would truncate float
    seconds: t = 2.05 s became 2.049999999 s), so a recorded t reads back as the float
    nearest to round(t, 9)."""
    return np.rint(np.asarray(seconds) * 1e9).astype(np.int64).astype("timedelta64[ns]")


def log_batches(rec: rr.RecordingStream, topo: Topology, batches: list[TelemetryBatch],
                present: dict[str, set[int]] | None = None) -> int:
    """Write telemetry batches as columns, one `send_columns` per entity for all the
    batches given (a call costs ~0.4 ms whatever its length: 100-row calls wrote 0.24 M
    scalars/s on the 2-core VM, 2000-row calls 3.3 M), leaving out the (entity, step) rows
    in `present` (already in an earlier segment); returns the number of scalars written."""
    written = 0
    by_agent: dict[str, list[TelemetryBatch]] = {}
    for b in batches:
        by_agent.setdefault(b.agent, []).append(b)
    for group in by_agent.values():
        group.sort(key=lambda b: b.first)
        times = np.concatenate([np.frombuffer(b.columns["t"], dtype=np.float64)
                                for b in group])
        steps = np.concatenate([np.arange(b.first, b.first + b.count) for b in group])
        nanos = sim_time_ns(times)
        log_digests(rec, topo, group[0].agent,      # before the rows: a writer killed
                    [(b.first, b.count, batch_digest(b).hex())
                     for b in group if b.failure is None])    # between leaves no row
        series: dict[str, list[np.ndarray]] = {}    # without its digest
        for b in group:
            for path, values in batch_series(topo, b):
                series.setdefault(path, []).append(values)
        if _planar(topo):
            _log_path(rec, topo, group)
        for path, parts in series.items():
            values = np.concatenate(parts)
            have = present.get(path) if present else None
            keep = slice(None) if not have else np.array([s not in have for s in steps])
            if have and not keep.any():
                continue
            rec.send_columns(path, indexes=[rr.TimeColumn("sim_time", duration=nanos[keep]),
                                            rr.TimeColumn("step", sequence=steps[keep])],
                             columns=rr.Scalars.columns(scalars=values[keep]))
            written += len(steps[keep])
    return written


def _log_path(rec: rr.RecordingStream, topo: Topology, group: list[TelemetryBatch]) -> None:
    """A planar agent's path (x_0, x_1) over these batches as one line strip on
    `/plane/<id>` at their first step (the view shows every strip of the run)."""
    agent = group[0].agent
    xy = np.column_stack([np.concatenate([np.frombuffer(b.columns[f"x_{k}"]) for b in group])
                          for k in (0, 1)])
    if not len(xy):
        return
    index = list(topo.graph.ids).index(agent)
    rec.set_time("step", sequence=group[0].first)
    rec.set_time("sim_time", duration=group[0].first * topo.settings.dt)
    rec.log(f"plane/{agent}", rr.LineStrips2D([xy], colors=[_rgb(agent_colour(index))],
                                              labels=[f"agent {agent}"]))
    rec.reset_time()


def log_digests(rec: rr.RecordingStream, topo: Topology, agent: str,
                entries: list[tuple[int, int, str]]) -> None:
    """Batches' digests (telemetry_check.batch_digest) as (first step, steps, hex), on
    `/digest/<agent>` at each first step: agentd.formats.rrd.read checks the values
    against them, so a file damaged where Rerun's format has no checksum is refused
    instead of misread. (A failed agent's last, partial batch has none.)"""
    if not entries:
        return
    firsts = np.array([e[0] for e in entries], dtype=np.int64)
    rec.send_columns(f"digest/{agent}",
                     indexes=[rr.TimeColumn("sim_time",
                                            duration=sim_time_ns(firsts * topo.settings.dt)),
                              rr.TimeColumn("step", sequence=firsts)],
                     columns=rr.AnyValues.columns(blake2b=[e[2] for e in entries],
                                                  count=[e[1] for e in entries]))


def log_contents(rec: rr.RecordingStream, batches: dict[str, int]) -> None:
    """How many telemetry batches (digests) the recording holds per agent, written last:
    a whole recording that reads fewer (a damaged file the reader stopped in) is refused."""
    rec.log("digest/contents", rr.AnyValues(agents=list(batches),
                                            batches=list(batches.values())), static=True)


def log_failure(rec: rr.RecordingStream, topo: Topology, batch: TelemetryBatch) -> None:
    """Where and why an agent failed (its last batch's `failure`): a TextLog on
    `/failure/<id>` at the step after its last sample."""
    step = batch.first + batch.count
    at = sim_time_ns(np.array([step * topo.settings.dt]))
    rec.send_columns(f"failure/{batch.agent}",
                     indexes=[rr.TimeColumn("sim_time", duration=at),
                              rr.TimeColumn("step", sequence=[step])],
                     columns=rr.TextLog.columns(text=[f"agent {batch.agent}: {batch.failure}"],
                                                level=["ERROR"]))


def log_batch(rec: rr.RecordingStream, topo: Topology, batch: TelemetryBatch,
              present: dict[str, set[int]] | None = None) -> int:
    """One telemetry batch (log_batches)."""
    return log_batches(rec, topo, [batch], present)


def record_trajectory(path: str, traj) -> int:
    """Record a centralised trajectory (agentd.core.reference.Trajectory), same layout."""
    topo = traj.topology
    rec = open_recording(path, topo, f"simulate-{topo.name}")
    written = 0
    for agent_id, log in traj.samples.items():
        batch = TelemetryBatch(agent_id, 0, len(log), True, 0, log.columns)
        written += log_batch(rec, topo, batch)
    log_contents(rec, dict.fromkeys(traj.samples, 1))
    rec.flush()
    rec.disconnect()
    from agentd.formats.rrd import compact
    compact([Path(path)], path)            # compacted like an observer's recording
    return written
