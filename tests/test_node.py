"""The pure agent node: its lockstep, drops, snapshot/restore and recovery, driven through the
in-memory network (milliseconds, no processes)."""

from __future__ import annotations

import json

import pytest

from agentd.core.memory_network import Deadlock, Faults, MemoryNetwork
from agentd.core.node import DROP_REASONS, AgentNode, StageValue, build_node
from agentd.core.reference import simulate
from agentd.core.schedule import (
    EXCHANGES,
    exchanges_among,
    exchanges_per_run,
    final_tag,
    point,
)
from agentd.formats.topology import load, with_overrides

from conftest import FIRST, SECOND

SHORT = {"t_end": 0.5}


def short(path, **changes):
    return with_overrides(load(path), **{**SHORT, **changes})


def exchange_points(topo) -> list[tuple[int, int]]:
    s = topo.settings
    return [(p.step, p.stage) for tag in range(final_tag(s.n_steps) + 1)
            if (p := point(tag, s.n_steps, s.coupling)).exchange]


def test_schedule_has_one_definition_with_a_final_signal_only_point():
    n = 3
    exact = [point(t, n, "exact") for t in range(final_tag(n) + 1)]
    assert [p.exchange for p in exact] == [True] * 13
    assert [p.integrate for p in exact] == [True] * 12 + [False]
    assert [p.sample for p in exact] == [s == 0 for s in [0, 1, 2, 3] * 3 + [0]]
    hold = [point(t, n, "hold") for t in range(final_tag(n) + 1)]
    assert [p.exchange for p in hold] == [True, False, False, False] * 3 + [True]
    assert EXCHANGES["hold"] == (True, False, False, False)
    assert exchanges_per_run(n, "exact") == 13 and exchanges_per_run(n, "hold") == 4


def test_a_chunk_of_tags_holds_as_many_values_as_it_has_exchange_points():
    """What a resumed agent expects from a full chunk of a sender's window (agent.py)."""
    n = 100                                                   # final tag 400
    assert exchanges_among(0, 64, n, "exact") == 64
    assert exchanges_among(0, 64, n, "hold") == 16
    assert exchanges_among(1, 64, n, "hold") == 16            # tags 4, 8, .., 64
    assert exchanges_among(3, 2, n, "hold") == 1 and exchanges_among(1, 3, n, "hold") == 0
    assert exchanges_among(390, 64, n, "exact") == 11         # 390..400, the final point
    assert exchanges_among(397, 64, n, "hold") == 1           # the final point only
    assert exchanges_among(401, 64, n, "exact") == 0
    for coupling in ("exact", "hold"):
        assert exchanges_among(0, final_tag(n) + 1, n, coupling) == \
            exchanges_per_run(n, coupling)


@pytest.mark.parametrize("path", [FIRST, SECOND])
@pytest.mark.parametrize("coupling", ["exact", "hold"])
def test_a_node_publishes_exactly_at_the_schedules_exchange_points(path, coupling):
    topo = short(path, coupling=coupling)
    nodes = {a.id: build_node(topo, a.id) for a in topo.agents}
    published: dict[str, list] = {i: [] for i in nodes}
    while not all(n.finished for n in nodes.values()):
        for i, node in nodes.items():
            for value in node.poll():
                published[i].append((value.step, value.stage))
                for _j, other in nodes.items():
                    if i in other.neighbours:
                        other.deliver(i, value)
    for i in nodes:
        assert published[i] == exchange_points(topo)


def two_agents():
    topo = short(FIRST)
    return topo, build_node(topo, "1")       # agent 1 listens to agents 2 and 4


def test_early_values_are_buffered_and_used_in_neighbour_order():
    _topo, node = two_agents()
    assert node.neighbours == ("2", "4")
    own = node.outgoing()
    assert (own.step, own.stage) == (0, 0) and node.outgoing() is None      # handed out once
    assert node.deliver("4", StageValue(0, 1, 7.0)) is None            # early: kept
    assert node.deliver("4", StageValue(0, 0, 3.0)) is None
    assert node.missing() == "2"
    assert node.deliver("2", StageValue(0, 0, 2.0)) is None
    assert node.missing() is None
    node.advance()
    assert node.tag == 1 and node.outgoing() is not None
    assert node.missing() == "2"                                             # 4's came early
    node.deliver("2", StageValue(0, 1, 5.0))
    assert node.missing() is None
    assert node.dropped == 0


