"""The windowed exchange (agentd.core.window): the window nodes over the in-memory network
compute the lockstep's floats, bit for bit, for both paper cases and both couplings, with
lost, reordered, delayed and duplicated messages and with crashed nodes restored from their
checkpoints (milliseconds per run, no processes)."""

from __future__ import annotations

from dataclasses import replace

import pytest

from agentd.core.closed_loop import NonFiniteState
from agentd.core.memory_network import Faults
from agentd.core.reference import simulate
from agentd.core.schedule import exchanges_per_run
from agentd.core.trajectory import collect
from agentd.core.window import FINAL, WindowMessage, build_window_node, windows_of
from agentd.core.window_network import WindowNetwork
from agentd.formats.topology import TopologyError, load, parse, with_overrides

from conftest import FIRST, ROOT, SECOND


def windowed(path, window=10, t_end=0.6, **changes):
    topo = with_overrides(load(path), t_end=t_end, exchange="window", window=window, **changes)
    return topo


def run_windows(topo, faults=None, **kw):
    nodes = {a.id: build_window_node(topo, a.id) for a in topo.agents}
    net = WindowNetwork(nodes, faults, **kw)
    net.run()
    return net, collect(topo, net.nodes)


def assert_bit_identical(traj, ref):
    assert traj.final_state == ref.final_state
    for i, log in ref.samples.items():
        assert list(log.columns) == list(traj.samples[i].columns)
        for k, col in log.columns.items():
            assert traj.samples[i].columns[k].tobytes() == col.tobytes(), (i, k)
            assert len(col) == ref.topology.settings.n_steps + 1


CASES = [(FIRST, "exact"), (FIRST, "hold"), (SECOND, "exact"), (SECOND, "hold")]
IDS = ["case1-exact", "case1-hold", "case2-exact", "case2-hold"]


@pytest.mark.parametrize("path,coupling", CASES, ids=IDS)
@pytest.mark.parametrize("window", [1, 7, 50])
def test_windows_compute_the_lockstep_floats(path, coupling, window):
    topo = windowed(path, window, coupling=coupling)
    net, traj = run_windows(topo)
    assert_bit_identical(traj, simulate(topo))
    node = next(iter(net.nodes.values()))
    assert len(node.iterations) == windows_of(topo.settings.n_steps, window)
    # finite convergence: never more iterations than exchange points in a window (+ the
    # detection's hops), and far fewer messages than the lockstep's one per point
    points = window * (4 if coupling == "exact" else 1) + 1
    assert max(node.iterations) <= points + len(topo.agents)
    if window == 50 or (window == 7 and coupling == "exact"):
        assert node.sent < exchanges_per_run(topo.settings.n_steps, coupling) / 2


@pytest.mark.parametrize("path,coupling", CASES, ids=IDS)
def test_windows_survive_lost_reordered_delayed_and_duplicated_messages(path, coupling):
    topo = windowed(path, 8, coupling=coupling)
    faults = Faults(reorder=True, delay=0.3, max_delay=4, duplicate=0.2, lose=0.2, seed=7)
    net, traj = run_windows(topo, faults)
    assert net.traffic.lost > 5 and net.traffic.recovered > 0
    assert_bit_identical(traj, simulate(topo))


@pytest.mark.parametrize("dim", [2, 3])
def test_vector_outputs_give_the_lockstep_floats_with_faults(tmp_path, dim):
    """The rendezvous in the plane (two outputs an agent) and in space (three: the general
    unpacking of a neighbour's values), six agents, with lost and reordered messages."""
    text = (ROOT / "topologies" / "rendezvous-2d.toml").read_text()
    if dim == 3:
        text = text.replace("dim = 2", "dim = 3").replace("x0 = [", "x0 = [0.5, ")
    path = tmp_path / f"rendezvous-{dim}d.toml"
    path.write_text(text)
    topo = windowed(path, 7, t_end=1.0)
    assert {len(a.plant.outputs) for a in topo.agents} == {dim}
    faults = Faults(reorder=True, delay=0.2, duplicate=0.1, lose=0.1, seed=3)
    net, traj = run_windows(topo, faults)
    assert net.traffic.lost > 5
    assert_bit_identical(traj, simulate(topo))


