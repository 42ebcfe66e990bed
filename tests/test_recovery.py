"""The one loss-recovery policy (agentd.core.recovery) shared by the in-memory network and
the agent process: when a node asks a sender's window, for which tags, and what it keeps."""

from __future__ import annotations

from agentd.core.memory_network import Faults, MemoryNetwork
from agentd.core.node import build_node
from agentd.core.recovery import Recovery, Request, answer
from agentd.core.schedule import tag_of
from agentd.formats.topology import load, with_overrides

from conftest import FIRST


def pair():
    """Agent 1 and its in-neighbour 2 (case 1), at t = 0, 2 fed its own inputs by a
    loss-free network run to 0.01 s so that its window holds values."""
    topo = with_overrides(load(FIRST), t_end=0.01)
    nodes = {a.id: build_node(topo, a.id) for a in topo.agents}
    MemoryNetwork(nodes).run()
    fresh = build_node(topo, "1")
    return fresh, nodes["2"]


def test_a_later_value_reveals_a_gap_asked_for_once_per_awaited_tag():
    receiver, sender = pair()
    recovery = Recovery(receiver, gap_chunk=16, stall_chunk=4)
    assert receiver.missing() == "2"               # the first point waits for agent 2
    assert recovery.after("2", receiver.tag) is None      # the awaited one: no gap
    later = sender.served(receiver.tag + 3)
    assert receiver.deliver("2", later) is None
    first = recovery.after("2", tag_of(later.step, later.stage))
    assert first == Request("2", receiver.tag, 16)
    assert recovery.after("2", receiver.tag + 5) is None  # the same gap: asked already
    assert recovery.stalled() == Request("2", receiver.tag, 4)


def test_an_answer_delivers_what_is_new_and_counts_only_that():
    receiver, sender = pair()
    recovery = Recovery(receiver)
    values = answer(sender, Request("2", receiver.tag, 6))
    tags = [tag_of(v.step, v.stage) for v in values]    # the exchanged ones among 6 tags
    assert tags == sorted(set(tags)) and len(tags) >= 4
    assert all(receiver.tag <= t < receiver.tag + 6 for t in tags)
    assert recovery.take("2", values[:2]) == values[:2] and recovery.recovered == 2
    assert recovery.take("2", values) == values[2:] and recovery.recovered == len(values)
    assert receiver.drop_reasons["duplicate tag"] == 2      # the repeats: dropped, not used
    assert answer(sender, Request("2", 10**9, 4)) == []     # beyond its window: nothing


def test_nobody_waiting_asks_nobody():
    receiver, _ = pair()
    topo = with_overrides(load(FIRST), t_end=0.01)
    nodes = {a.id: build_node(topo, a.id) for a in topo.agents}
    MemoryNetwork(nodes).run()
    assert Recovery(nodes["1"]).stalled() is None            # finished
    assert receiver.missing() is not None and Recovery(receiver).stalled() is not None


def test_the_in_memory_network_recovers_losses_by_gaps_before_it_stalls():
    topo = with_overrides(load(FIRST), t_end=0.05)
    nodes = {a.id: build_node(topo, a.id) for a in topo.agents}
    net = MemoryNetwork(nodes, Faults(lose=0.1, seed=9))
    net.run()
    assert net.traffic.lost > 0 and net.traffic.recovered >= net.traffic.lost
    assert sum(r.recovered for r in net.recovery.values()) == net.traffic.recovered