def test_bad_deliveries_are_dropped_with_a_fixed_reason():
    _, node = two_agents()
    node.outgoing()
    for j in ("2", "4"):
        node.deliver(j, StageValue(0, 0, 1.0))
    node.advance()                                                            # now at tag 1
    assert node.deliver("2", StageValue(0, 0, 1.0)) == "stale tag"
    assert node.deliver("2", StageValue(10 ** 6, 0, 1.0)) == "tag too far ahead"
    assert node.deliver("2", StageValue(0, 2, 1.0)) is None
    assert node.deliver("2", StageValue(0, 2, 1.0)) == "duplicate tag"
    assert node.deliver("3", StageValue(0, 1, 1.0)) == "unknown sender"
    assert node.deliver("2", StageValue(0, 3, 1.0, 0.0)) == "wrong output size"   # (x, v)
    node.refuse("not msgpack")
    assert node.dropped == 6 and node.conflict is None
    assert set(DROP_REASONS) <= set(node.drop_reasons)
    assert {k: v for k, v in node.drop_reasons.items() if v} == {
        "stale tag": 1, "tag too far ahead": 1, "duplicate tag": 1, "unknown sender": 1,
        "wrong output size": 1,
        "not msgpack": 1}


@pytest.mark.parametrize("when", ["pending", "used"])
def test_two_different_values_for_one_tag_are_a_conflict_never_silent(when):
    _, node = two_agents()
    node.outgoing()
    node.deliver("2", StageValue(0, 0, 1.0))
    node.deliver("4", StageValue(0, 0, 1.0))
    if when == "used":
        node.advance()                      # the first value was used; the second is stale
    assert node.deliver("2", StageValue(0, 0, 1.5)) == "conflicting value"
    assert node.conflict == ("2", 0, 0)


def test_snapshot_restore_round_trips_bit_for_bit_mid_run():
    topo = short(SECOND, t_end=0.3)
    full = simulate(topo)
    nodes = {a.id: build_node(topo, a.id) for a in topo.agents}
    net = MemoryNetwork(nodes)
    # Run part way by hand, then snapshot every node through JSON (as a checkpoint file).
    for _ in range(37):
        for i, node in nodes.items():
            for value in node.poll():
                net._send(i, value)
    assert all(0 < n.tag < n.final for n in nodes.values())
    snaps = {i: json.loads(json.dumps(n.snapshot())) for i, n in nodes.items()}
    early = {i: n.take_batches() for i, n in nodes.items()}
    restored = {a.id: build_node(topo, a.id) for a in topo.agents}
    for i, node in restored.items():
        node.restore(snaps[i])
        assert json.loads(json.dumps(node.snapshot())) == snaps[i]
    MemoryNetwork(restored).run()
    for i, node in restored.items():
        assert node.state == full.final_state[i]
        xs = [x for b in early[i] + node.take_batches() for x in b.columns["x"]]
        assert xs == list(full.samples[i].columns["x"])


def test_restore_refuses_another_agents_snapshot():
    topo = short(FIRST)
    snap = build_node(topo, "1").snapshot()
    with pytest.raises(ValueError, match="not a snapshot of agent '2'"):
        build_node(topo, "2").restore(snap)


FAULTS = [
    Faults(reorder=True, seed=1),
    Faults(delay=0.3, max_delay=7, seed=2),
    Faults(duplicate=0.3, seed=3),
    Faults(lose=0.2, seed=4),
    Faults(reorder=True, delay=0.2, duplicate=0.2, lose=0.1, seed=5),
]


@pytest.mark.parametrize("faults", FAULTS, ids=lambda f: f"seed{f.seed}")
@pytest.mark.parametrize("path", [FIRST, SECOND])
@pytest.mark.parametrize("coupling", ["exact", "hold"])
def test_reordered_delayed_duplicated_and_lost_messages_change_nothing(faults, path,
                                                                       coupling):
    topo = short(path, coupling=coupling)
    clean = simulate(topo)
    nodes = {a.id: build_node(topo, a.id) for a in topo.agents}
    net = MemoryNetwork(nodes, faults)
    net.run()
    for i, node in nodes.items():
        assert node.state == clean.final_state[i]
    if faults.lose:
        assert net.traffic.lost > 0 and net.traffic.recovered >= net.traffic.lost
    if faults.duplicate:
        assert sum(n.drop_reasons["duplicate tag"] + n.drop_reasons["stale tag"]
                   for n in nodes.values()) > 0


def test_a_value_lost_beyond_the_window_is_a_deadlock_not_a_wrong_result():
    topo = short(FIRST)
    nodes = {a.id: AgentNode(a, topo.graph.in_neighbours(a.id), topo.settings,
                             window_steps=0) for a in topo.agents}
    # With no window to recover from, losing every message can only stop the run.
    with pytest.raises(Deadlock, match="waits for"):
        MemoryNetwork(nodes, Faults(lose=1.0)).run()
