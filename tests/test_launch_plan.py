"""The launcher's decisions as pure functions (agentd.runtime.launch_plan), without a
process: how this host's processes are linked, and what a finished run reports."""

from __future__ import annotations

import pytest

from agentd.core.reference import simulate
from agentd.formats.topology import load, with_overrides
from agentd.runtime.exit_codes import ExitCode
from agentd.runtime.keys import TlsFiles
from agentd.runtime.launch_plan import (
    RunFacts,
    needs_private_dir,
    plan_network,
    report,
    where_we_looked,
)
from agentd.runtime.placement import MESH_LIMIT
from agentd.runtime.zenoh_config import NetworkOptions

from conftest import FIRST

D = "/run/d"


def sock(link: str) -> str:
    return f"unixsock-stream/{D}/{link}.sock"


def chain(n: int) -> tuple[list[str], list[tuple[str, str]]]:
    ids = [str(k + 1) for k in range(n)]
    return ids, [(ids[k], ids[k + 1]) for k in range(n - 1)]


def test_one_machine_peers_meet_at_the_hub_each_on_its_own_socket():
    ids, edges = chain(4)
    plan = plan_network(NetworkOptions(), ids, edges, True, private_dir=D, loopback=None)
    assert plan.hub == NetworkOptions(listen=(sock("hub"),))
    assert set(plan.children) == {"a0", "a1", "a2", "a3", "obs"}
    for link, net in plan.children.items():
        assert net == NetworkOptions(connect=(sock("hub"),), listen=(sock(link),)), link
    assert needs_private_dir(NetworkOptions(), "unix")
    assert not needs_private_dir(NetworkOptions(), "tcp")


def test_loopback_tcp_children_connect_to_the_hub_and_listen_on_nothing_of_their_own():
    ids, edges = chain(3)
    hub = "tcp/127.0.0.1:4000"
    plan = plan_network(NetworkOptions(), ids, edges, False, private_dir=None, loopback=hub)
    assert plan.hub == NetworkOptions(listen=(hub,)) and set(plan.children) == {"a0", "a1",
                                                                                  "a2"}
    assert all(net == NetworkOptions(connect=(hub,)) for net in plan.children.values())
    with pytest.raises(ValueError):
        plan_network(NetworkOptions(), ids, edges, False, private_dir=None, loopback=None)


def test_above_the_mesh_limit_unix_peers_link_along_the_graph_only():
    ids, edges = chain(MESH_LIMIT + 1)
    plan = plan_network(NetworkOptions(), ids, edges, True, private_dir=D, loopback=None)
    assert plan.hub == NetworkOptions(listen=(sock("hub"),), gossip=False)
    first, second, observer = plan.of("a0"), plan.of("a1"), plan.of("obs")
    assert first == NetworkOptions(listen=(sock("a0"),), gossip=False)   # nobody before it
    assert second.connect == (sock("a0"),) and not second.gossip        # its neighbour
    assert observer.connect == tuple(sock(f"a{k}") for k in range(len(ids)))


def test_above_the_mesh_limit_over_tcp_the_children_are_clients_of_a_router_hub():
    ids, edges = chain(MESH_LIMIT + 1)
    hub = "tcp/127.0.0.1:4000"
    plan = plan_network(NetworkOptions(), ids, edges, False, private_dir=None, loopback=hub)
    assert plan.hub.mode == "router" and plan.hub.extra_listen == (hub,)
    assert all(n == NetworkOptions(connect=(hub,), mode="client")
               for n in plan.children.values())


@pytest.mark.parametrize("net", [
    NetworkOptions(listen=("tcp/10.0.0.1:7447",)),
    NetworkOptions(connect=("tcp/10.0.0.2:7447",), multicast=True),
    NetworkOptions(tls=TlsFiles("ca.pem", "h.pem", "h.key"), access="{}"),
])
def test_on_a_lan_or_in_secure_mode_the_hub_is_a_router_and_the_children_its_clients(net):
    ids, edges = chain(3)
    plan = plan_network(net, ids, edges, True, private_dir=D, loopback=None)
    assert plan.hub.mode == "router" and not plan.hub.gossip
    assert plan.hub.extra_listen == (sock("hub"),)
    assert (plan.hub.listen, plan.hub.connect, plan.hub.tls) == (net.listen, net.connect,
                                                                  net.tls)
    assert all(n == NetworkOptions(connect=(sock("hub"),), mode="client")
               for n in plan.children.values())


def test_a_start_timeout_says_where_this_host_looked():
    text = where_we_looked(NetworkOptions(listen=("tcp/10.0.0.1:7447",), multicast=True), "r7")
    assert "listening on tcp/10.0.0.1:7447; multicast scouting on" in text
    assert "--run-id r7" in text
    assert "127.0.0.1 only" in where_we_looked(NetworkOptions(), "r7")


# -- the report ---------------------------------------------------------------------------

@pytest.fixture(scope="module")
def short():
    """Case 1 to t = 1, not at consensus (1.0) and at consensus by a loose tolerance (200.0,
    as if run to the end)."""
    topo = with_overrides(load(FIRST), t_end=1.0)
    traj = simulate(topo)
    return {1.0: (topo, traj), 200.0: (with_overrides(topo, tolerance=10.0), traj)}


