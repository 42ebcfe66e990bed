"""Command line: `agentd launch | simulate | check | plot | export | keys | agent | observer`.

Every input is validated here, before any process starts: a bad topology, override, path or
Zenoh config prints one message per problem and exits with code 2.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import math
import os
import sys
from collections.abc import Callable
from pathlib import Path

from agentd.core.spec import Deployment, Topology
from agentd.formats import results
from agentd.formats.topology import (
    DEFAULT_LIMITS,
    HOST_PATTERN,
    ID_PATTERN,
    Limits,
    TopologyError,
    load,
    with_overrides,
)
from agentd.runtime import paths
from agentd.runtime.child import DEFAULT_STALL_S, ChildSpec, TestFaults, run_child
from agentd.runtime.errors import InputError
from agentd.runtime.exit_codes import ExitCode
from agentd.runtime.lifecycle import say
from agentd.runtime.network_checks import host_part, network, secure_network
from agentd.runtime.placement import MESH_LIMIT, PLACEMENTS
from agentd.runtime.zenoh_config import ZenohConfigError

EXIT_BAD_INPUT = ExitCode.BAD_INPUT
EXIT_RUN_FAILED = ExitCode.RUN_FAILED
OVERRIDES = ("dt", "t_end", "tolerance", "coupling", "restart", "max_restarts",
             "checkpoint_every", "exchange", "window")
TEXT_OVERRIDES = ("coupling", "restart", "exchange")
INT_OVERRIDES = ("max_restarts", "checkpoint_every", "window")
MAX_TIMEOUT_S = 86400.0
SMALL_GRAPH = 12              # `check` prints L itself up to this many agents


def _number_in(low: float, high: float, *, low_open: bool, high_open: bool,
               unit: str = "") -> Callable[[str], float]:
    """An argparse type: a finite number in the interval, with a message saying which."""
    interval = f"{'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}{unit}"

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
        inside = (math.isfinite(value) and (value > low if low_open else value >= low)
                  and (value < high if high_open else value <= high))
        if not inside:
            raise argparse.ArgumentTypeError(f"must be in {interval}, got {text}")
        return value
    return parse


seconds = _number_in(0.0, MAX_TIMEOUT_S, low_open=True, high_open=False, unit=" s")
fraction = _number_in(0.0, 1.0, low_open=False, high_open=True)
pause = _number_in(0.0, 5.0, low_open=True, high_open=False, unit=" s")  # < stall timeout


def signal_at(text: str) -> tuple[str, int, str]:
    """WHO@STEP=SIG (testing only): agent WHO, or "observer", sends itself SIG (KILL, STOP,
    TERM) once past STEP."""
    from agentd.runtime.faults import SIGNALS
    who, _, rest = text.partition("@")
    step, _, name = rest.partition("=")
    if not who or not step.isdigit() or name not in SIGNALS:
        raise argparse.ArgumentTypeError(f"not WHO@STEP=KILL|STOP|TERM: {text!r}")
    return who, int(step), name


def count(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {text}")
    return value


def printable(text: str) -> str:
    """Terminal escapes and other control characters shown escaped, never emitted."""
    return "".join(ch if ch.isprintable() or ch == "\n" else repr(ch)[1:-1] for ch in text)


@functools.cache   # built once (a zygote's children inherit it: ~9 ms of a child's start)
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
        g.add_argument("--exchange", help="how an exact run exchanges: lockstep (default: one "
                       "message per RK4 stage) or window (windowed waveform relaxation: one "
                       "message per iteration over a window of steps; the same floats, far "
                       "fewer round trips across a LAN)")
        g.add_argument("--window", help="steps per window with --exchange window (default "
                       f"{Deployment.window})")
        g.add_argument("--restart", help="never (default) or on-failure: the launcher starts "
                       "a failed or hung process again, which resumes from its checkpoint")
        g.add_argument("--max-restarts", help="restarts per process before the run fails "
                       "(default 3)")
        g.add_argument("--checkpoint-every", help="steps between an agent's checkpoints "
                       f"(default {Deployment.checkpoint_every})")
        g.add_argument("--execution", choices=("lockstep", "realtime"),
                       help="lockstep (default: exact, every agent waits for its "
                            "neighbours) or realtime (sampled agents on their own clocks, "
                            "the [network] impairments; simulate runs its twin)")
        g.add_argument("--set", action="append", default=[], metavar="PATH=VALUE",
                       help="set any field of the file, validated as the file is: "
                            "defaults.gamma=0.2, agents.3.x0=1.5, "
                            "agents.2.controller.nussbaum=k2sin (repeatable)")
        g.add_argument("--max-steps", type=count, default=None,
                       help=f"refuse runs longer than this (default {DEFAULT_LIMITS.max_steps})")
        g.add_argument("--max-agents", type=count, default=None,
                       help=f"refuse topologies larger than this (default "
                            f"{DEFAULT_LIMITS.max_agents})")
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
            z.add_argument("--zenoh-gossip", choices=["on", "off"], default="on",
                           help=argparse.SUPPRESS)

    def child(sp: argparse.ArgumentParser) -> None:
        sp.add_argument("--run-id", required=True)
        sp.add_argument("--start-timeout", type=seconds, default=30.0)
        sp.add_argument("--resume", action="store_true",
                        help="continue from the newest checkpoint in --run-dir")
        run_dir(sp)

    def run_dir(sp: argparse.ArgumentParser) -> None:
        sp.add_argument("--run-dir", metavar="DIR",
                        help="checkpoints and recording segments (default: runs/<run id>)")

    def testing(sp: argparse.ArgumentParser) -> None:
        # Testing only: agents discard this share of received stage values (recovered from
        # the senders' windows), as a lossy link would.
        sp.add_argument("--test-drop-fraction", type=fraction, default=None,
                        help=argparse.SUPPRESS)
        # Testing only: agents hold every 16th own stage value this long before sending it
        # (late, not lost), as a slow link or a starved CPU would.
        sp.add_argument("--test-publish-pause", type=pause, default=None,
                        help=argparse.SUPPRESS)
        # Testing only: right after the observer saw every agent, its session is replaced by
        # one linked to nobody (as if no link came back) and it has to find its way back.
        sp.add_argument("--test-observer-isolate", action="store_true",
                        help=argparse.SUPPRESS)
        # Testing only: every Zenoh link of the run has this lease (Zenoh's default 10 s),
        # so that a test of a pause past the lease takes seconds.
        sp.add_argument("--test-lease", type=_number_in(1.0, 10.0, low_open=False,
                                                        high_open=False, unit=" s"),
                        default=None, help=argparse.SUPPRESS)
        # Testing only: agent WHO (or the observer) kills or stops itself once past STEP,
        # so that a fault lands at the same point of the run on any machine.
        sp.add_argument("--test-signal", type=signal_at, action="append", default=[],
                        metavar="WHO@STEP=SIG", help=argparse.SUPPRESS)

    def lockstep_timing(sp: argparse.ArgumentParser) -> None:
        sp.add_argument("--pace", type=_number_in(0.0, 1e9, low_open=True, high_open=False),
                        default=None, metavar="X",
                        help="at most X simulated seconds per wall-clock second (1: real "
                             "time, for a plant in the loop or a live view); default: as "
                             "fast as possible")
        sp.add_argument("--stall-timeout", default=None, metavar="S",
                        type=_number_in(1.0, MAX_TIMEOUT_S, low_open=False, high_open=False,
                                        unit=" s"),     # under 1 s: a busy CPU's waits
                        help="an agent waiting this long for one stage value fails the run "
                             f"(default {DEFAULT_STALL_S:g}; longer to give a neighbour's "
                             "host time to be resumed by hand)")

    def force(sp: argparse.ArgumentParser) -> None:
        sp.add_argument("--force", action="store_true",
                        help="replace existing output files (--record, --json)")

    def accuracy_flags(sp: argparse.ArgumentParser) -> None:
        sp.add_argument("--error-estimate", action="store_true",
                        help="also solve at dt/2 (centralised) and print the estimated "
                             "global error of the trajectory and the dt for --accuracy")
        sp.add_argument("--accuracy", type=_number_in(0.0, 1e9, low_open=True,
                                                      high_open=False),
                        default=1e-6, help="target for --error-estimate (default 1e-6)")

    sp = sub.add_parser("launch", help="run every agent as its own process (+ observer)")
    common(sp)
    accuracy_flags(sp)
    sp.add_argument("--record", metavar="RRD", help="record the run to this .rrd file")
    sp.add_argument("--json", metavar="FILE", help="write the summary and results as JSON")
    sp.add_argument("--run-id", help="run id in key expressions (default: generated)")
    sp.add_argument("--start-timeout", type=seconds, default=30.0,
                    help="seconds to wait for every process to be present (default 30)")
    force(sp)
    lockstep_timing(sp)
    testing(sp)
    run_dir(sp)
    sp.add_argument("--resume", action="store_true",
                    help="rejoin a running split run from this host's checkpoints (after "
                         "this host's launcher and processes died; needs --run-id)")
    sp.add_argument("--quiet", action="store_true", help="no progress lines")
    # Testing only: with --restart on-failure, a child silent this long is killed (and so
    # restarted); shorter than the default 5 s for tests that stop a child on purpose.
    sp.add_argument("--test-hang-after", type=_number_in(1.0, 9.0, low_open=False,
                                                         high_open=False, unit=" s"),
                    default=None, help=argparse.SUPPRESS)
    sp.add_argument("--agents", metavar="IDS",
                    help="start only these agents here, comma-separated ('none' for none): "
                         "the rest of the run is on other hosts (needs --run-id)")
    sp.add_argument("--expect-observer", action="store_true",
                    help="the run is recorded on another host: wait for its observer")
    sp.add_argument("--local-links", choices=("unix", "tcp"), default="unix",
                    help="links between this host's processes: Unix sockets in a private "
                         "directory (default; no other local user can join) or loopback "
                         "TCP")
    sp.add_argument("--spawn", choices=("fork", "exec"), default="fork",
                    help="start this host's processes as forks of one pre-imported process "
                         "(default: skips each child's imports) or each with its own "
                         "Python interpreter")
    sp.add_argument("--placement", choices=PLACEMENTS, default="auto",
                    help="CPUs of the children's threads: split (the agents' lockstep "
                         "threads on half of the CPUs, all else on the other half), spread "
                         "(each process on one CPU), none; auto (default): split up to "
                         f"{MESH_LIMIT} processes, none above (README, Benchmarks)")
    sec = sp.add_argument_group("hosts and security (README, \"Security\")")
    sec.add_argument("--host", metavar="NAME",
                     help="run this host's part of the file's [hosts] table (its agents; "
                          "the observer if it records)")
    sec.add_argument("--keys", metavar="DIR",
                     help="secure mode: mutual TLS with the run CA and this host's "
                          "certificate in DIR, access control from [hosts] (needs --host)")
    sec.add_argument("--insecure", action="store_true",
                     help="allow --listen/--connect beyond loopback, --multicast or "
                          "--zenoh-config without --keys (anyone on the network can join)")

    sp = sub.add_parser("keys", help="make a run CA and host certificates (secure mode)")
    ks = sp.add_subparsers(dest="keys_command", required=True)
    k = ks.add_parser("init", help="make the run CA in DIR (ca.pem, ca.key)")
    k.add_argument("dir", metavar="DIR")
    k.add_argument("--days", type=count, default=3650, help="validity (default 3650)")
    k.add_argument("--force", action="store_true", help="replace an existing CA")
    k = ks.add_parser("issue", help="issue DIR/NAME.pem and DIR/NAME.key for one host")
    k.add_argument("dir", metavar="DIR")
    k.add_argument("--host", required=True, metavar="NAME", help="host name (the CN)")
    k.add_argument("--address", action="append", default=[], metavar="IP",
                   help="an IP address of the host, added to the certificate (repeatable)")
    k.add_argument("--days", type=count, default=365, help="validity (default 365)")
    k.add_argument("--force", action="store_true", help="replace an existing certificate")

    sp = sub.add_parser("simulate", help="centralised reference solver, one process, no Zenoh")
    common(sp, net=False)
    sp.add_argument("--record", metavar="RRD", help="record the trajectory to this .rrd file")
    sp.add_argument("--json", metavar="FILE", help="write the summary and final states as JSON")
    accuracy_flags(sp)
    sp.add_argument("--solver", choices=["reference", "vectorised"], default="reference",
                    help="reference: per-agent stage machines, bit-identical to a distributed "
                         "run (default); vectorised: numpy over all agents, for large N")
    force(sp)

    sp = sub.add_parser("check", help="validate a topology and print its graph facts")
    common(sp, net=False)
    sp.add_argument("--json", metavar="FILE", help="write the facts as JSON (README)")
    force(sp)

    sp = sub.add_parser("plot", help="the paper's figures from recordings (needs .[plot])")
    sp.add_argument("recordings", nargs="+", metavar="RRD",
                    help="one recording, or several to overlay (e.g. exact vs hold)")
    sp.add_argument("-o", "--out-dir", default="figures", metavar="DIR",
                    help="where to write the figures (default: figures)")
    sp.add_argument("--format", choices=["png", "svg", "pdf"], default="png")

    sp = sub.add_parser("sweep", help="run a grid of --set values; a table and plots of "
                        "each point's metrics")
    sp.add_argument("topology", help="topology file (TOML)")
    sp.add_argument("--set", action="append", default=[], metavar="PATH=V1,V2,...",
                    help="a field and its values (repeatable: the grid is every "
                         "combination); one value: a fixed override")
    sp.add_argument("-o", "--out-dir", required=True, metavar="DIR",
                    help="where sweep.csv, sweep.parquet and the plots go")
    sp.add_argument("-j", "--jobs", type=count, default=None,
                    help="worker processes (default: one per CPU)")
    sp.add_argument("--launch", action="store_true",
                    help="run each point as agent processes (agentd launch), one at a "
                         "time, instead of in-process simulations")
    sp.add_argument("--dask", metavar="ADDRESS",
                    help="submit the points to this Dask distributed scheduler "
                         "(tcp://host:8786; the dask extra; workers need agentd installed)")
    sp.add_argument("--format", choices=["png", "svg", "pdf"], default="png")
    sp.add_argument("--no-plots", action="store_true", help="write the tables only")
    sp.add_argument("--max-steps", type=count, default=None, help=argparse.SUPPRESS)
    sp.add_argument("--max-agents", type=count, default=None, help=argparse.SUPPRESS)
    force(sp)

    sp = sub.add_parser("export", help="a recording as a table: one row per (agent, step)")
    sp.add_argument("recording", metavar="RRD")
    sp.add_argument("--format", choices=["csv", "parquet"], required=True)
    sp.add_argument("-o", "--output", required=True, metavar="PATH")
    force(sp)

    sp = sub.add_parser("agent", help="(internal) one agent process")
    common(sp)
    child(sp)
    sp.add_argument("--id", required=True)
    sp.add_argument("--record", action="store_true", help="an observer takes part")
    lockstep_timing(sp)
    testing(sp)

    sp = sub.add_parser("observer", help="(internal) the recording process")
    common(sp)
    child(sp)
    sp.add_argument("--out", required=True, metavar="RRD")
    lockstep_timing(sp)              # passed to every child; the observer is not paced
    testing(sp)
    return p


def _limits(args: argparse.Namespace) -> Limits:
    return Limits(max_steps=args.max_steps or DEFAULT_LIMITS.max_steps,
                  max_agents=args.max_agents or DEFAULT_LIMITS.max_agents)


def _changes(args: argparse.Namespace) -> dict[str, object]:
    """The command line's overrides of [run], typed (with_overrides checks their values)."""
    changes: dict[str, object] = {}
    for key in OVERRIDES:
        raw = getattr(args, key)
        if raw is None:
            continue
        if key in TEXT_OVERRIDES:
            changes[key] = raw
            continue
        try:
            changes[key] = int(raw) if key in INT_OVERRIDES else float(raw)
        except ValueError:
            raise TopologyError([f"{args.topology}: command line: --{key.replace('_', '-')}: "
                                 f"not a number: {raw!r}"]) from None
    return changes


