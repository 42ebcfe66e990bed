"""The paper's figures from a recording, with matplotlib (an optional extra: `.[plot]`).

Figures (one file each, plus `overview`): one per series the run's agents declared (for
the paper's law: positions x_i(t), velocities v_i(t) (order 2), estimates theta_hat_i(t),
Nussbaum parameters zeta_i(t), gains N(zeta_i), inputs u_i, errors z_i, s_i), the consensus
error |x_i(t) - x*(t)| on a log axis where the law predicts a point (x* dashed on the
positions), the paths in the plane for planar agents, and the graph. One fixed colour per agent (the
recording's, agentd.formats.recording.agent_colour). Given several recordings, each figure
overlays them: solid lines for the first, dashed, dotted, ... for the others. Headless
(Agg backend).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from agentd.formats.recording import agent_colour
from agentd.formats.rrd import Recording

FORMATS = ("png", "svg", "pdf")
STYLES = ("-", "--", ":", "-.")


class PlotUnavailable(RuntimeError):
    pass


def _pyplot():
    try:
        import matplotlib
    except ImportError:
        raise PlotUnavailable("agentd plot needs matplotlib: pip install -e '.[plot]'") from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


# The paper's figures, named: (file name, title, y label) by entity prefix. Any other
# declared series gets a panel named after its entity.
KNOWN = {
    "x": ("positions", "positions $x_i(t)$", "$x_i$"),
    "v": ("velocities", "velocities $v_i(t)$", "$v_i$"),
    "theta_hat": ("estimates", r"estimates $\hat\theta_i(t)$", r"$\hat\theta_i$"),
    "zeta": ("nussbaum", r"Nussbaum parameters $\zeta_i(t)$", r"$\zeta_i$"),
    "N_zeta": ("nussbaum_gain", r"Nussbaum gains $N(\zeta_i(t))$", r"$N(\zeta_i)$"),
    "u": ("inputs", "control inputs $u_i(t)$", "$u_i$"),
    "z": ("pi_errors", "PI consensus errors $z_i(t)$", "$z_i$"),
    "s": ("filtered_errors", "filtered errors $s_i(t)$", "$s_i$"),
    "late": ("wake_lateness", "realtime: how late each controller woke [s]", "lateness [s]"),
    "missed": ("missed_ticks", "realtime: ticks missed (u held)", "missed"),
    "age": ("sample_age", "realtime: age of the neighbours' samples in use [ticks]", "ticks"),
}
NOTED = ("N_zeta", "u")    # panels whose legends show the plant's notes (sign b_i)
ERROR = ("consensus_error", r"consensus error $|x_i(t) - x^*(t)|$", r"$|x_i - x^*|$")
PLANE = ("plane", "paths in the plane $(x_{i,0}, x_{i,1})$", "$x_{i,1}$")


def panels(rec: Recording) -> list[tuple[str, str, str, str]]:
    """(file name, title, y label, entity prefix) of every figure of a recording: one per
    declared series, the consensus error where the law predicts a point, the plane for
    planar agents."""
    prefixes = list(dict.fromkeys(e.split("/")[0] for e in rec.run.get("series", [])))
    out = [(*KNOWN.get(p, (_file_name(p), f"${p}_i(t)$", f"${p}_i$")), p) for p in prefixes]
    if rec.run.get("predicted_outputs"):
        out.append((*ERROR, "x"))
    if any(e.startswith("x/") and e.endswith("/1") and e.count("/") == 2
           for e in rec.run.get("series", [])) and "x" in prefixes:
        out.append((*PLANE, "plane"))
    return out


def _file_name(prefix: str) -> str:
    return "".join(c if c.isalnum() or c in "_-" else "_" for c in prefix) or "series"


def _series(rec: Recording, prefix: str, agent: str) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """(label suffix, t, values) of one agent's series (a vector: one per component)."""
    out = []
    for entity in rec.agent_series(agent):
        parts = entity.split("/")
        if parts[0] == prefix and entity in rec.series:
            suffix = f"[{parts[2]}]" if len(parts) == 3 else ""
            out.append((suffix, rec.times[entity], rec.values(entity)))
    return out


