"""What the launcher decides, as pure functions of what it knows, so that each decision is
tested without starting a process: how this host's processes are linked (`plan_network`),
and what a finished run reports (`report`: status, exit code, lines, the JSON document).

The network plan. The hub is the rendezvous every local child reaches. The local links are
Unix sockets in a directory only this user can enter (0700), so no other local user can join
the run (loopback TCP with `local_links = "tcp"`). Secure mode: the hub is a router speaking
mutual TLS to other hosts under its access control. On a LAN or in secure mode the children
are clients of the hub as a router, so hosts are joined by hub-to-hub links only. Otherwise
they are peers, each listening on its own socket: up to MESH_LIMIT processes they meet at
the hub and link to each other by gossip; above it, on Unix sockets, they link along the
graph's edges only (the hub has no link: a full mesh of 64 would be 63 links per agent);
above it on loopback TCP, whose ports are not known in advance, they are the hub's clients.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace

from agentd.core.spec import Topology
from agentd.core.summary import (
    format_deadlines,
    format_links,
    format_table,
    format_window,
    summarize,
)
from agentd.formats import results as results_doc
from agentd.runtime.exit_codes import ExitCode
from agentd.runtime.placement import MESH_LIMIT, sparse_links
from agentd.runtime.zenoh_config import NetworkOptions

OBSERVER_LINK = "obs"


def agent_link(k: int) -> str:
    """The link name (socket file stem) of the k-th local agent."""
    return f"a{k}"


def needs_private_dir(net: NetworkOptions, local_links: str) -> bool:
    """Whether this host's links are Unix sockets in a private directory."""
    return bool(net.tls) or local_links == "unix"


@dataclass(frozen=True)
class NetworkPlan:
    """The hub's Zenoh options and each local child's, by link name."""

    hub: NetworkOptions
    children: dict[str, NetworkOptions] = field(default_factory=dict)

    def of(self, link: str) -> NetworkOptions:
        return self.children[link]


def plan_network(net: NetworkOptions, local_agents: Sequence[str],
                 edges: Iterable[tuple[str, str]], record: bool, *,
                 private_dir: str | None, loopback: str | None) -> NetworkPlan:
    """The links of this host's run. `net` is what the user asked for; `private_dir` the
    directory of the Unix sockets (when `needs_private_dir`), else `loopback` a free
    127.0.0.1 TCP endpoint for the hub; `edges` (source, listener) pairs of the graph."""
    def socket(link: str) -> str:
        return f"unixsock-stream/{private_dir}/{link}.sock"

    local = socket("hub") if private_dir else loopback
    if local is None:
        raise ValueError("plan_network: a private directory or a loopback endpoint")
    processes = len(local_agents) + (1 if record else 0)
    sparse = processes > MESH_LIMIT
    if sparse and private_dir and not (net.tls or net.is_lan):
        hub, common = NetworkOptions(listen=(local,), gossip=False), NetworkOptions(gossip=False)
    elif net.tls or net.is_lan or sparse:
        hub = replace(net, mode="router", gossip=False, extra_listen=(local,))
        common = NetworkOptions(connect=(local,), mode="client")
    else:
        hub, common = NetworkOptions(listen=(local,)), NetworkOptions(connect=(local,))
    links = [agent_link(k) for k in range(len(local_agents))]
    if record:
        links.append(OBSERVER_LINK)
    if not (private_dir and common.mode == "peer"):
        return NetworkPlan(hub, {link: common for link in links})
    linked = sparse_links(list(local_agents), list(edges)) if not common.gossip else None
    children = {}
    for link in links:
        connect: list[str] = []
        if linked is not None:        # the sparse mesh: the observer to every agent, agent
            # k to its graph neighbours started before it
            peers = (range(len(local_agents)) if link == OBSERVER_LINK
                     else linked[int(link[1:])])
            connect = [socket(agent_link(j)) for j in peers]
        children[link] = replace(common, listen=(*common.listen, socket(link)),
                                 connect=(*common.connect, *connect))
    return NetworkPlan(hub, children)


def where_we_looked(net: NetworkOptions, run_id: str) -> str:
    """What to say when the start barrier timed out: where this host looked for the rest."""
    looked = [f"listening on {', '.join(net.listen)}" if net.listen else "",
              f"connecting to {', '.join(net.connect)}" if net.connect else "",
              "multicast scouting on" if net.multicast else "",
              f"Zenoh config {net.config_file}" if net.config_file else ""]
    looked = [x for x in looked if x] or ["127.0.0.1 only (no LAN options given)"]
    return (f"the start barrier timed out. This host's hub was {'; '.join(looked)}. Every "
            f"host must run `agentd launch` with --run-id {run_id} and reach another host's "
            "--listen endpoint (see README, Running on a LAN).")


# -- the report ---------------------------------------------------------------------------

@dataclass(frozen=True)
class RunFacts:
    """What the launcher saw of a finished run."""

    run_id: str
    wall_s: float
    local_agents: tuple[str, ...]
    results: Mapping[str, dict]            # child -> its result event ("observer" too)
    failed: tuple[tuple[str, int], ...] = ()   # (child, exit code), in order of failure
    events: tuple[dict, ...] = ()          # every child's other events (non_finite, ...)
    silent: tuple[str, ...] = ()           # children silent when the run failed
    disk: tuple[str, ...] = ()             # run-directory problems, with whom they hit
    interrupted: bool = False
    split: bool = False                    # only part of the run is on this host
    where_we_looked: str = ""              # said when a start barrier timed out