def _topology(args: argparse.Namespace) -> Topology:
    limits = _limits(args)
    return with_overrides(load(args.topology, limits, args.set), limits, **_changes(args))


def _stall_timeout(args: argparse.Namespace) -> float:
    return args.stall_timeout or DEFAULT_STALL_S


def _check_pace(args: argparse.Namespace, topo: Topology) -> None:
    """One paced step must take well under the neighbours' stall timeout (a third)."""
    most = _stall_timeout(args) / 3
    if args.pace is not None and topo.settings.dt / args.pace > most:
        raise InputError(f"{args.topology}: --pace: one step (dt = {topo.settings.dt:g} s) "
                         f"would take {topo.settings.dt / args.pace:g} s of wall time, more "
                         f"than {most:g} s (a third of the stall timeout, "
                         f"{_stall_timeout(args):g} s)")


def _child_spec(args: argparse.Namespace, role: str, run_id: str, **own: object) -> ChildSpec:
    """What every child of this command line shares (the launcher fills in the rest)."""
    own.setdefault("run_dir", args.run_dir)
    return ChildSpec(role=role, topology=args.topology, run_id=run_id, sets=tuple(args.set),
                     changes=tuple(_changes(args).items()), limits=_limits(args),
                     start_timeout=args.start_timeout, stall_timeout=_stall_timeout(args),
                     pace=args.pace or 0.0,
                     resume=getattr(args, "resume", False),
                     faults=TestFaults(drop_fraction=args.test_drop_fraction or 0.0,
                                       publish_pause=args.test_publish_pause or 0.0,
                                       observer_isolate=args.test_observer_isolate,
                                       signals=tuple(args.test_signal),
                                       lease_s=args.test_lease or 0.0),
                     **own)


