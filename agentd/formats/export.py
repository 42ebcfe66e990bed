"""A recording as one table: a row per (agent, step), a column per recorded series (CSV or
Parquet, through the Arrow tables rerun-sdk already depends on).

Columns: `agent` (string), `step` (int64), `t` (float64 seconds, as recorded: whole
nanoseconds), then every series the run's agents declared, in their sample order (the
paper's law: `x`, `v`, `z`, `s`, `zeta`, `n_zeta`, `u`, `theta_hat` or `theta_hat_0 ..`;
a vector series `name_0 .. name_{d-1}`; float64, exactly the recorded values; empty where
an agent has no such series), and `dropped`.
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa

from agentd.formats.rrd import Recording

FORMATS = ("csv", "parquet")


class ExportError(ValueError):
    pass


def table(rec: Recording) -> pa.Table:
    facts = rec.run
    if not facts:
        raise ExportError("not an agentd recording (no /run facts)")
    per_agent = {agent: rec.agent_columns(agent) for agent in facts["agents"]}
    names: dict[str, None] = {}
    for pairs in per_agent.values():
        names.update((k, None) for k, _ in pairs)
    columns: dict[str, list] = {"agent": [], "step": [], "t": [], **{n: [] for n in names},
                                "dropped": []}
    for agent, pairs in per_agent.items():
        if not pairs or pairs[0][1] not in rec.series:
            continue
        steps = rec.steps(pairs[0][1])
        columns["agent"].append(np.full(len(steps), agent, dtype=object))
        columns["step"].append(steps)
        columns["t"].append(rec.times[pairs[0][1]])
        mine = dict(pairs)
        for name in names:
            columns[name].append(_aligned(rec, mine[name], steps) if name in mine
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