@pytest.mark.parametrize("path,coupling", CASES, ids=IDS)
def test_crashed_nodes_restored_from_checkpoints_give_the_same_floats(path, coupling):
    topo = windowed(path, 5, t_end=0.8, coupling=coupling, checkpoint_every=15)
    polls = {"n": 0}
    crashed = set()

    def crash(i, node):         # agents in turn, mid-window and at window starts
        polls["n"] += 1
        if polls["n"] % 37 == 0 and polls["n"] < 37 * 12:
            crashed.add(i)
            return True
        return False

    faults = Faults(reorder=True, lose=0.1, duplicate=0.1, seed=3)
    net, traj = run_windows(topo, faults, crash=crash,
                            rebuild=lambda i: build_window_node(topo, i))
    assert net.crashes >= 8 and len(crashed) == len(topo.agents) and net.checkpoints
    assert_bit_identical(traj, simulate(topo))


def test_a_snapshot_round_trips_at_a_window_start_only():
    topo = windowed(FIRST, 5, checkpoint_every=10)
    nodes = {a.id: build_window_node(topo, a.id) for a in topo.agents}
    net = WindowNetwork(nodes)
    net.run()
    snap = net.checkpoints["1"]
    fresh = build_window_node(topo, "1")
    fresh.restore(snap)
    assert fresh.snapshot() == snap
    fresh.poll()
    with pytest.raises(RuntimeError, match="window's start"):
        fresh.snapshot()
    with pytest.raises(ValueError, match="window snapshot"):
        build_window_node(with_overrides(topo, window=6), "1").restore(snap)


def test_a_second_publisher_with_other_values_is_a_conflict_and_junk_is_counted():
    topo = windowed(FIRST, 5)
    node = build_window_node(topo, "2")
    j = node.neighbours[0]
    zeros = (0,) * len(topo.agents)
    first = WindowMessage(0, 1, 0, b"\0" * 16 * 21, zeros, zeros)
    assert node.deliver(j, first) is None
    assert node.deliver(j, first) == "duplicate"
    assert node.deliver(j, first._replace(values=b"\1" * 16 * 21)) == "conflicting value"
    assert node.conflict is not None and node.conflict.sender == j
    assert node.deliver("nobody", first) == "unknown sender"
    assert node.deliver(j, first._replace(values=b"\0" * 7)) == "bad window message"
    assert node.deliver(j, first._replace(firsts=(1,))) == "bad window message"
    assert node.deliver(j, first._replace(window=5)) == "window too far ahead"
    # no window after the last: a message for one cannot end the last window
    last = build_window_node(windowed(FIRST, topo.settings.n_steps), "2")
    assert last.n_windows == 1
    assert last.deliver(j, first._replace(window=1, fixed=1)) == "window too far ahead"
    assert last.fixed_at is None
    assert node.deliver(j, first._replace(iteration=10**6)) == "iteration too far ahead"
    assert node.dropped == 7
    # A message dropped as too far ahead is no sign of a gap: it triggers no fetch.
    node.poll()
    assert node.missing() == (j, 0, 2) and not node.waits_after_gap(j)
    assert node.deliver(j, first._replace(iteration=3)) is None   # iteration 2 was lost
    assert node.waits_after_gap(j)