def _inputs(args: argparse.Namespace) -> dict[str, str | None]:
    """The files a topology command reads (an output may be none of them)."""
    return {"topology": args.topology, "--zenoh-config": getattr(args, "zenoh_config", None)}


def _outputs(args: argparse.Namespace, **outputs: str | None) -> None:
    paths.check_outputs(_inputs(args), outputs, replace=getattr(args, "force", False))


def _run_dir(args: argparse.Namespace, run_id: str) -> str:
    """The run directory (checkpoints): --run-dir, or runs/<run id> under the working
    directory; created owner-only, must be writable."""
    path = Path(args.run_dir) if args.run_dir else Path("runs") / run_id
    try:
        path.mkdir(parents=True, exist_ok=True, mode=0o700)
    except OSError as exc:
        raise InputError(f"{path}: --run-dir: cannot create: {exc.strerror}") from None
    if not path.is_dir() or not os.access(path, os.W_OK | os.X_OK):
        raise InputError(f"{path}: --run-dir: not a writable directory")
    if args.resume and not any(path.glob("agent-*/ckpt-*.ckpt")):
        print(f"warning: {path}: no checkpoints to resume from; agents start from t = 0",
              file=sys.stderr)
    return str(path.resolve())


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
    twice = sorted({a for a in ids if ids.count(a) > 1})
    if twice:
        raise InputError(f"--agents: {', '.join(map(repr, twice))} given more than once")
    unknown = [a for a in ids if a not in topo.graph.ids]
    if unknown:
        raise InputError(f"{args.topology}: --agents: no agent {', '.join(map(repr, unknown))} "
                         f"in the file (ids: {', '.join(topo.graph.ids)})")
    return ids