def agent_results(traj, ids) -> dict[str, dict]:
    return {i: {"event": "result", "id": i, "state": list(traj.final_state[i]), "dropped": 0,
                "cpu_s": 0.5, "rss_mb": 40.0} for i in ids}


def facts(topo, **kw) -> RunFacts:
    return RunFacts(**{"run_id": "r", "wall_s": 1.25, "local_agents": topo.graph.ids,
                       "results": {}, **kw})


def test_a_run_at_consensus_is_reached_and_one_short_of_it_not_reached(short):
    for t_end, status, code in ((200.0, "reached", ExitCode.OK),
                                (1.0, "not-reached", ExitCode.NOT_REACHED)):
        topo, traj = short[t_end]
        out = report(topo, facts(topo, results=agent_results(traj, topo.graph.ids)))
        assert (out.status, out.code, out.succeeded) == (status, code, True)
        assert out.document["summary"]["reached"] is (status == "reached")
        assert set(out.document["final_state"]) == set(topo.graph.ids)
        assert any("wall time 1.25 s for 4 agent processes, run id r" in x for x in out.table)
        assert out.warnings == []


def test_a_window_run_reports_its_iterations_messages_and_integrations(short):
    topo, traj = short[1.0]
    results = agent_results(traj, topo.graph.ids)
    for k, r in enumerate(results.values()):       # 400 steps each, 8 windows of 50
        r.update(steps=400, window={"size": 50, "windows": 8, "iterations_mean": 10.0 + k,
                                    "iterations_max": 14 + k, "messages": 100 + 20 * k,
                                    "computed_steps": 3600})
    out = report(topo, facts(topo, results=results))
    assert ("window exchange, W = 50 steps: 11.5 iterations per window (max 17), 0.33 "
            "messages per agent-step, each step integrated 9.0 times") in out.table
    lockstep = report(topo, facts(topo, results=agent_results(traj, topo.graph.ids)))
    assert not any("window exchange" in line for line in lockstep.table)


def test_a_failed_child_fails_the_run_naming_it_and_its_non_finite_state_first(short):
    topo, traj = short[1.0]
    results = agent_results(traj, ["1", "2", "3"])              # agent 4 never reported
    event = {"event": "non_finite", "id": "2", "step": 17, "t": 0.017,
             "what": "LawFailed: boom"}
    out = report(topo, facts(topo, results=results, failed=(("agent 4", -9),),
                             events=(event,), silent=("agent 3 had been silent",),
                             disk=("disk full: agent 1",)))
    assert (out.status, out.code, out.succeeded) == ("failed", ExitCode.CHILD_FAILED, False)
    assert out.document["reasons"] == [
        "disk full: agent 1", "agent 2: LawFailed: boom at step 17 (t = 0.017 s)",
        "agent 4 exited with code -9", "agent 3 had been silent"]
    assert out.warnings == ["run failed: disk full: agent 1"]
    missing = report(topo, facts(topo, results=results))       # nobody failed, one is missing
    assert missing.status == "failed" and missing.warnings == ["run failed: unknown"]


def test_a_start_timeout_adds_where_we_looked_and_an_interrupt_wins(short):
    topo, _ = short[1.0]
    out = report(topo, facts(topo, failed=(("agent 1", ExitCode.START_TIMEOUT),),
                             where_we_looked="looked here"))
    assert out.warnings[-1] == "looked here"
    stopped = report(topo, facts(topo, failed=(("agent 1", 3),), interrupted=True))
    assert (stopped.status, stopped.code) == ("interrupted", ExitCode.INTERRUPTED)
    assert stopped.document["reasons"] == ["interrupted by signal"]


def test_forged_telemetry_makes_a_finished_run_suspect(short):
    topo, traj = short[200.0]
    observer = {"event": "recorded", "scalars": 10, "path": "r.rrd",
                "conflicts": {"2": [3, 4]}, "agents": {}}
    out = report(topo, facts(topo, results={**agent_results(traj, topo.graph.ids),
                                            "observer": observer}))
    assert (out.status, out.code) == ("suspect", ExitCode.CHILD_FAILED)
    size = topo.deployment.telemetry_batch
    assert out.warnings == [f"recording suspect: agent 2: 2 telemetry batches differ from the "
                            f"recorded ones (steps {3 * size}-{5 * size - 1}); another "
                            "process published on its key"]
    assert "recorded 10 scalars to r.rrd" in out.table


def test_a_host_with_part_of_the_run_reports_completed_with_its_own_agents(short):
    topo, traj = short[1.0]
    out = report(topo, facts(topo, local_agents=("1", "2"), split=True,
                             results=agent_results(traj, ["1", "2"])))
    assert (out.status, out.code) == ("completed", ExitCode.OK)
    assert out.document["summary"] is None and set(out.document["final_state"]) == {"1", "2"}
    assert "this host ran agents 1, 2" in out.table[0]
