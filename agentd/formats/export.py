"""A recording as one table: a row per (agent, step), a column per signal (CSV or Parquet,
through the Arrow tables rerun-sdk already depends on).

Columns: `agent` (string), `step` (int64), `t` (float64 seconds, as recorded: whole
nanoseconds), then every scalar signal of the run's order (`x`, `v`, `z`, `s`, `zeta`,
`n_zeta`, `u`; float64, exactly the recorded values), `theta_hat` (l_i = 1) or
`theta_hat_0 .. theta_hat_{l-1}`, and `dropped`.
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa

from agentd.core.control import signals_of
from agentd.formats.rrd import Recording

FORMATS = ("csv", "parquet")


class ExportError(ValueError):
    pass


def table(rec: Recording) -> pa.Table:
    facts = rec.run
    if not facts:
        raise ExportError("not an agentd recording (no /run facts)")
    columns: dict[str, list] = {"agent": [], "step": [], "t": []}
    names = [(sig.name, sig.entity) for sig in signals_of(int(facts["order"]))]
    theta_width = max((rec.theta_entities(a) for a in facts["agents"]), key=len, default=[])
    theta_names = (["theta_hat"] if len(theta_width) <= 1
                   else [f"theta_hat_{k}" for k in range(len(theta_width))])
    for name in [n for n, _ in names] + theta_names + ["dropped"]:
        columns[name] = []
    for agent in facts["agents"]:
        key = f"x/{agent}"
        if key not in rec.series:
            continue
        steps = rec.steps(key)
        columns["agent"].append(np.full(len(steps), agent, dtype=object))
        columns["step"].append(steps)
        columns["t"].append(rec.times[key])
        for name, entity in names:
            columns[name].append(_aligned(rec, f"{entity}/{agent}", steps))
        thetas = rec.theta_entities(agent)
        for k, name in enumerate(theta_names):
            columns[name].append(_aligned(rec, thetas[k], steps) if k < len(thetas)
                                 else np.full(len(steps), np.nan))
        columns["dropped"].append(_aligned(rec, f"dropped/{agent}", steps))
    return pa.table({name: pa.array(np.concatenate(parts) if parts else [])
                     for name, parts in columns.items()})


def _aligned(rec: Recording, path: str, steps: np.ndarray) -> np.ndarray:
    if path not in rec.series:
        return np.full(len(steps), np.nan)
    got_steps, values = rec.series[path]
    if np.array_equal(got_steps, steps):
        return values
    out = np.full(len(steps), np.nan)
    index = np.searchsorted(steps, got_steps)
    ok = (index < len(steps)) & (steps[np.minimum(index, len(steps) - 1)] == got_steps)
    out[index[ok]] = values[ok]
    return out


def write(rec: Recording, path: str, fmt: str) -> int:
    """Write the table; returns the number of rows."""
    data = table(rec)
    if fmt == "csv":
        import pyarrow.csv as pacsv
        pacsv.write_csv(data, path)
    elif fmt == "parquet":
        import pyarrow.parquet as pq
        pq.write_table(data, path)
    else:
        raise ExportError(f"unknown format {fmt!r} (choose from {', '.join(FORMATS)})")
    return data.num_rows