def _realtime_launch(args: argparse.Namespace) -> None:
    """What a realtime launch does not do yet: one line each."""
    unsupported = [("--agents", args.agents is not None), ("--host", args.host is not None),
                   ("--expect-observer", args.expect_observer), ("--resume", args.resume),
                   ("--pace", args.pace is not None)]
    for flag, given in unsupported:
        if given:
            raise InputError(f"{args.topology}: {flag}: not with execution = \"realtime\" "
                             "(a realtime run is one host's, and runs on the clock)")


def cmd_keys(args: argparse.Namespace) -> int:
    from agentd.runtime import keys
    try:
        if args.keys_command == "init":
            written = keys.init(args.dir, days=args.days, force=args.force)
        else:
            if not HOST_PATTERN.match(args.host):
                raise InputError(f"--host: {args.host!r}: not a host name")
            written = keys.issue(args.dir, args.host, addresses=tuple(args.address),
                                 days=args.days, force=args.force)
    except keys.KeysError as exc:
        raise InputError(str(exc)) from None
    for path in written:
        print(path)
    return ExitCode.OK


def cmd_launch(args: argparse.Namespace) -> int:
    from agentd.runtime import launcher
    topo = _topology(args)
    if topo.settings.execution == "realtime":
        _realtime_launch(args)
    if topo.deployment.exchange == "window" and args.pace is not None:
        raise InputError(f"{args.topology}: --pace: not with exchange = \"window\" (a window "
                         "is integrated ahead of its neighbours' final values)")
    _outputs(args, **{"--record": args.record, "--json": args.json})
    _check_pace(args, topo)
    args = host_part(args, topo)
    net = network(args, launch=True)
    agents = _agent_subset(args, topo)
    if (agents is not None or args.expect_observer) and not args.run_id:
        raise InputError("--agents/--expect-observer: a run split across hosts needs the "
                         "same --run-id on every host")
    if args.expect_observer and args.record:
        raise InputError("--expect-observer: not with --record (the observer is here)")
    if args.resume and not args.run_id:
        raise InputError("--resume: needs the --run-id of the run to rejoin")
    run_id = _run_id(args.run_id) or launcher.new_run_id()
    if args.keys:
        net = secure_network(args, topo, net, run_id)
    default_run_dir = args.run_dir is None
    run_dir = _run_dir(args, run_id)
    opts = launcher.LaunchOptions(run_id=run_id, record=args.record,
                                  child=_child_spec(args, "agent", run_id, run_dir=run_dir),
                                  agents=agents,
                                  expect_observer=args.expect_observer,
                                  start_timeout=args.start_timeout, json_path=args.json,
                                  quiet=args.quiet, resume=args.resume,
                                  placement=args.placement, local_links=args.local_links,
                                  spawn=args.spawn,
                                  **({"hung_after": args.test_hang_after}
                                     if args.test_hang_after else {}),
                                  error_estimate=(lambda: _error_estimate(args, topo))
                                  if args.error_estimate else None)
    try:
        return launcher.main(topo, opts, net)
    finally:
        if default_run_dir:              # runs/<run id>: left only if it holds checkpoints
            with contextlib.suppress(OSError):
                os.rmdir(run_dir)


