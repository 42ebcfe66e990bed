"""The Zenoh access-control policy of one host's hub, a pure function of the topology's
[hosts] table and the run id (README, "Security").

Each host's hub is a Zenoh router; the other hosts reach it over mutual TLS, so Zenoh knows
each link's certificate common name (CN = host name), and the local children reach it over
a Unix socket. Under default deny, what comes in (ingress) is allowed only as follows:

- a host (its CN on a TLS link; this host's own children on the Unix socket) may publish
  only its own agents' stage and telemetry keys, declare only their liveliness tokens
  (alive/agent/<id>, done/<id>), declare queryables and reply only under their served
  window and history keys;
- only the recording host may declare alive/observer and recorded/<id>;
- every authenticated host may subscribe, query and ask for liveliness within the run.

Everything within the run may go out (egress): the receiving hub applies its own policy.
"""

from __future__ import annotations

from agentd.core.spec import HostSpec, Topology
from agentd.formats import wire

LOCAL_LINKS = ("unixsock-stream",)
REMOTE_LINKS = ("tls",)
EVERY_MESSAGE = ("put", "delete", "declare_subscriber", "declare_queryable", "query",
                 "reply", "liveliness_token", "declare_liveliness_subscriber",
                 "liveliness_query")
READ_MESSAGES = ("declare_subscriber", "query", "declare_liveliness_subscriber",
                 "liveliness_query")


def hosts_of(topo: Topology, host: str) -> tuple[HostSpec, ...]:
    """The run's hosts; a topology without [hosts] is one host, `host`, running every
    agent and recording."""
    if topo.hosts:
        return topo.hosts
    return (HostSpec(host, topo.graph.ids, records=True),)


def host_rules(run: str, spec: HostSpec, all_agents: tuple[str, ...]) -> list[dict]:
    """What `spec` may send into a hub: its own agents' data, tokens and served keys."""
    rules = []
    own = spec.agents
    if own:
        rules.append(_rule(f"{spec.name}: publish", ["put"],
                           [k for a in own for k in (wire.stage_key(run, a),
                                                     wire.telemetry_key(run, a))]))
        served = [f"{k}/**" for a in own for k in (wire.window_key(run, a),
                                                    wire.history_key(run, a))]
        rules.append(_rule(f"{spec.name}: serve", ["declare_queryable", "reply"], served))
    tokens = [k for a in own for k in (wire.alive_key(run, a), wire.done_key(run, a))]
    if spec.records:
        tokens += [wire.observer_alive_key(run)]
        tokens += [wire.recorded_key(run, a) for a in all_agents]
    if tokens:
        rules.append(_rule(f"{spec.name}: tokens", ["liveliness_token"], tokens))
    return rules


def access_control(topo: Topology, run: str, host: str) -> dict:
    """The `access_control` section of host `host`'s hub configuration."""
    hosts = hosts_of(topo, host)
    if not any(h.name == host for h in hosts):
        raise ValueError(f"host {host!r} is not in the topology's [hosts] table")
    everything = f"agentd/{run}/**"
    rules = [_rule("read within the run", list(READ_MESSAGES), [everything]),
             _rule("send within the run", list(EVERY_MESSAGE), [everything], flow="egress")]
    subjects = [{"id": "every link", "link_protocols": list(LOCAL_LINKS + REMOTE_LINKS)}]
    policies = [{"id": "every link", "rules": [r["id"] for r in rules],
                 "subjects": ["every link"]}]
    ids = topo.graph.ids
    for spec in hosts:
        own = host_rules(run, spec, ids)
        rules += own
        subject = {"id": f"host {spec.name}", "cert_common_names": [spec.name],
                   "link_protocols": list(REMOTE_LINKS)}
        subjects.append(subject)
        names = [r["id"] for r in own]
        if spec.name == host:
            subjects.append({"id": "this host's processes", "link_protocols": list(LOCAL_LINKS)})
            policies.append({"id": "this host's processes", "rules": names,
                             "subjects": ["this host's processes", subject["id"]]})
        elif names:
            policies.append({"id": f"host {spec.name}", "rules": names,
                             "subjects": [subject["id"]]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


def _rule(rule_id: str, messages: list[str], keys: list[str], flow: str = "ingress") -> dict:
    return {"id": rule_id, "permission": "allow", "flows": [flow], "messages": messages,
            "key_exprs": keys}
