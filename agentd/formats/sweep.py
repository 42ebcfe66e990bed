"""`agentd sweep`'s grid and its results as files: `--set PATH=V1,V2,...` options expanded
into every combination, one row per grid point as CSV and Parquet, and the plots (each
metric against the parameter; a heat map per metric for two parameters)."""

from __future__ import annotations

import csv
import itertools
import math
from collections.abc import Sequence
from pathlib import Path

from agentd.core.metrics import METRICS

COUNTS = ("lost", "late", "skipped")
MAX_POINTS = 10_000


class GridError(ValueError):
    pass


def split_values(text: str) -> list[str]:
    """V1,V2,... at the commas outside brackets and quotes (a value may be a TOML array)."""
    out, depth, quote, start = [], 0, "", 0
    for k, ch in enumerate(text):
        if quote:
            quote = "" if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            out.append(text[start:k])
            start = k + 1
    out.append(text[start:])
    return [v.strip() for v in out]


def grid(sets: Sequence[str]) -> tuple[list[str], list[tuple[str, ...]]]:
    """The swept paths and every combination of their values, in the order given (the
    last path varies fastest)."""
    paths, values = [], []
    for item in sets:
        path, eq, raw = item.partition("=")
        path = path.strip()
        if not eq or not path:
            raise GridError(f"--set {item}: must be PATH=V1,V2,...")
        if path in paths:
            raise GridError(f"--set {item}: {path} is swept twice")
        vals = split_values(raw)
        if any(v == "" for v in vals):
            raise GridError(f"--set {item}: an empty value")
        paths.append(path)
        values.append(vals)
    if not paths:
        raise GridError("--set: give at least one PATH=V1,V2,... to sweep")
    points = list(itertools.product(*values))
    if len(points) > MAX_POINTS:
        raise GridError(f"--set: {len(points)} grid points, more than {MAX_POINTS}")
    return paths, points


def columns(paths: Sequence[str]) -> list[str]:
    return ["point", *paths, "status", *METRICS, *COUNTS, "reason"]


def write_csv(path: Path, paths: Sequence[str], rows: Sequence[dict]) -> None:
    with open(path, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=columns(paths))
        writer.writeheader()
        for row in rows:
            writer.writerow({k: "" if row.get(k) is None else row.get(k)
                             for k in columns(paths)})


def write_parquet(path: Path, paths: Sequence[str], rows: Sequence[dict]) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq
    data = {}
    for name in columns(paths):
        values = [row.get(name) for row in rows]
        if name in METRICS:
            data[name] = pa.array([math.nan if v is None else float(v) for v in values],
                                  pa.float64())
        elif name in (*COUNTS, "point"):
            data[name] = pa.array(values, pa.int64())
        else:
            data[name] = pa.array([None if v is None else str(v) for v in values],
                                  pa.string())
    pq.write_table(pa.table(data), path)


def number(text: str) -> float | None:
    try:
        value = float(text)
    except ValueError:
        return None
    return value if math.isfinite(value) else None


def plot(out_dir: Path, paths: Sequence[str], rows: Sequence[dict], fmt: str = "png"
         ) -> list[Path]:
    """Each metric against the first parameter (a line per value of the others), and for
    two parameters a heat map per metric. Needs matplotlib (the `plot` extra)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    written = []
    first, others = paths[0], list(paths[1:])
    xs = list(dict.fromkeys(row[first] for row in rows))
    numeric = all(number(x) is not None for x in xs)
    groups = list(dict.fromkeys(tuple(row[p] for p in others) for row in rows))
    for metric in (*METRICS, "lost"):
        fig, ax = plt.subplots(figsize=(6, 4), layout="constrained")
        for group in groups:
            chosen = [r for r in rows if tuple(r[p] for p in others) == group]
            x = [number(r[first]) if numeric else xs.index(r[first]) for r in chosen]
            y = [math.nan if r.get(metric) is None else float(r[metric]) for r in chosen]
            label = ", ".join(f"{p} = {v}" for p, v in zip(others, group, strict=True))
            ax.plot(x, y, marker="o", label=label or None)
        if not numeric:
            ax.set_xticks(range(len(xs)), xs)
        ax.set_xlabel(first)
        ax.set_ylabel(metric)
        if metric in ("final_error", "final_spread", "effort") and all(
                (r.get(metric) or 0) > 0 for r in rows if r.get(metric) is not None):
            ax.set_yscale("log")
        if others:
            ax.legend(fontsize="small")
        ax.grid(alpha=0.3)
        path = out_dir / f"{metric}.{fmt}"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)
    if len(paths) == 2:
        ys = list(dict.fromkeys(row[paths[1]] for row in rows))
        for metric in METRICS:
            grid_values = [[math.nan] * len(xs) for _ in ys]
            for r in rows:
                value = r.get(metric)
                grid_values[ys.index(r[paths[1]])][xs.index(r[first])] = (
                    math.nan if value is None else float(value))
            fig, ax = plt.subplots(figsize=(6, 4.5), layout="constrained")
            image = ax.imshow(grid_values, origin="lower", aspect="auto", cmap="viridis")
            ax.set_xticks(range(len(xs)), xs)
            ax.set_yticks(range(len(ys)), ys)
            ax.set_xlabel(first)
            ax.set_ylabel(paths[1])
            ax.set_title(metric)
            fig.colorbar(image, ax=ax)
            path = out_dir / f"{metric}_map.{fmt}"
            fig.savefig(path, dpi=110)
            plt.close(fig)
            written.append(path)
    return written