def _predicted(facts: dict, t: np.ndarray, k: int) -> np.ndarray:
    """The predicted point of output component k at times t: affine in t between the
    recorded values at 0 and t_end (constant for psillakis and linear-consensus, the
    drift t omega^T v(0) for second-order-consensus)."""
    end = facts["predicted_outputs"][k]
    start = (facts.get("predicted_start") or facts["predicted_outputs"])[k]
    return start + (end - start) * t / facts["t_end"]


def _panel(ax, name: str, title: str, ylabel: str, prefix: str, log: bool,
           runs: list[tuple[str, Recording]]) -> None:
    for style, (label, rec) in zip(STYLES * 4, runs, strict=False):
        facts = rec.run
        for k, agent in enumerate(facts["agents"]):
            if name == PLANE[0]:
                xy = [v for suffix, _, v in _series(rec, "x", agent)][:2]
                if len(xy) == 2:
                    tag = f"agent {agent}" + (f" ({label})" if len(runs) > 1 else "")
                    ax.plot(xy[0], xy[1], style, color=agent_colour(k), linewidth=1.2,
                            label=tag)
                    ax.plot(xy[0][-1:], xy[1][-1:], "o", color=agent_colour(k))
                continue
            note = ", ".join(n.split(": ", 1)[1] for n in facts.get("notes", [])
                             if n.split(": ", 1)[0] == agent) if prefix in NOTED else ""
            for c, (suffix, t, y) in enumerate(_series(rec, prefix, agent)):
                if name == ERROR[0]:
                    y = np.abs(y - _predicted(facts, t, c))
                    y = np.where(y > 0, y, np.nan)          # log axis: exact zeros left out
                tag = (f"agent {agent}{suffix}" + (f" ({note})" if note else "")
                       + (f" ({label})" if len(runs) > 1 else ""))
                ax.plot(t, y, style, color=agent_colour(k), linewidth=1.2, label=tag)
        if (prefix == "x" and name != ERROR[0] and facts.get("predicted_outputs")
                and rec is runs[0][1]):
            positions = sum(1 for e in rec.agent_series(facts["agents"][0])
                            if e.split("/")[0] == "x")
            t = np.array([0.0, facts["t_end"]])
            for c in range(positions):
                ax.plot(t, _predicted(facts, t, c), "--", color="0.3", linewidth=1.0,
                        label="predicted" if c == 0 else None)
        for agent, t, _ in rec.failures:         # the run ends here: say so on the plot
            if name == PLANE[0]:
                continue
            k = list(facts["agents"]).index(agent) if agent in facts["agents"] else 0
            ax.axvline(t, color=agent_colour(k), linestyle=(0, (2, 2)), linewidth=1.5,
                       label=f"agent {agent} failed, t = {t:.6g} s"
                             + (f" ({label})" if len(runs) > 1 else ""))
    ax.set_title(title)
    ax.set_xlabel("$x_{i,0}$" if name == PLANE[0] else "time $t$ [s]")
    ax.set_ylabel(ylabel)
    if name == PLANE[0]:
        ax.set_aspect("equal", adjustable="datalim")
    if log:
        ax.set_yscale("log")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize="small", ncol=2 if len(ax.lines) > 6 else 1)


def _graph(ax, rec: Recording) -> None:
    facts = rec.run
    ids = list(facts["agents"])
    angle = {a: math.pi / 2 - 2 * math.pi * k / len(ids) for k, a in enumerate(ids)}
    pos = {a: (math.cos(angle[a]), math.sin(angle[a])) for a in ids}
    edges = rec.static.get("graph", {}).get("GraphEdges:edges", [[]])[0]
    for e in edges:
        (x0, y0), (x1, y1) = pos[e["first"]], pos[e["second"]]
        ax.annotate("", xy=(x1, y1), xytext=(x0, y0),
                    arrowprops={"arrowstyle": "-|>", "color": "0.35", "lw": 1.2,
                                "shrinkA": 14, "shrinkB": 14,
                                "connectionstyle": "arc3,rad=0.12"})
    for k, a in enumerate(ids):
        ax.plot(*pos[a], "o", markersize=22, color=agent_colour(k))
        ax.text(*pos[a], a, ha="center", va="center", color="white", fontweight="bold")
    omega = ", ".join(f"{w:.4g}" for w in facts["omega"])
    ax.set_title(f"graph: j $\\to$ i when i listens to j\n$\\omega$ = [{omega}]")
    ax.set_xlim(-1.4, 1.4)
    ax.set_ylim(-1.4, 1.4)
    ax.set_aspect("equal")
    ax.axis("off")


