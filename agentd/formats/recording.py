"""Rerun layout of a run: entity paths, the graph, a blueprint like the paper's figures, and
columnar writes of telemetry batches. Used by the observer and by `agentd simulate --record`.

Entities (one per signal and agent, timelines `sim_time` (seconds) and `step`):
  /x/<id> /v/<id> /z/<id> /s/<id> /theta_hat/<id>[/<k>] /zeta/<id> /N_zeta/<id> /u/<id>
  /dropped/<id>  malformed wire messages the agent has dropped so far
  /graph         GraphNodes + GraphEdges (directed, information flow j -> i when a_ij > 0)
"""

from __future__ import annotations

import math

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from agentd.core.control import signals_of
from agentd.core.samples import TelemetryBatch
from agentd.core.spec import Topology


def theta_paths(agent_id: str, n_params: int) -> list[str]:
    if n_params == 1:
        return [f"theta_hat/{agent_id}"]
    return [f"theta_hat/{agent_id}/{k}" for k in range(n_params)]


def signal_paths(topo: Topology, agent_id: str) -> list[str]:
    """Every per-step entity of one agent (what a complete recording must hold)."""
    names = [sig.entity for sig in signals_of(topo.settings.order)]
    n_params = topo.agent(agent_id).controller.n_params
    return [f"{n}/{agent_id}" for n in names] + theta_paths(agent_id, n_params)


def blueprint(topo: Topology) -> rrb.Blueprint:
    second = topo.settings.order == 2
    figures = [rrb.TimeSeriesView(origin="/x", name="positions x_i")]
    if second:
        figures.append(rrb.TimeSeriesView(origin="/v", name="velocities v_i"))
    figures += [rrb.TimeSeriesView(origin="/theta_hat", name="estimates theta_hat_i"),
                rrb.TimeSeriesView(origin="/zeta", name="Nussbaum parameters zeta_i")]
    details = [rrb.GraphView(origin="/graph", name="graph"),
               rrb.TimeSeriesView(origin="/z", name="PI consensus errors z_i")]
    if second:
        details.append(rrb.TimeSeriesView(origin="/s", name="filtered errors s_i"))
    details += [rrb.TimeSeriesView(origin="/N_zeta", name="N(zeta_i)"),
                rrb.TimeSeriesView(origin="/u", name="inputs u_i"),
                rrb.TimeSeriesView(origin="/dropped", name="dropped messages")]
    return rrb.Blueprint(rrb.Horizontal(rrb.Grid(*figures), rrb.Tabs(*details),
                                        column_shares=[3, 1]),
                         collapse_panels=True)


def open_recording(path: str, topo: Topology, run_id: str) -> rr.RecordingStream:
    rec = rr.RecordingStream("agentd", recording_id=run_id)
    rec.save(path, default_blueprint=blueprint(topo))
    ids = list(topo.graph.ids)
    angles = [2 * math.pi * k / len(ids) for k in range(len(ids))]
    rec.log("graph", rr.GraphNodes(ids, labels=[f"agent {i}" for i in ids],
                                   positions=[(100 * math.cos(a), 100 * math.sin(a))
                                              for a in angles]), static=True)
    rec.log("graph", rr.GraphEdges([(e.source, e.listener) for e in topo.graph.edges],
                                   graph_type="directed"), static=True)
    return rec


def batch_series(topo: Topology, batch: TelemetryBatch) -> list[tuple[str, np.ndarray]]:
    """(entity path, values) of every per-step entity of one telemetry batch."""
    cols = batch.columns
    out = [(f"{sig.entity}/{batch.agent}", np.frombuffer(cols[sig.name], dtype=np.float64))
           for sig in signals_of(topo.settings.order)]
    theta = np.frombuffer(batch.theta_hat, dtype=np.float64).reshape(batch.count, -1)
    out += [(path, theta[:, k]) for k, path in enumerate(theta_paths(batch.agent,
                                                                     batch.n_params))]
    out.append((f"dropped/{batch.agent}", np.full(batch.count, float(batch.dropped))))
    return out


def log_batch(rec: rr.RecordingStream, topo: Topology, batch: TelemetryBatch,
              present: dict[str, set[int]] | None = None) -> int:
    """Write one telemetry batch as columns, leaving out the (entity, step) rows in
    `present` (already in an earlier segment); returns the number of scalars written."""
    times = np.frombuffer(batch.columns["t"], dtype=np.float64)
    steps = np.arange(batch.first, batch.first + batch.count)
    written = 0
    for path, values in batch_series(topo, batch):
        have = present.get(path) if present else None
        keep = slice(None) if not have else np.array([s not in have for s in steps])
        if have and not keep.any():
            continue
        rec.send_columns(path, indexes=[rr.TimeColumn("sim_time", duration=times[keep]),
                                        rr.TimeColumn("step", sequence=steps[keep])],
                         columns=rr.Scalars.columns(scalars=values[keep]))
        written += len(steps[keep])
    return written


def record_trajectory(path: str, traj) -> int:
    """Record a centralised trajectory (agentd.core.reference.Trajectory), same layout."""
    topo = traj.topology
    rec = open_recording(path, topo, f"simulate-{topo.name}")
    written = 0
    for agent_id, log in traj.samples.items():
        batch = TelemetryBatch(agent_id, 0, len(log), log.n_params, True, 0, log.columns,
                               log.theta_hat)
        written += log_batch(rec, topo, batch)
    rec.flush()
    rec.disconnect()
    return written
