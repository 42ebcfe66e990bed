"""Sampled agents (execution = "realtime"), in process: the simulated twin against the
linear iteration it must be, the stability boundary of that iteration, the impairment draws,
and the refusals of bad realtime input."""

from __future__ import annotations

import numpy as np
import pytest

from agentd.core.impairments import Link, LinkModel, ticks_for, uniforms
from agentd.core.twin import simulate_sampled
from agentd.formats.topology import TopologyError, load

from conftest import ROOT, in_process

LINEAR = ROOT / "topologies" / "linear-consensus.toml"


def realtime(*sets: str, path=LINEAR):
    """The topology in realtime execution, with these --set overrides."""
    return load(path, overrides=["run.execution=realtime", *sets])


def laplacian_parts(topo) -> tuple[np.ndarray, np.ndarray]:
    ids = list(topo.graph.ids)
    a = np.zeros((len(ids), len(ids)))
    for e in topo.graph.edges:
        a[ids.index(e.listener), ids.index(e.source)] = e.weight
    return np.diag(a.sum(axis=1)), a


def iteration(topo, c: float, h: float, m: int, ticks: int) -> np.ndarray:
    """x_{k+1} = x_k - h c (D x_k - A x_{k-m}), x_{k} = x_0 for k < 0: (ticks + 1, N)."""
    d, a = laplacian_parts(topo)
    xs = [np.array([s.state0[0] for s in topo.agents])]
    for k in range(ticks):
        old = xs[max(k - m, 0)]
        xs.append(xs[k] - h * c * (d @ xs[k] - a @ old))
    return np.array(xs)


@pytest.mark.parametrize(("period", "delay", "m"), [(0.02, 0.02, 1), (0.02, 0.05, 3),
                                                     (0.05, 0.1, 2)])
def test_the_twin_of_linear_consensus_on_integrators_is_the_linear_iteration(period, delay,
                                                                              m):
    """Held input over the period, neighbour samples m = ceil(delay / h) ticks old, the
    own output fresh: exactly the iteration, to 1e-12, at every tick."""
    topo = realtime(f"run.period={period}", f"network.delay={delay}", "run.t_end=20.0")
    traj, stats = simulate_sampled(topo)
    h, ticks = topo.settings.period, topo.settings.n_steps // topo.settings.period_steps
    want = iteration(topo, 1.0, h, m, ticks)
    p = topo.settings.period_steps
    for k, a in enumerate(topo.agents):
        got = np.asarray(traj.samples[a.id].columns["x"])[::p]
        assert got.shape == (ticks + 1,)
        assert np.max(np.abs(got - want[:, k])) <= 1e-12, a.id
    ages = stats["1"]["2"].ages                       # -1 while the initial output stood in
    assert ages == {-1: m, m: ticks + 1 - m}


def companion_radius(topo, c: float, h: float) -> float:
    """The spectral radius of x_{k+1} = (I - h c D) x_k + h c A x_{k-1} without the
    consensus eigenvalue 1."""
    d, a = laplacian_parts(topo)
    n = len(d)
    top = np.hstack([np.eye(n) - h * c * d, h * c * a])
    bottom = np.hstack([np.eye(n), np.zeros((n, n))])
    eig = np.linalg.eigvals(np.vstack([top, bottom]))
    eig = np.delete(eig, np.argmin(np.abs(eig - 1.0)))
    return float(np.max(np.abs(eig)))


def boundary(topo, c: float = 1.0) -> float:
    """The largest stable h of the m = 1 iteration, by bisection on the radius."""
    lo, hi = 1e-3, 2.0
    assert companion_radius(topo, c, lo) < 1 < companion_radius(topo, c, hi)
    for _ in range(60):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if companion_radius(topo, c, mid) < 1 else (lo, mid)
    return lo


def test_a_sweep_over_the_period_finds_the_stability_boundary_within_5_percent():
    """m = 1 (delay = one period): the twin's final disagreement, over a grid of periods,
    turns from shrinking to growing where the iteration's companion matrix says."""
    topo = realtime()
    edge = boundary(topo)
    periods = [round(edge * f, 3) for f in np.linspace(0.8, 1.2, 17)]
    stable = {}
    for h in periods:
        point = realtime(f"run.dt={h}", f"run.period={h}", f"network.delay={h}",
                         f"run.t_end={h * 400}")
        traj, _ = simulate_sampled(point)
        final = [traj.final_state[a.id][0] for a in point.agents]
        stable[h] = max(final) - min(final) < 3.0            # it started at 3
    found = next(h for h in periods if not stable[h])
    assert all(stable[h] for h in periods if h < found)
    assert abs(found - edge) / edge <= 0.05, (found, edge, stable)


