"""Command line: `agentd launch | simulate | check | agent | observer`.

Every input is validated here, before any process starts: a bad topology, override, path or
Zenoh config prints one message per problem and exits with code 2.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from agentd.core.spec import Topology
from agentd.formats.topology import ID_PATTERN, TopologyError, load, with_overrides
from agentd.runtime.zenoh_config import NetworkOptions, ZenohConfigError, build

EXIT_BAD_INPUT = 2
OVERRIDES = ("dt", "t_end", "tolerance", "coupling")


class InputError(Exception):
    pass


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="agentd", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)

    def common(sp: argparse.ArgumentParser, net: bool = True) -> None:
        sp.add_argument("topology", help="topology file (TOML)")
        g = sp.add_argument_group("overrides of the file's [run] settings")
        g.add_argument("--dt", help="RK4 step [s]")
        g.add_argument("--t-end", dest="t_end", help="end time [s]")
        g.add_argument("--tolerance", help="consensus tolerance on max|x_i - omega^T xbar|")
        g.add_argument("--coupling", help="exact (default: exchange at every RK4 stage) or hold "
                       "(exchange once per step, zero-order hold)")
        if net:
            z = sp.add_argument_group("Zenoh (default: 127.0.0.1 only, multicast off)")
            z.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                           help="endpoint to connect to, e.g. tcp/10.0.0.2:7447 (repeatable)")
            z.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                           help="endpoint to listen on (repeatable)")
            z.add_argument("--zenoh-config", metavar="FILE",
                           help="a Zenoh JSON5 config file used instead of agentd's defaults")
            z.add_argument("--multicast", action="store_true",
                           help="discover other hosts by multicast scouting (opt-in, LAN)")
            z.add_argument("--zenoh-mode", choices=["peer", "client", "router"],
                           default="peer", help=argparse.SUPPRESS)

    def child(sp: argparse.ArgumentParser) -> None:
        sp.add_argument("--run-id", required=True)
        sp.add_argument("--start-timeout", type=float, default=30.0)

    sp = sub.add_parser("launch", help="run every agent as its own process (+ observer)")
    common(sp)
    sp.add_argument("--record", metavar="RRD", help="record the run to this .rrd file")
    sp.add_argument("--json", metavar="FILE", help="write the summary and results as JSON")
    sp.add_argument("--run-id", help="run id in key expressions (default: generated)")
    sp.add_argument("--start-timeout", type=float, default=30.0,
                    help="seconds to wait for every process to be present (default 30)")
    sp.add_argument("--quiet", action="store_true", help="no progress lines")
    sp.add_argument("--agents", metavar="IDS",
                    help="start only these agents here, comma-separated ('none' for none): "
                         "the rest of the run is on other hosts (needs --run-id)")
    sp.add_argument("--expect-observer", action="store_true",
                    help="the run is recorded on another host: wait for its observer")

    sp = sub.add_parser("simulate", help="centralised reference solver, one process, no Zenoh")
    common(sp, net=False)
    sp.add_argument("--record", metavar="RRD", help="record the trajectory to this .rrd file")
    sp.add_argument("--json", metavar="FILE", help="write the summary and final states as JSON")
    sp.add_argument("--solver", choices=["reference", "vectorised"], default="reference",
                    help="reference: per-agent stage machines, bit-identical to a distributed "
                         "run (default); vectorised: numpy over all agents, for large N")

    sp = sub.add_parser("check", help="validate a topology and print its graph facts")
    common(sp, net=False)

    sp = sub.add_parser("agent", help="(internal) one agent process")
    common(sp)
    child(sp)
    sp.add_argument("--id", required=True)
    sp.add_argument("--record", action="store_true", help="an observer takes part")

    sp = sub.add_parser("observer", help="(internal) the recording process")
    common(sp)
    child(sp)
    sp.add_argument("--out", required=True, metavar="RRD")
    return p


def _topology(args: argparse.Namespace) -> Topology:
    topo = load(args.topology)
    changes: dict[str, object] = {}
    for key in OVERRIDES:
        raw = getattr(args, key)
        if raw is None:
            continue
        if key == "coupling":
            changes[key] = raw
            continue
        try:
            changes[key] = float(raw)
        except ValueError:
            raise TopologyError([f"{args.topology}: command line: --{key.replace('_', '-')}: "
                                 f"not a number: {raw!r}"]) from None
    return with_overrides(topo, **changes)


def _child_args(args: argparse.Namespace) -> tuple[str, ...]:
    out: list[str] = []
    for key in OVERRIDES:
        raw = getattr(args, key)
        if raw is not None:
            out += [f"--{key.replace('_', '-')}", raw]
    return tuple(out)


def _network(args: argparse.Namespace) -> NetworkOptions:
    if args.zenoh_config and not Path(args.zenoh_config).is_file():
        raise InputError(f"{args.zenoh_config}: --zenoh-config: file not found")
    net = NetworkOptions(tuple(args.connect), tuple(args.listen), args.zenoh_config,
                         multicast=args.multicast, mode=args.zenoh_mode)
    try:
        build(net)
    except ZenohConfigError as exc:
        raise InputError(f"--zenoh-config/--connect/--listen: {exc}") from None
    return net


def _output_path(path: str | None, flag: str) -> None:
    if path is None:
        return
    parent = Path(path).resolve().parent
    if not parent.is_dir():
        raise InputError(f"{path}: {flag}: directory {parent} does not exist")
    if not os.access(parent, os.W_OK):
        raise InputError(f"{path}: {flag}: directory {parent} is not writable")


def _run_id(value: str | None) -> str | None:
    if value is not None and not ID_PATTERN.match(value):
        raise InputError(f"--run-id: {value!r}: use 1-64 letters, digits, '_' or '-'")
    return value


def _agent_subset(args: argparse.Namespace, topo: Topology) -> tuple[str, ...] | None:
    if args.agents is None:
        return None
    if args.agents.strip() in ("", "none"):
        return ()
    ids = tuple(a.strip() for a in args.agents.split(","))
    unknown = [a for a in ids if a not in topo.graph.ids]
    if unknown:
        raise InputError(f"{args.topology}: --agents: no agent {', '.join(map(repr, unknown))} "
                         f"in the file (ids: {', '.join(topo.graph.ids)})")
    return ids


def cmd_launch(args: argparse.Namespace) -> int:
    from agentd.runtime import launcher
    topo = _topology(args)
    net = _network(args)
    _output_path(args.record, "--record")
    _output_path(args.json, "--json")
    agents = _agent_subset(args, topo)
    if (agents is not None or args.expect_observer) and not args.run_id:
        raise InputError("--agents/--expect-observer: a run split across hosts needs the "
                         "same --run-id on every host")
    if args.expect_observer and args.record:
        raise InputError("--expect-observer: not with --record (the observer is here)")
    opts = launcher.LaunchOptions(run_id=_run_id(args.run_id) or launcher.new_run_id(),
                                  record=args.record, child_args=_child_args(args),
                                  agents=agents, expect_observer=args.expect_observer,
                                  start_timeout=args.start_timeout, json_path=args.json,
                                  quiet=args.quiet)
    return launcher.main(topo, opts, net)


def cmd_simulate(args: argparse.Namespace) -> int:
    from agentd.core import reference
    from agentd.core.summary import format_table, summarize
    topo = _topology(args)
    _output_path(args.record, "--record")
    _output_path(args.json, "--json")
    if args.solver == "vectorised" and args.record:
        raise InputError("--record: only the reference solver records every sample")
    if args.solver == "vectorised":
        from agentd.core import vectorised
        traj = vectorised.simulate(topo)
    else:
        traj = reference.simulate(topo)
    finals = {i: (y[0], y[1] if topo.settings.order == 2 else 0.0)
              for i, y in traj.final_state.items()}
    summary = summarize(topo, finals)
    print(format_table(summary))
    if args.record:
        from agentd.formats.recording import record_trajectory
        scalars = record_trajectory(args.record, traj)
        print(f"recorded {scalars} scalars to {args.record}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"summary": summary, "final_state": traj.final_state}, fh, indent=1)
    return 0 if summary["reached"] else 1


def cmd_check(args: argparse.Namespace) -> int:
    from agentd.core.graph import laplacian, omega
    topo = _topology(args)
    s = topo.settings
    print(f"{topo.path}: OK: {topo.name}, {len(topo.agents)} agents, {len(topo.graph.edges)} "
          f"edges, order {s.order}, dt {s.dt:g} s, t_end {s.t_end:g} s ({s.n_steps} steps)")
    print("Laplacian L = D - A (rows/columns in agent order "
          f"{', '.join(topo.graph.ids)}):")
    for row in laplacian(topo.graph):
        print("  [" + " ".join(f"{v:6.3f}" for v in row) + "]")
    print("omega  =", [round(float(w), 12) for w in omega(topo.graph)])
    print(f"omega^T xbar (predicted consensus point) = {topo.predicted_consensus():.15f}")
    return 0


def cmd_agent(args: argparse.Namespace) -> int:
    from agentd.runtime import agent
    topo = _topology(args)
    if args.id not in topo.graph.ids:
        raise InputError(f"{args.topology}: --id: no agent {args.id!r} in the file")
    opts = agent.AgentOptions(run_id=_run_id(args.run_id), record=args.record,
                              start_timeout=args.start_timeout)
    return agent.main(topo, args.id, opts, _network(args))


def cmd_observer(args: argparse.Namespace) -> int:
    from agentd.runtime import observer
    topo = _topology(args)
    _output_path(args.out, "--out")
    opts = observer.ObserverOptions(run_id=_run_id(args.run_id), path=args.out,
                                    start_timeout=args.start_timeout)
    return observer.main(topo, opts, _network(args))


COMMANDS = {"launch": cmd_launch, "simulate": cmd_simulate, "check": cmd_check,
            "agent": cmd_agent, "observer": cmd_observer}


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        return COMMANDS[args.command](args)
    except TopologyError as exc:
        for problem in exc.problems:
            print(f"error: {problem}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