def file_names(runs: list[tuple[str, Recording]], fmt: str) -> list[str]:
    """Every file `plot` writes into its directory for these recordings."""
    names = {p[0]: None for _, rec in runs for p in panels(rec)}
    return [f"{n}.{fmt}" for n in names] + [f"graph.{fmt}", f"overview.{fmt}"]


def plot(paths: list[str], out_dir: str | Path, fmt: str = "png") -> list[Path]:
    """Write the figures of one recording (or several, overlaid); returns the files."""
    from agentd.formats import rrd
    return plot_recordings([(p, rrd.checked(p, rrd.read(p))) for p in paths], out_dir, fmt)


def _chosen(runs: list[tuple[str, Recording]]) -> list[tuple[str, str, str, str]]:
    chosen: dict[str, tuple] = {}
    for _, rec in runs:
        for p in panels(rec):
            chosen.setdefault(p[0], p)
    return list(chosen.values())


def plot_recordings(recordings: list[tuple[str, Recording]], out_dir: str | Path,
                    fmt: str = "png") -> list[Path]:
    """`plot` of recordings already read: (path, recording) each."""
    plt = _pyplot()
    runs = [(Path(p).stem, rec) for p, rec in recordings]
    title = " vs ".join(f"{rec.run['name']} ({label})" for label, rec in runs) + failed_note(
        runs)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for name, ptitle, ylabel, prefix in _chosen(runs):
        fig, ax = plt.subplots(figsize=(7, 4.2), layout="constrained")
        _panel(ax, name, ptitle, ylabel, prefix, name == ERROR[0], runs)
        fig.suptitle(title, fontsize="medium")
        written.append(_save(fig, out / f"{name}.{fmt}", plt))
    fig, ax = plt.subplots(figsize=(4.5, 4.5), layout="constrained")
    _graph(ax, runs[0][1])
    written.append(_save(fig, out / f"graph.{fmt}", plt))
    written.append(_save(overview(runs, plt), out / f"overview.{fmt}", plt))
    return written


def failed_note(runs: list[tuple[str, Recording]]) -> str:
    """Title lines naming where and why agents failed (the first three), or ''."""
    lines = [f"\nfailed at t = {t:.6g} s: {text}" for _, rec in runs
             for _, t, text in rec.failures[:3]]
    return "".join(lines).replace("$", r"\$")


def overview(runs: list[tuple[str, Recording]], plt=None):
    """Every panel and the graph in one figure (the README's picture), without an empty
    cell: the last row's panels are widened to fill it."""
    plt = plt or _pyplot()
    chosen = _chosen(runs)
    cells = len(chosen) + 1
    cols = min(3, cells) if cells != 4 else 2
    rows = -(-cells // cols)
    last = cells - cols * (rows - 1)
    fig = plt.figure(figsize=(5.2 * cols, 3.8 * rows), layout="constrained")
    grid = fig.add_gridspec(rows, cols * last)
    axes = []
    for k in range(cells):
        row, col = divmod(k, cols)
        span = cols if row == rows - 1 else last       # the last row: `last` wider cells
        axes.append(fig.add_subplot(grid[row, col * span:(col + 1) * span]))
    for ax, (name, ptitle, ylabel, prefix) in zip(axes, chosen, strict=False):
        _panel(ax, name, ptitle, ylabel, prefix, name == ERROR[0], runs)
    _graph(axes[len(chosen)], runs[0][1])
    facts = runs[0][1].run
    point = facts.get("predicted_outputs") or []
    fig.suptitle(" vs ".join(f"{rec.run['name']} ({label})" for label, rec in runs)
                 + f": {', '.join(facts.get('laws') or ['psillakis'])}, "
                   + (f"sampled every {facts['period']:g} s"
                      if facts.get("execution") == "realtime"
                      else f"{facts['coupling']} coupling")
                   + f", dt = {facts['dt']:g} s"
                 + (f", predicted $x^*$ = {point[0]:.6g}" if point else "")
                 + failed_note(runs))
    return fig


def _save(fig, path: Path, plt) -> Path:
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