def cmd_simulate(args: argparse.Namespace) -> int:
    from agentd.core import reference
    from agentd.core.closed_loop import NonFiniteState
    from agentd.core.summary import format_links, format_table, summarize
    topo = _topology(args)
    _outputs(args, **{"--record": args.record, "--json": args.json})
    if args.solver == "vectorised" and args.record:
        raise InputError("--record: only the reference solver records every sample")
    if args.solver == "vectorised":
        from agentd.core import vectorised
        try:
            vectorised.check(topo)
        except vectorised.Unsupported as exc:
            raise InputError(f"{topo.path}: --solver: {exc}") from None
    try:
        if args.solver == "vectorised":
            from agentd.core import vectorised
            traj = vectorised.simulate(topo)
        else:
            traj = reference.simulate(topo)
    except NonFiniteState as exc:
        print(f"agent {exc.agent}: {exc}", file=sys.stderr)
        _write_json(args.json, results.document("simulate", topo, "failed",
                                                reasons=[f"agent {exc.agent}: {exc}"]))
        return EXIT_RUN_FAILED
    finals = {i: topo.agent(i).output_of(y) for i, y in traj.final_state.items()}
    summary = summarize(topo, finals)
    print(format_table(summary))
    realtime = None
    if traj.links is not None:
        from agentd.core.twin import link_report
        realtime = {"period": topo.settings.period, "links": link_report(traj.links)}
        print(format_links(realtime["links"], topo.settings.period))
    if args.record:
        from agentd.formats.recording import record_trajectory
        scalars = record_trajectory(args.record, traj)
        print(f"recorded {scalars} scalars to {args.record}")
    estimate = _error_estimate(args, topo, traj if args.solver == "reference" else None)
    _write_json(args.json, results.document(
        "simulate", topo, "reached" if summary["reached"] else "not-reached",
        summary=summary, error_estimate=estimate, realtime=realtime,
        final_state={i: results.final(topo.outputs, finals[i], y)
                     for i, y in traj.final_state.items()}))
    return ExitCode.OK if summary["reached"] else ExitCode.NOT_REACHED


