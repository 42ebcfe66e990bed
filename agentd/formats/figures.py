"""The paper's figures from a recording, with matplotlib (an optional extra: `.[plot]`).

Figures (one file each, plus `overview`): positions x_i(t), velocities v_i(t) (order 2),
estimates theta_hat_i(t), Nussbaum parameters zeta_i(t), the consensus error
|x_i(t) - omega^T xbar| on a log axis, and the graph. One fixed colour per agent (the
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


PANELS = [
    # name, title, y label, entity prefix, order needed, log axis
    ("positions", "positions $x_i(t)$", "$x_i$", "x", 1, False),
    ("velocities", "velocities $v_i(t)$", "$v_i$", "v", 2, False),
    ("estimates", r"estimates $\hat\theta_i(t)$", r"$\hat\theta_i$", "theta_hat", 1, False),
    ("nussbaum", r"Nussbaum parameters $\zeta_i(t)$", r"$\zeta_i$", "zeta", 1, False),
    ("consensus_error", r"consensus error $|x_i(t) - \omega^T \bar x|$",
     r"$|x_i - \omega^T \bar x|$", "x", 1, True),
]


def _series(rec: Recording, prefix: str, agent: str) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """(label suffix, t, values) of one agent's entity (theta_hat may be a vector)."""
    path = f"{prefix}/{agent}"
    if path in rec.series:
        return [("", rec.times[path], rec.values(path))]
    parts = sorted((p for p in rec.series if p.startswith(path + "/")),
                   key=lambda p: int(p.rsplit("/", 1)[1]))
    return [(f"[{p.rsplit('/', 1)[1]}]", rec.times[p], rec.values(p)) for p in parts]


def _panel(ax, name: str, title: str, ylabel: str, prefix: str, log: bool,
           runs: list[tuple[str, Recording]]) -> None:
    for style, (label, rec) in zip(STYLES * 4, runs, strict=False):
        facts = rec.run
        for k, agent in enumerate(facts["agents"]):
            for suffix, t, y in _series(rec, prefix, agent):
                if name == "consensus_error":
                    y = np.abs(y - facts["predicted"])
                    y = np.where(y > 0, y, np.nan)          # log axis: exact zeros left out
                tag = f"agent {agent}{suffix}" + (f" ({label})" if len(runs) > 1 else "")
                ax.plot(t, y, style, color=agent_colour(k), linewidth=1.2, label=tag)
        for agent, t, _ in rec.failures:         # the run ends here: say so on the plot
            k = list(facts["agents"]).index(agent) if agent in facts["agents"] else 0
            ax.axvline(t, color=agent_colour(k), linestyle=(0, (2, 2)), linewidth=1.5,
                       label=f"agent {agent} failed, t = {t:.6g} s"
                             + (f" ({label})" if len(runs) > 1 else ""))
    ax.set_title(title)
    ax.set_xlabel("time $t$ [s]")
    ax.set_ylabel(ylabel)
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


def panels_for(order: int) -> list[tuple]:
    return [p for p in PANELS if order >= p[4]]


def file_names(fmt: str) -> list[str]:
    """Every file `plot` may write into its directory (for any order)."""
    return [f"{p[0]}.{fmt}" for p in PANELS] + [f"graph.{fmt}", f"overview.{fmt}"]


def plot(paths: list[str], out_dir: str | Path, fmt: str = "png") -> list[Path]:
    """Write the figures of one recording (or several, overlaid); returns the files."""
    from agentd.formats import rrd
    return plot_recordings([(p, rrd.checked(p, rrd.read(p))) for p in paths], out_dir, fmt)


def plot_recordings(recordings: list[tuple[str, Recording]], out_dir: str | Path,
                    fmt: str = "png") -> list[Path]:
    """`plot` of recordings already read: (path, recording) each."""
    plt = _pyplot()
    runs = [(Path(p).stem, rec) for p, rec in recordings]
    order = max(int(rec.run["order"]) for _, rec in runs)
    title = " vs ".join(f"{rec.run['name']} ({label})" for label, rec in runs) + failed_note(
        runs)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for name, ptitle, ylabel, prefix, _, log in panels_for(order):
        fig, ax = plt.subplots(figsize=(7, 4.2), layout="constrained")
        _panel(ax, name, ptitle, ylabel, prefix, log, runs)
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
    """Every panel and the graph in one figure (the README's picture)."""
    plt = plt or _pyplot()
    order = max(int(rec.run["order"]) for _, rec in runs)
    chosen = panels_for(order)
    cells = len(chosen) + 1
    cols = 2 if cells <= 4 else 3
    rows = -(-cells // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(5.2 * cols, 3.8 * rows), layout="constrained")
    axes = list(np.ravel(axes))
    for ax, (name, ptitle, ylabel, prefix, _, log) in zip(axes, chosen, strict=False):
        _panel(ax, name, ptitle, ylabel, prefix, log, runs)
    _graph(axes[len(chosen)], runs[0][1])
    for ax in axes[cells:]:
        ax.axis("off")
    facts = runs[0][1].run
    fig.suptitle(" vs ".join(f"{rec.run['name']} ({label})" for label, rec in runs)
                 + f": order {facts['order']}, {facts['coupling']} coupling, "
                   f"dt = {facts['dt']:g} s, $\\omega^T \\bar x$ = {facts['predicted']:.6g}"
                 + failed_note(runs))
    return fig


def _save(fig, path: Path, plt) -> Path:
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