def test_every_fate_is_a_pure_function_of_seed_edge_and_tick():
    model = LinkModel(delay=0.03, jitter=0.02, loss=0.2)
    a, b = Link(model, 7, "2", "1", 0.01), Link(model, 7, "2", "1", 0.01)
    fates = [a.usable_at(k) for k in range(5000)]
    assert fates == [b.usable_at(k) for k in range(5000)]
    assert fates != [Link(model, 8, "2", "1", 0.01).usable_at(k) for k in range(5000)]
    lost = sum(f is None for f in fates) / len(fates)
    assert 0.18 < lost < 0.22
    delays = [f - k for k, f in enumerate(fates) if f is not None]
    # ceil((30 ms + [0, 20) ms) / 10 ms): 4 ticks for the first half of the jitter, then 5
    assert set(delays) == {4, 5} and 0.45 < delays.count(4) / len(delays) < 0.55
    assert uniforms(1, "a", "b", 3) == uniforms(1, "a", "b", 3) != uniforms(1, "b", "a", 3)
    assert ticks_for(0.05, 0.01) == 5 and ticks_for(0.051, 0.01) == 6


def test_bursty_loss_comes_in_bursts_at_the_chains_rate():
    """Gilbert-Elliott: p_enter 0.02, p_leave 0.2, all lost in the bad state: a stationary
    loss of 0.02 / 0.22 in bursts of mean length 1 / 0.2 = 5."""
    model = LinkModel(delay=0.01, loss_model="gilbert-elliott", p_enter=0.02, p_leave=0.2)
    link = Link(model, 3, "1", "2", 0.01)
    lost = [link.usable_at(k) is None for k in range(40_000)]
    assert abs(np.mean(lost) - 0.02 / 0.22) < 0.015
    runs, length = [], 0
    for x in lost:
        if x:
            length += 1
        elif length:
            runs.append(length)
            length = 0
    assert 4.0 < np.mean(runs) < 6.0
    again = Link(model, 3, "1", "2", 0.01)
    assert [again.usable_at(k) is None for k in range(0, 40_000, 7)] == lost[::7]


@pytest.mark.parametrize(("sets", "needle"), [
    (["network.delay=0.005"], "network.delay: must be at least one period (0.01 s)"),
    (["network.loss=1.0"], "network.loss: must be in [0, 1), got 1.0"),
    (["network.loss=-0.1"], "network.loss: must be in [0, 1)"),
    (["run.period=0.015"], "run.period: must be a whole number of steps dt=0.01"),
    (["run.period=0.07"], "run.t_end: must be a whole number of periods"),
    (["network.jitter_distribution=cauchy"], "network.jitter_distribution: must be one of"),
    (["network.seed=-1"], "network.seed: must be an integer"),
])
def test_bad_realtime_input_is_one_line_per_problem_and_exit_2(sets, needle):
    with pytest.raises(TopologyError, match=needle.replace("(", r"\(").replace(")", r"\)")
                       .replace("[", r"\[")):
        realtime(*sets)
    args = [a for s in ("run.execution=realtime", *sets) for a in ("--set", s)]
    done = in_process("check", LINEAR, *args)
    assert done.returncode == 2 and needle in done.stderr
    assert all(line.startswith("error: ") for line in done.stderr.splitlines())


def test_impairments_in_lockstep_mode_are_refused():
    done = in_process("check", LINEAR, "--set", "network.delay=0.05", "--set",
                      "run.period=0.02")
    assert done.returncode == 2
    lines = done.stderr.splitlines()
    assert len(lines) == 2, lines
    assert 'run.period: only with execution = "realtime"' in done.stderr
    assert 'network: impairments need execution = "realtime"' in done.stderr


def test_the_readmes_network_table_is_valid_and_means_what_it_says():
    import tomllib

    from agentd.formats.topology import parse

    from conftest import shipped
    text = (ROOT / "README.md").read_text()
    section = text[text.index("## Real time, delay and loss"):]
    block = section[section.index("```toml") + 7:section.index("```", section.index("```toml") + 7)]
    data = shipped(LINEAR)
    data["run"]["execution"] = "realtime"
    data.update(tomllib.loads(block))
    topo = parse(data, "readme")
    assert topo.network.seed == 7 and topo.network.default.delay == 0.05
    assert topo.network.default.loss == 0.1
    assert topo.network.link("4", "1").delay == 0.2 and topo.network.link("4", "1").loss == 0.1
    assert topo.network.link("2", "1").delay == 0.05


def test_check_says_how_a_realtime_run_samples_and_what_its_links_do():
    done = in_process("check", LINEAR, "--execution", "realtime", "--set", "run.period=0.02",
                      "--set", "network.delay=0.04", "--set", "network.loss=0.1",
                      "--set", 'network.links=[{from = "4", to = "1", delay = 0.2}]')
    assert done.returncode == 0, done.stderr
    assert ("realtime: period 0.02 s; links: delay 0.04 s, jitter 0 s (uniform), loss 0.1 "
            "(bernoulli), seed 0; 1 link(s) of their own") in done.stdout