def _error_estimate(args: argparse.Namespace, topo: Topology, traj=None) -> dict | None:
    """Richardson's estimate of the trajectory's global error (one more solve at dt/2)."""
    if not args.error_estimate:
        return None
    from agentd.core import accuracy
    e = accuracy.estimate(topo, traj)
    wanted = args.accuracy
    dt = e.dt_for(wanted, topo.settings.t_end)
    print(f"estimated global error of the trajectory (RK4 at dt = {e.dt:g} s, Richardson "
          f"with dt/2): max|x_i error| = {e.x:.3e} (agent {e.x_where[0]}, t = "
          f"{e.x_where[1]:g} s)" + (f", max|v_i error| = {e.v:.3e} (agent {e.v_where[0]}, "
                                    f"t = {e.v_where[1]:g} s)" if topo.settings.order == 2
                                    else ""))
    print(f"dt for an accuracy of {wanted:g}: {dt:.6g} s"
          + (" (the current dt meets it)" if dt == e.dt else ""))
    return {"dt": e.dt, "x": e.x, "x_at": list(e.x_where), "v": e.v, "v_at": list(e.v_where),
            "accuracy": wanted, "dt_for_accuracy": dt}


def _write_json(path: str | None, data: dict) -> None:
    if path:
        paths.write_text(path, json.dumps(data, indent=1), "--json")


