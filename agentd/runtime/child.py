"""The protocol between the launcher and its children: a `ChildSpec` says everything one
agent or observer process needs (the topology and its overrides, the run, its own network
options), it crosses the process boundary in one encoding (JSON, `encode` / `decode`), and
`run_child` runs it.

A child started with exec is `python -m agentd.runtime.child ROLE NAME SPEC`; ROLE and NAME
are only there so that `ps` says who is who. A child forked from the zygote gets the same
spec through the zygote's socket, with the topology the zygote has already loaded.
`agentd agent` and `agentd observer` (a process run by hand) build a spec from their
command line and call `run_child` too.
"""

from __future__ import annotations

import json
import sys
from dataclasses import asdict, dataclass, field, replace
from typing import Any

from agentd.core.spec import Topology
from agentd.formats.topology import DEFAULT_LIMITS, Limits, TopologyError, load, with_overrides
from agentd.runtime.errors import InputError
from agentd.runtime.exit_codes import ExitCode
from agentd.runtime.faults import signal_plan
from agentd.runtime.keys import TlsFiles
from agentd.runtime.zenoh_config import NetworkOptions, ZenohConfigError, with_lease

SPEC_VERSION = 1
ROLES = ("agent", "observer")
DEFAULT_STALL_S = 30.0
GONE_PER_LEASE = 1.2          # the observer: an agent absent this many leases has left


@dataclass(frozen=True)
class TestFaults:
    """Test-only impairments inside a child (agentd.runtime.faults); none by default."""

    __test__ = False                 # not a pytest class
    drop_fraction: float = 0.0       # agents discard this share of received stage values
    publish_pause: float = 0.0       # agents hold every 16th own stage value this long
    observer_isolate: bool = False   # the observer loses every link once all agents run
    signals: tuple[tuple[str, int, str], ...] = ()   # (agent id or "observer", step, signal)
    lease_s: float = 0.0             # a Zenoh lease this short (0: Zenoh's own, 10 s)


@dataclass(frozen=True)
class ChildSpec:
    """One child process of a run: what it is, which problem, which run, which network."""

    role: str                                   # "agent" or "observer"
    topology: str                               # the topology file's path
    run_id: str
    agent_id: str | None = None                 # an agent: which one
    out: str | None = None                      # the observer: the recording to write
    record: bool = False                        # an agent: an observer takes part
    sets: tuple[str, ...] = ()                  # --set PATH=VALUE, in order
    changes: tuple[tuple[str, Any], ...] = ()   # typed [run] overrides (with_overrides)
    limits: Limits = DEFAULT_LIMITS
    start_timeout: float = 30.0
    stall_timeout: float = DEFAULT_STALL_S
    pace: float = 0.0                           # 0: unpaced
    run_dir: str | None = None
    resume: bool = False
    network: NetworkOptions = field(default_factory=NetworkOptions)
    faults: TestFaults = field(default_factory=TestFaults)

    @property
    def name(self) -> str:
        return f"agent {self.agent_id}" if self.role == "agent" else "observer"

    def argv(self, python: str = sys.executable) -> list[str]:
        """The command line of this child started with exec."""
        return [python, "-m", "agentd.runtime.child", self.role, self.agent_id or "-",
                encode(self)]


def encode(spec: ChildSpec) -> str:
    """The spec as one line of JSON (no NUL, no newline: it is a command-line argument)."""
    return json.dumps({"version": SPEC_VERSION, **asdict(spec)}, separators=(",", ":"))