def test_a_node_holds_a_few_iterations_whole_and_recognises_older_ones_by_digest():
    """Forty iterations of one window: the node holds its neighbour's last two whole (and
    at most N + 2 of the next window), knows the older ones by digest: a replay is a
    duplicate, other values for one a conflict; a too-far iteration of the next window is
    dropped."""
    topo = windowed(FIRST, 5)
    node = build_window_node(topo, "2")
    (j,) = node.neighbours
    zeros = (0,) * len(topo.agents)

    def message(window, iteration, fill=b"\0"):
        return WindowMessage(window, iteration, 0, fill * 8 * 21, zeros, zeros)

    node.poll()
    for k in range(1, 40):
        assert node.deliver(j, message(0, k)) is None
        node.poll()
    assert node.n == 40 and node.held_messages == 1          # iteration 39, the input of 40
    assert node.deliver(j, message(0, 40)) is None
    assert node.held_messages == 2
    assert node.deliver(j, message(0, 3)) == "duplicate"
    assert node.conflict is None
    assert node.deliver(j, message(0, 3, b"\1")) == "conflicting value"
    assert node.conflict == (j, 0, 3)
    n = len(topo.agents)
    for k in range(1, n + 2):                        # an honest lead: N + 1 iterations
        assert node.deliver(j, message(1, k)) is None
    assert node.deliver(j, message(1, n + 2)) == "iteration too far ahead"
    assert node.held_messages == 2 + n + 1
    assert node.drop_reasons["stale iteration"] == 0 and node.dropped == 3


def test_a_final_message_lets_a_node_that_lost_everything_finish_the_window():
    """A node whose neighbours all moved on takes their final values and needs one
    iteration (what a restarted node does)."""
    topo = windowed(FIRST, 5)
    nodes = {a.id: build_window_node(topo, a.id) for a in topo.agents}
    WindowNetwork(nodes).run()
    late = build_window_node(topo, "1")
    late.poll()
    for j in late.neighbours:
        assert late.deliver(j, nodes[j].served(0, FINAL)) is None
    late.poll()
    assert late.iterations[0] == 2 and late.window.index == 1


def test_a_non_finite_state_stops_the_window_run_where_the_lockstep_stops(write_topology):
    from test_hostile_input import doc
    path = write_topology(doc(**{"agents.2.plant.phi": ["x**1000"], "agents.2.x0": 1.01,
                                 "run.t_end": 20.0}))
    topo = with_overrides(load(path), exchange="window", window=20)
    with pytest.raises(NonFiniteState) as lockstep:
        simulate(topo)
    with pytest.raises(NonFiniteState) as window:
        run_windows(topo)
    assert (window.value.agent, window.value.step) == (lockstep.value.agent,
                                                       lockstep.value.step)


@pytest.mark.parametrize("run,problem", [
    ({"exchange": "windows"}, "run.exchange: must be one of ('lockstep', 'window')"),
    ({"exchange": "window", "window": 0}, "run.window: must be an integer in 1..10000"),
    ({"window": 10}, 'run.window: only with exchange = "window"'),
    ({"exchange": "window", "execution": "realtime"}, 'exchange = "window" is an exact'),
])
def test_bad_exchange_settings_are_named(run, problem):
    import tomllib
    data = tomllib.loads(open(FIRST).read())
    data["run"].update(run)
    with pytest.raises(TopologyError) as err:
        parse(data, "t.toml")
    assert any(problem in line for line in err.value.problems), err.value.problems


def test_check_prints_the_exchange_and_the_cli_sets_it():
    from conftest import in_process
    done = in_process("check", FIRST, "--exchange", "window", "--window", "40")
    assert done.returncode == 0
    assert "execution lockstep, coupling exact, exchange window (40 steps per window)" \
        in done.stdout
    done = in_process("check", SECOND, "--coupling", "hold")
    assert "coupling hold, exchange lockstep (a message per exchange point)" in done.stdout
    done = in_process("check", FIRST, "--window", "40")
    assert done.returncode == 2 and 'only with exchange = "window"' in done.stderr


def test_window_settings_are_deployment_not_problem():
    topo = windowed(FIRST, 25)
    assert topo.deployment.exchange == "window" and topo.deployment.window == 25
    assert topo.settings == replace(load(FIRST).settings, t_end=0.6)