def cmd_check(args: argparse.Namespace) -> int:
    from agentd.core.graph import laplacian, omega
    topo = _topology(args)
    _outputs(args, **{"--json": args.json})
    s = topo.settings
    print(f"{topo.path}: OK: {topo.name}, {len(topo.agents)} agents, {len(topo.graph.edges)} "
          f"edges, order {s.order}, dt {s.dt:g} s, t_end {s.t_end:g} s ({s.n_steps} steps)")
    weights = omega(topo.graph)
    if len(topo.agents) <= SMALL_GRAPH:
        print("Laplacian L = D - A (rows/columns in agent order "
              f"{', '.join(topo.graph.ids)}):")
        for row in laplacian(topo.graph):
            print("  [" + " ".join(f"{v:6.3f}" for v in row) + "]")
        print("omega  =", [float(w) for w in weights])
    else:
        degrees = [sum(w for _, w in topo.graph.in_neighbours(i)) for i in topo.graph.ids]
        print(f"Laplacian L = D - A: {len(topo.agents)} x {len(topo.agents)}, in-degrees "
              f"d_i in [{min(degrees):g}, {max(degrees):g}] (printed only up to "
              f"{SMALL_GRAPH} agents)")
        print(f"omega: {len(weights)} entries in [{float(min(weights))!r}, "
              f"{float(max(weights))!r}]")
    from agentd.core.summary import predicted_formula
    laws = sorted({f"{a.law_name.name} on {a.plant_name.name}" for a in topo.agents})
    print(f"laws: {', '.join(laws)}; outputs ({', '.join(topo.outputs)})")
    d = topo.deployment
    if topo.network is None:
        print(f"execution {s.execution}, coupling {s.coupling}, exchange {d.exchange}"
              + (f" ({d.window} steps per window)" if d.exchange == "window"
                 else " (a message per exchange point)"))
    else:
        link = topo.network.default
        print(f"realtime: period {topo.settings.period:g} s; links: delay {link.delay:g} s, "
              f"jitter {link.jitter:g} s ({link.jitter_kind}), loss {link.loss:g} "
              f"({link.loss_model}), seed {topo.network.seed}"
              + (f"; {len(topo.network.edges)} link(s) of their own" if topo.network.edges
                 else ""))
    point = topo.predicted_outputs()
    if point is None:
        print("predicted consensus point: none (the law gives none; reached = agreement)")
    elif len(point) == 1 or topo.outputs == ("x", "v"):
        print(f"{predicted_formula(topo)} (predicted consensus point) = "
              f"{topo.predicted_consensus():.15f}")
    else:
        print(f"predicted consensus point ({', '.join(topo.outputs)}) at t_end = "
              f"[{', '.join(f'{p:.15g}' for p in point)}]")
    _write_json(args.json, results.document("check", topo, "ok"))
    return ExitCode.OK


def cmd_agent(args: argparse.Namespace) -> int:
    """One agent process by hand (the launcher starts its own through agentd.runtime.child)."""
    topo = _topology(args)
    _check_pace(args, topo)
    spec = _child_spec(args, "agent", _run_id(args.run_id), agent_id=args.id,
                       record=args.record, network=network(args))
    return run_child(spec, topo)


def cmd_observer(args: argparse.Namespace) -> int:
    """The observer by hand (the launcher starts its own through agentd.runtime.child)."""
    topo = _topology(args)
    paths.check_outputs(_inputs(args), {"--out": args.out}, replace=True)
    spec = _child_spec(args, "observer", _run_id(args.run_id), out=args.out,
                       network=network(args))
    return run_child(spec, topo)


def _recording(path: str, flag: str = "RRD") -> None:
    """A recording to read: a regular file, or, without one, its segments (each a regular
    file); never a FIFO, a device or a directory."""
    from agentd.formats import rrd
    if os.path.lexists(path):
        paths.regular_input(path, flag)
        return
    found = rrd.segments(path)
    if not found:
        raise InputError(f"{path}: {flag}: no such recording (nor its segments)")
    for segment in found:
        paths.regular_input(segment, flag)


def _read_recording(path: str):
    from agentd.formats import rrd
    try:
        return rrd.checked(path, rrd.read_isolated(path))   # a damaged file may abort Rerun
    except rrd.RecordingError as exc:
        raise InputError(str(exc)) from None