def decode(text: str) -> ChildSpec:
    """The spec back from `encode`; ValueError names what is wrong."""
    try:
        data = json.loads(text)
    except ValueError as exc:
        raise ValueError(f"child spec: not JSON ({exc})") from None
    if not isinstance(data, dict) or data.pop("version", None) != SPEC_VERSION:
        raise ValueError(f"child spec: not version {SPEC_VERSION}")
    try:
        net = dict(data.pop("network"))
        tls = net.pop("tls", None)
        network = NetworkOptions(**{k: tuple(v) if isinstance(v, list) else v
                                    for k, v in net.items()},
                                 tls=TlsFiles(**tls) if tls else None)
        spec = ChildSpec(**{**data, "sets": tuple(data["sets"]),
                            "changes": tuple((str(k), v) for k, v in data["changes"]),
                            "limits": Limits(**data["limits"]),
                            "faults": _faults(data["faults"]), "network": network})
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"child spec: {exc}") from None
    if spec.role not in ROLES:
        raise ValueError(f"child spec: role {spec.role!r} is not one of {', '.join(ROLES)}")
    if (spec.role == "agent") != (spec.agent_id is not None) or (
            spec.role == "observer") != (spec.out is not None):
        raise ValueError("child spec: an agent needs agent_id, the observer out")
    return spec


def _faults(data: dict) -> TestFaults:
    signals = tuple((str(w), int(step), str(name)) for w, step, name in data.pop("signals", ()))
    return TestFaults(**data, signals=signals)


def load_topology(spec: ChildSpec) -> Topology:
    """The topology this child runs: the file, its --set overrides and [run] changes,
    validated exactly as the command line validates them (TopologyError)."""
    topo = load(spec.topology, spec.limits, spec.sets)
    return with_overrides(topo, spec.limits, **dict(spec.changes))


def run_child(spec: ChildSpec, topo: Topology | None = None) -> int:
    """Run one agent or the observer to its end; its exit code (agentd.runtime.exit_codes).
    `topo` is the spec's topology when the caller (the zygote) has loaded it already."""
    from agentd.runtime import lifecycle
    try:
        if topo is None:
            topo = load_topology(spec)
        if spec.faults.lease_s:
            spec = replace(spec, network=with_lease(spec.network, spec.faults.lease_s))
        if spec.role == "agent":
            return _agent(spec, topo)
        return _observer(spec, topo)
    except TopologyError as exc:
        problems = exc.problems
    except (InputError, ZenohConfigError) as exc:
        problems = [str(exc)]
    for problem in problems:
        lifecycle.say(f"error: {problem}")
    return ExitCode.BAD_INPUT


def _agent(spec: ChildSpec, topo: Topology) -> int:
    from agentd.runtime import agent
    if spec.agent_id not in topo.graph.ids:
        raise InputError(f"{spec.topology}: --id: no agent {spec.agent_id!r} in the file")
    opts = agent.AgentOptions(run_id=spec.run_id, record=spec.record,
                              start_timeout=spec.start_timeout, pace=spec.pace,
                              stall_timeout=spec.stall_timeout,
                              drop_fraction=spec.faults.drop_fraction,
                              publish_pause=spec.faults.publish_pause,
                              run_dir=spec.run_dir, resume=spec.resume,
                              signal_at=() if spec.resume else tuple(
                                  signal_plan(spec.faults.signals, spec.agent_id)),
                              tolerate_departures=(topo.deployment.restart == "on-failure"
                                                   or spec.resume))
    return agent.main(topo, spec.agent_id, opts, spec.network)


def _observer(spec: ChildSpec, topo: Topology) -> int:
    from agentd.runtime import observer
    opts = observer.ObserverOptions(run_id=spec.run_id, path=spec.out,
                                    start_timeout=spec.start_timeout, resume=spec.resume,
                                    isolate=spec.faults.observer_isolate,
                                    **({"gone_after_s": GONE_PER_LEASE * spec.faults.lease_s}
                                       if spec.faults.lease_s else {}),
                                    signal_at=() if spec.resume else tuple(
                                        signal_plan(spec.faults.signals, "observer")))
    return observer.main(topo, opts, spec.network)


def resumed(spec: ChildSpec) -> ChildSpec:
    """The same child, started again: it continues from its checkpoint."""
    return replace(spec, resume=True)


def main(argv: list[str]) -> int:
    """`python -m agentd.runtime.child ROLE NAME SPEC`."""
    if len(argv) != 3:
        print("usage: python -m agentd.runtime.child ROLE NAME SPEC (started by the "
              "launcher)", file=sys.stderr)
        return ExitCode.BAD_INPUT
    try:
        spec = decode(argv[2])
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return ExitCode.BAD_INPUT
    return run_child(spec)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