@dataclass(frozen=True)
class Report:
    code: int
    status: str
    document: dict                         # the --json fields (results.document adds more)
    table: list[str] = field(default_factory=list)      # stdout
    warnings: list[str] = field(default_factory=list)   # stderr, "launcher: ..."

    @property
    def succeeded(self) -> bool:
        return self.status in ("reached", "not-reached", "completed")


def suspect(topo: Topology, observer: dict | None) -> list[str]:
    """The observer's conflicts (telemetry batches that differed from recorded ones:
    somebody else published on an agent's key) as reasons; none: []."""
    conflicts = (observer or {}).get("conflicts") or {}
    size = topo.deployment.telemetry_batch
    return [f"recording suspect: agent {a}: {len(ks)} telemetry batches differ from the "
            f"recorded ones (steps {ks[0] * size}-{ks[-1] * size + size - 1}); another "
            "process published on its key" for a, ks in sorted(conflicts.items()) if ks]


def report(topo: Topology, facts: RunFacts) -> Report:
    """The outcome of a run: failed if a child failed or did not report, else reached or not
    (or completed, when the summary is on another host), suspect if the recording is."""
    results, local = facts.results, facts.local_agents
    base = {"run_id": facts.run_id, "wall_s": facts.wall_s,
            "agents": {i: results[i] for i in local if i in results},
            "observer": results.get("observer")}
    if facts.interrupted:
        return Report(ExitCode.INTERRUPTED, "interrupted",
                      {**base, "reasons": ["interrupted by signal"]})
    observer = results.get("observer")
    if facts.failed or any(i not in results for i in local):
        names = ", ".join(f"{n} (exit {c})" for n, c in facts.failed) or "unknown"
        reasons = [f"agent {e['id']}: {e.get('what', 'state became non-finite')} at step "
                   f"{e['step']} (t = {e['t']:.6g} s)" for e in facts.events
                   if e.get("event") == "non_finite"]
        reasons = [*facts.disk, *reasons, *(f"{n} exited with code {c}" for n, c in facts.failed),
                   *facts.silent, *suspect(topo, observer)]
        warnings = [f"run failed: {reasons[0] if reasons else names}"]
        if any(c == ExitCode.START_TIMEOUT for _, c in facts.failed):
            warnings.append(facts.where_we_looked)
        return Report(ExitCode.CHILD_FAILED, "failed", {**base, "reasons": reasons},
                      warnings=warnings)
    finals: dict[str, tuple[float, ...]] = {}
    for a in topo.agents:
        if a.id in results:
            finals[a.id] = a.output_of(results[a.id]["state"])
        elif observer and observer["agents"][a.id]["final"]:
            final = observer["agents"][a.id]["final"]        # a remote agent, as recorded
            finals[a.id] = a.output_of(final["plant_state"])
    extra = {i: {**({"host": "here"} if facts.split else {}), "dropped": results[i]["dropped"],
                 "cpu_s": f"{results[i]['cpu_s']:.2f}",
                 "rss_MB": f"{results[i]['rss_mb']:.0f}"} for i in local}
    extra.update({i: {"host": "remote"} for i in finals if i not in local})
    summary, table = None, []
    if len(finals) == len(topo.agents):
        summary = summarize(topo, finals)
        table.append(format_table(summary, extra))
    else:
        table.append(f"{topo.name}: this host ran agents {', '.join(local) or 'none'}; "
                     "the summary is printed on the host that records")
        table += [f"  agent {i}: final state {results[i]['state'][:2]}" for i in local]
    table.append(f"wall time {facts.wall_s:.2f} s for {len(local)} agent processes, run id "
                 f"{facts.run_id}")
    windowed = {i: results[i] for i in local if "window" in results[i]}
    if windowed:
        table.append(format_window(windowed))
    realtime = None
    if topo.settings.execution == "realtime":
        deadlines = {i: {k: v for k, v in results[i]["realtime"].items() if k != "links"}
                     for i in local if "realtime" in results[i]}
        links = {name: r for i in local for name, r in
                 results[i].get("realtime", {}).get("links", {}).items()}
        realtime = {"period": topo.settings.period, "agents": deadlines, "links": links}
        table += [format_deadlines(deadlines), format_links(links, topo.settings.period)]
    if observer:
        table.append(f"recorded {observer['scalars']} scalars to {observer['path']}")
    reached = summary is None or summary["reached"]
    status = "reached" if summary and reached else "not-reached" if summary else "completed"
    doubts = suspect(topo, observer)
    code = ExitCode.OK if reached else ExitCode.NOT_REACHED
    if doubts:
        status, code = "suspect", ExitCode.CHILD_FAILED
    final_state = {i: results_doc.final(topo.outputs, finals[i],
                                        results[i]["state"] if i in results else None)
                   for i in finals}
    return Report(code, status, {**base, "summary": summary, "final_state": final_state,
                                 "reasons": doubts, "warnings": list(facts.disk),
                                 "realtime": realtime},
                  table=table, warnings=doubts)