def cmd_plot(args: argparse.Namespace) -> int:
    from agentd.formats import figures
    for path in args.recordings:
        _recording(path)
    inputs = {f"RRD {k + 1}": p for k, p in enumerate(args.recordings)}
    paths.output_directory(args.out_dir, "-o", inputs)
    runs = [(path, _read_recording(path)) for path in args.recordings]
    for name in figures.file_names(runs, args.format):
        paths.not_an_input(Path(args.out_dir) / name, "-o", inputs)
    try:
        written = figures.plot_recordings(runs, args.out_dir, args.format)
    except figures.PlotUnavailable as exc:
        raise InputError(str(exc)) from None
    except ValueError as exc:
        raise InputError(str(exc)) from None
    except OSError as exc:
        raise paths.OutputError(f"{args.out_dir}: -o: cannot write "
                                f"({exc.strerror or exc})") from None
    for path in written:
        print(path)
    for path, rec in runs:
        for _, t, text in rec.failures:
            print(f"{path}: the run failed at t = {t:.6g} s: {text} (marked in the figures)")
    return ExitCode.OK


def cmd_export(args: argparse.Namespace) -> int:
    from agentd.formats import export
    _recording(args.recording)
    paths.check_outputs({"RRD": args.recording}, {"-o": args.output}, replace=args.force)
    recording = _read_recording(args.recording)
    try:
        rows = export.write(recording, args.output, args.format)
    except export.ExportError as exc:
        raise InputError(f"{args.recording}: {exc}") from None
    except OSError as exc:
        with contextlib.suppress(OSError):
            os.unlink(args.output)
        raise paths.OutputError(f"{args.output}: -o: cannot write "
                                f"({exc.strerror or exc})") from None
    print(f"wrote {rows} rows to {args.output}")
    return ExitCode.OK


def cmd_sweep(args: argparse.Namespace) -> int:
    from agentd.formats import sweep as table
    from agentd.runtime import sweep
    paths.regular_input(args.topology, "topology")
    inputs = {"topology": args.topology}
    paths.output_directory(args.out_dir, "-o", inputs)
    out = Path(args.out_dir)
    for name in ("sweep.csv", "sweep.parquet"):
        paths.not_an_input(out / name, "-o", inputs)
        if out.is_dir():
            paths.writable_file(out / name, "-o", replace=args.force)
    try:
        swept, rows = sweep.run(args.topology, args.set, str(out), launch=args.launch,
                                jobs=args.jobs or sweep.default_jobs(), limits=_limits(args),
                                dask=args.dask)
    except table.GridError as exc:
        raise InputError(f"{args.topology}: {exc}") from None
    except sweep.SweepError as exc:
        raise InputError(str(exc)) from None
    out.mkdir(parents=True, exist_ok=True)
    table.write_csv(out / "sweep.csv", swept, rows)
    table.write_parquet(out / "sweep.parquet", swept, rows)
    print(out / "sweep.csv")
    print(out / "sweep.parquet")
    if swept and not args.no_plots:
        try:
            for path in table.plot(out, swept, rows, args.format):
                print(path)
        except ImportError:
            say("sweep: no plots (install the plot extra: pip install -e '.[plot]')")
    failed = [r for r in rows if r["status"] == "failed"]
    for r in failed:
        say(f"sweep: point {r['point']} failed: {r.get('reason')}")
    return ExitCode.RUN_FAILED if failed else ExitCode.OK


COMMANDS = {"launch": cmd_launch, "keys": cmd_keys, "simulate": cmd_simulate, "check": cmd_check,
            "plot": cmd_plot, "export": cmd_export, "agent": cmd_agent,
            "observer": cmd_observer, "sweep": cmd_sweep}


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if getattr(args, "execution", None):         # --execution X is --set run.execution=X
        args.set = [*args.set, f"run.execution={args.execution}"]
    try:
        return COMMANDS[args.command](args)
    except TopologyError as exc:
        problems = exc.problems
    except (InputError, ZenohConfigError) as exc:   # the latter: a child's own session
        problems = [str(exc)]
    except BrokenPipeError:
        # The reader went away (`agentd simulate ... | head`): stop quietly.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return ExitCode.OK
    for problem in problems:
        print(f"error: {printable(problem)}", file=sys.stderr)
    _bad_input_json(args, problems)
    return EXIT_BAD_INPUT


def _bad_input_json(args: argparse.Namespace, problems: list[str]) -> None:
    """`launch --json F` writes F on every path, a refusal included, unless F itself is
    what was refused (not writable, an input or the --record file, an existing file
    without --force)."""
    path = getattr(args, "json", None)
    if args.command != "launch" or not path:
        return
    try:
        paths.not_an_input(path, "--json", _inputs(args))
        if getattr(args, "record", None) and paths.same_file(path, args.record):
            return
        paths.writable_file(path, "--json", replace=getattr(args, "force", False))
        paths.write_text(path, json.dumps(results.bad_input("launch", args.topology,
                                                            problems), indent=1), "--json")
    except InputError:
        return
