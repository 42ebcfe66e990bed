"""Topology files (TOML): agents, plants, gains, edges and run settings, fully validated.

Loading never executes anything from the file; regressors go through agentd.core.expr. Every
problem is reported as "<file>: <where>: <field>: <reason>", all of them at once.
"""

from __future__ import annotations

import math
import os
import re
import stat
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from agentd.core.closed_loop import build_integrator
from agentd.core.expr import ExpressionError, compile_expression, compile_vector
from agentd.core.graph import Edge, Graph, unreachable_pairs
from agentd.core.impairments import JITTERS, LOSS_MODELS, LinkModel, NetworkModel
from agentd.core.model import MATH, validate
from agentd.core.sampled import realtime_series
from agentd.core.spec import (
    COUPLINGS,
    EXCHANGE_MODES,
    EXECUTIONS,
    RESTART_POLICIES,
    AgentSpec,
    Deployment,
    HostSpec,
    RunSettings,
    Topology,
)

ID_PATTERN = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
# A host name is a certificate's common name and a file name in the keys directory.
HOST_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,62}$")
MAX_HOSTS = 256
DEFAULT_PLANT, DEFAULT_LAW = "nonlinear", "psillakis"   # what a table without a name means
MIN_DT = 1e-9                 # below this a step is lost in the rounding of t
MAX_T_END = 1e9               # [s]
MAX_WEIGHT = 1e6              # edge weights; beyond, omega is numerically meaningless
MAX_NAME = 200
MAX_DEGREE = 64                # in-edges, and out-edges, of one agent


@dataclass(frozen=True)
class Limits:
    """Bounds that keep a bad or huge input from running for ever or exhausting memory;
    `--max-steps` and `--max-agents` raise the first two (README, "Failure behaviour")."""

    max_steps: int = 10_000_000
    max_agents: int = 1_000
    max_regressor_terms: int = 64
    max_file_bytes: int = 1 << 20


DEFAULT_LIMITS = Limits()


class TopologyError(ValueError):
    """One or more problems in a topology file; str() lists them one per line."""

    def __init__(self, problems: list[str]) -> None:
        super().__init__("\n".join(problems))
        self.problems = problems


class _Checker:
    """Collects problems; typed getters return None (and record why) on bad input."""

    def __init__(self, path: str) -> None:
        self.path, self.problems = path, []
        self.limits = DEFAULT_LIMITS

    def fail(self, where: str, field: str, reason: str) -> None:
        self.problems.append(f"{self.path}: {where}: {field}: {reason}")

    def number(self, table: dict, key: str, where: str, *, default: Any = None,
               positive: bool = False, nonzero: bool = False, prefix: str = "") -> float | None:
        field = prefix + key
        if key not in table:
            if default is None:
                self.fail(where, field, "missing")
            return default
        value = table[key]
        if isinstance(value, bool) or not isinstance(value, int | float):
            self.fail(where, field, f"must be a number, got {type(value).__name__} {value!r}")
            return None
        try:
            value = float(value)
        except OverflowError:
            self.fail(where, field, "number too large")
            return None
        if not math.isfinite(value):
            self.fail(where, field, f"must be finite, got {value!r}")
        elif positive and value <= 0:
            self.fail(where, field, f"must be > 0, got {value!r}")
        elif nonzero and value == 0:
            self.fail(where, field, "must be nonzero (Assumption 1: b_i != 0)")
        else:
            return value
        return None

    def numbers(self, table: dict, key: str, where: str, prefix: str = "",
                default: Any = None) -> list[float] | None:
        if key not in table and default is not None:
            return list(default)
        raw = table.get(key)
        if raw is None:
            self.fail(where, prefix + key, "missing")
            return None
        items = raw if isinstance(raw, list) else [raw]
        out: list[float] = []
        for k, item in enumerate(items):
            got = self.number({key: item}, key, where, prefix=prefix)
            if got is None:
                self.problems[-1] = self.problems[-1].replace(
                    f": {prefix}{key}:", f": {prefix}{key}[{k}]:", 1)
                return None
            out.append(got)
        return out

    def table(self, parent: dict, key: str, where: str, required: bool = True) -> dict:
        value = parent.get(key, None)
        if value is None:
            if required:
                self.fail(where, key, "missing table")
            return {}
        if not isinstance(value, dict):
            self.fail(where, key, f"must be a table, got {type(value).__name__}")
            return {}
        return value

    def unknown(self, table: dict, allowed: set[str], where: str, prefix: str = "") -> None:
        for key in sorted(set(table) - allowed):
            self.fail(where, prefix + key, f"unknown field (allowed: {', '.join(sorted(allowed))})")


def load(path: str | Path, limits: Limits = DEFAULT_LIMITS, overrides: Sequence[str] = ()
         ) -> Topology:
    """Read and validate a topology file, with `overrides` ("PATH=VALUE", `--set`) applied
    to its data first; TopologyError lists every problem. Only a regular file of at most
    limits.max_file_bytes of UTF-8 TOML is read (a FIFO, a device or a directory is refused
    without being opened)."""
    path = str(path)
    try:
        info = os.stat(path)
    except FileNotFoundError:
        raise TopologyError([f"{path}: file not found"]) from None
    except (OSError, ValueError) as exc:
        raise TopologyError([f"{path}: cannot read: {getattr(exc, 'strerror', exc)}"]) from None
    if not stat.S_ISREG(info.st_mode):
        raise TopologyError([f"{path}: not a regular file"])
    if info.st_size > limits.max_file_bytes:
        raise TopologyError([f"{path}: larger than {limits.max_file_bytes} bytes"])
    try:
        with open(path, "rb") as fh:
            raw = fh.read(limits.max_file_bytes + 1)
    except OSError as exc:
        raise TopologyError([f"{path}: cannot read: {exc.strerror}"]) from None
    return from_bytes(raw, path, limits, overrides)


def from_bytes(raw: bytes, path: str, limits: Limits = DEFAULT_LIMITS,
               overrides: Sequence[str] = ()) -> Topology:
    """`load` of a file's bytes already read (`path` names it in messages): what a sweep's
    remote worker, which has no copy of the file, validates."""
    if len(raw) > limits.max_file_bytes:
        raise TopologyError([f"{path}: larger than {limits.max_file_bytes} bytes"])
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise TopologyError([f"{path}: not UTF-8 text (byte {exc.start})"]) from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise TopologyError([f"{path}: not valid TOML: {exc}"]) from None
    except (RecursionError, MemoryError):
        raise TopologyError([f"{path}: not valid TOML: nested too deeply"]) from None
    apply_overrides(data, overrides, path)
    return parse(data, path, limits)


def apply_overrides(data: dict, overrides: Sequence[str], path: str = "<topology>") -> None:
    """Set each "PATH=VALUE" in the file's data (`--set defaults.gamma=0.2 --set
    agents.3.x0=1.5 --set agents.2.controller.nussbaum=k2sin`): PATH is dotted; in
    [[agents]] an entry is named by its id, in other arrays of tables by its index; missing
    tables are created. VALUE is a TOML value (`1.5`, `[1, 2]`, `"text"`, `true`), or else
    taken as a string. The data are then validated as the file is; a PATH that leads
    nowhere is one line each (TopologyError)."""
    problems = []
    for item in overrides:
        key, sep, text = item.partition("=")
        parts = key.strip().split(".")
        if not sep or not all(parts):
            problems.append(f"{path}: --set {item}: must be PATH=VALUE (PATH dotted, e.g. "
                            "defaults.gamma=0.2)")
            continue
        try:
            value = tomllib.loads(f"v = {text}")["v"]
        except tomllib.TOMLDecodeError:
            value = text
        node: Any = data
        for depth, part in enumerate(parts):
            here = ".".join(parts[:depth + 1])
            last = depth == len(parts) - 1
            if isinstance(node, list):
                index = _entry(node, part, parts[depth - 1] if depth else "")
                if index is None:
                    problems.append(f"{path}: --set {item}: no entry {part!r} in "
                                    f"{'.'.join(parts[:depth])} (agents by id, other "
                                    "arrays by index)")
                    break
                if last:
                    node[index] = value
                else:
                    node = node[index]
            elif isinstance(node, dict):
                if last:
                    node[part] = value
                else:
                    node = node.setdefault(part, {})
            else:
                problems.append(f"{path}: --set {item}: {'.'.join(parts[:depth])} is a "
                                f"value, not a table")
                break
            if not last and not isinstance(node, dict | list):
                problems.append(f"{path}: --set {item}: {here} is a value, not a table")
                break
    if problems:
        raise TopologyError(problems)


def _entry(items: list, part: str, name: str) -> int | None:
    """The index in an array of tables that `part` names: an agent by its id, else the
    index itself."""
    if name == "agents":
        for k, item in enumerate(items):
            if isinstance(item, dict) and str(item.get("id")) == part:
                return k
        return None
    if part.isdigit() and int(part) < len(items):
        return int(part)
    return None



def parse(data: dict, path: str = "<topology>", limits: Limits = DEFAULT_LIMITS) -> Topology:
    c = _Checker(path)
    c.limits = limits
    c.unknown(data, {"name", "description", "run", "defaults", "agents", "edges", "hosts",
                     "network"}, "file")
    run = c.table(data, "run", "file")
    c.unknown(run, {"order", "dt", "t_end", "tolerance", "coupling", "telemetry_batch",
                    "checkpoint_every", "restart", "max_restarts", "execution", "period",
                    "exchange", "window"},
              "[run]", "run.")
    settings, deployment = _settings(c, run)
    if "network" in data and settings is not None and settings.execution != "realtime":
        c.fail("[network]", "network", 'impairments need execution = "realtime" (the lockstep '
                                       "waits for every value: the network never enters its "
                                       "dynamics)")
    order = settings.order if settings else None
    defaults = c.table(data, "defaults", "file", required=False)

    raw_agents = data.get("agents")
    if not isinstance(raw_agents, list) or not raw_agents:
        c.fail("file", "agents", "need a non-empty array of tables [[agents]]")
        raw_agents = []
    if len(raw_agents) > limits.max_agents:
        c.fail("file", "agents", f"{len(raw_agents)} agents, more than the limit of "
                                 f"{limits.max_agents} (raise it with --max-agents)")
        raise TopologyError(c.problems)
    raw_edges = data.get("edges")
    if isinstance(raw_edges, list) and len(raw_edges) > MAX_DEGREE * limits.max_agents:
        c.fail("file", "edges", f"{len(raw_edges)} edges, more than {MAX_DEGREE} per agent "
                                "allowed")
        raise TopologyError(c.problems)
    agents: list[AgentSpec] = []
    seen: set[str] = set()
    gains: set[str] = set()             # the gains the agents' laws take from [defaults]
    for k, raw in enumerate(raw_agents):
        agent = _agent(c, raw, k, order, defaults, seen, gains)
        if agent is not None:
            agents.append(agent)
    if not c.problems:
        c.unknown(defaults, gains, "[defaults]", "defaults.")
    outputs = {a.plant.outputs for a in agents}
    if len(outputs) > 1:
        c.fail("agents", "plant", "every agent's plant must have the same output (they "
                                  f"exchange it), got {' and '.join(map(str, sorted(outputs)))}")

    ids = tuple(a.id for a in agents)
    edges = _edges(c, data.get("edges"), seen)
    name = data.get("name", Path(path).stem)
    if not isinstance(name, str) or not name.isprintable() or not 0 < len(name) <= MAX_NAME:
        c.fail("file", "name", f"must be 1-{MAX_NAME} printable characters")
    if c.problems or settings is None:
        raise TopologyError(c.problems)
    graph = Graph(ids, tuple(edges))
    missing = unreachable_pairs(graph)
    if missing:
        pairs = ", ".join(f"{a} -> {b}" for a, b in missing[:6])
        c.fail("edges", "graph", f"not strongly connected (Assumption 2): no path {pairs}")
        raise TopologyError(c.problems)
    hosts = _hosts(c, data.get("hosts"), ids)
    network = _network(c, data.get("network"), settings, graph)
    if c.problems:
        raise TopologyError(c.problems)
    orders = {a.plant.order for a in agents}
    settings = replace(settings, order=max(orders))
    if settings.execution == "realtime":
        agents = [replace(a, extra=realtime_series(len(graph.in_neighbours(a.id))))
                  for a in agents]
    topo = Topology(path, name, settings, tuple(agents), graph, hosts, to_toml(data),
                    deployment, network)
    _check_initial_values(c, topo)
    _check_predicted_point(c, topo)
    if c.problems:
        raise TopologyError(c.problems)
    return topo


def _check_predicted_point(c: _Checker, topo: Topology) -> None:
    """The consensus point the summary compares with must be a number: initial values near
    the largest float (1e308) make omega^T xbar overflow."""
    try:
        with np.errstate(all="ignore"):
            point = topo.predicted_outputs()
    except (ArithmeticError, ValueError) as exc:
        c.fail("agents", "controller", f"the predicted consensus point cannot be computed "
                                       f"({exc})")
        return
    except Exception as exc:  # a plug-in's predicted(): name it
        c.fail("agents", "controller", f"law {topo.agents[0].law_name.name!r}: predicted() "
                                       f"raised {type(exc).__name__}: {exc}")
        return
    if point is not None and not all(math.isfinite(p) for p in point):
        shown = point[0] if len(point) == 1 or math.isfinite(point[1]) else point
        c.fail("agents", "controller.xbar", f"the predicted consensus point is {shown!r} "
                                            "(initial values too large)")


def _hosts(c: _Checker, raw: Any, ids: tuple[str, ...]) -> tuple[HostSpec, ...]:
    """[hosts.NAME] tables: agents = [ids], record = bool, listen = "tls/ADDR:PORT". Every
    agent on exactly one host, at most one recording host (README, "Security")."""
    if raw is None:
        return ()
    if not isinstance(raw, dict) or not raw:
        c.fail("file", "hosts", "must be a table of [hosts.NAME] tables")
        return ()
    if len(raw) > MAX_HOSTS:
        c.fail("file", "hosts", f"{len(raw)} hosts, more than {MAX_HOSTS}")
        return ()
    hosts: list[HostSpec] = []
    placed: dict[str, str] = {}
    for name, table in raw.items():
        where = f"[hosts.{name}]"
        if not HOST_PATTERN.match(name):
            c.fail("[hosts]", repr(name), "host names are 1-63 letters, digits, '_', '.' or "
                                          "'-', starting with a letter or digit")
            continue
        if not isinstance(table, dict):
            c.fail("[hosts]", name, "must be a table (agents = [...], record = ...)")
            continue
        c.unknown(table, {"agents", "record", "listen"}, where, f"hosts.{name}.")
        agents = table.get("agents", [])
        if not isinstance(agents, list) or not all(isinstance(a, str) for a in agents):
            c.fail(where, "agents", "must be a list of agent ids (strings)")
            agents = []
        for a in agents:
            if a not in ids:
                c.fail(where, "agents", f"no agent {a!r} in the file")
            elif a in placed:
                c.fail(where, "agents", f"agent {a!r} is already on host {placed[a]!r}")
            else:
                placed[a] = name
        record = table.get("record", False)
        if not isinstance(record, bool):
            c.fail(where, "record", "must be true or false")
            record = False
        listen = table.get("listen")
        if listen is not None and not (isinstance(listen, str) and re.fullmatch(
                r"tls/[A-Za-z0-9.:\[\]-]{1,200}:[0-9]{1,5}", listen)):
            c.fail(where, "listen", 'must be a TLS endpoint "tls/ADDRESS:PORT"')
            listen = None
        hosts.append(HostSpec(name, tuple(agents), record, listen))
    unplaced = [a for a in ids if a not in placed]
    if unplaced and hosts:
        c.fail("[hosts]", "agents", f"agents on no host: {', '.join(unplaced[:10])}")
    recorders = [h.name for h in hosts if h.records]
    if len(recorders) > 1:
        c.fail("[hosts]", "record", f"more than one recording host: {', '.join(recorders)}")
    return tuple(hosts)


def _check_initial_values(c: _Checker, topo: Topology) -> None:
    """Evaluate every agent's plant and law at the initial state, with its in-neighbours'
    initial outputs: a non-finite value there (`1e999`, `x/0`, `log(-1)`, `9**9**9**9`),
    a plug-in that raises, or one whose results have the wrong lengths is refused before
    anything runs, naming the plug-in."""
    outputs0 = {a.id: a.output0 for a in topo.agents}
    for k, a in enumerate(topo.agents):
        where = f"agents[{k}] (id {a.id!r})"
        plant = _plugin_label("plant", a.plant_name)
        law = _plugin_label("law", a.law_name)
        if len(outputs0[a.id]) != len(a.plant.outputs):
            c.fail(where, "plant", f"{plant}: output() gave {len(outputs0[a.id])} values, "
                                   f"it declares {len(a.plant.outputs)}")
            continue
        if not all(math.isfinite(v) for v in outputs0[a.id]):
            c.fail(where, "x0", f"{plant}: the output is not finite at the initial state")
            continue
        nbrs = topo.graph.in_neighbours(a.id)
        try:
            integ = build_integrator(a, [w for _, w in nbrs], topo.settings.dt, traced=False)
            state = integ.y
            plant_state, law_state = state[:a.plant.state_size], state[a.plant.state_size:]
            own = a.plant.output(plant_state)
            values = [outputs0[j] for j, _ in nbrs]
            d_law, u, signals = a.law.derivative(0.0, law_state, own, values,
                                                 [w for _, w in nbrs], MATH)
        except (OverflowError, ZeroDivisionError, ValueError):
            c.fail(where, "controller", "the control law is not finite at the initial "
                                        "state (gains or initial values too large)")
            continue
        except Exception as exc:   # a plug-in may raise anything: name it
            c.fail(where, "controller", f"{law}: derivative() raised {type(exc).__name__}: "
                                        f"{exc}")
            continue
        sizes = [("derivative() state", d_law, a.law.state_size),
                 ("u", u, a.plant.inputs),
                 ("signals", signals, sum(s.size for s in a.law.signals))]
        wrong = [f"{what} has {len(got)} values, expected {n}" for what, got, n in sizes
                 if len(got) != n]
        if wrong:
            c.fail(where, "controller", f"{law}: {'; '.join(wrong)}")
            continue
        try:
            d_plant = a.plant.derivative(0.0, plant_state, u, MATH)
        except (OverflowError, ZeroDivisionError, ValueError):
            d_plant = [math.nan]
        except Exception as exc:
            c.fail(where, "plant", f"{plant}: derivative() raised {type(exc).__name__}: {exc}")
            continue
        if len(d_plant) != a.plant.state_size:
            c.fail(where, "plant", f"{plant}: derivative() has {len(d_plant)} values, "
                                   f"expected {a.plant.state_size}")
            continue
        if not all(isinstance(v, int | float) and math.isfinite(v)
                   for v in [*d_law, *u, *signals, *d_plant]):
            phi = a.plant.values.get("phi")
            bad_phi = _bad_regressor(a)
            if bad_phi is not None:
                p, value = bad_phi
                c.fail(where, f"plant.phi[{p}]", f"is {value!r} at the initial state "
                                                 f"({phi[p]!r})")
            else:
                c.fail(where, "controller", "the control law is not finite at the initial "
                                            f"state (gains or initial values too large; {law})")


def _bad_regressor(a: AgentSpec) -> tuple[int, float] | None:
    """The first component of the plant's regressor phi that is not finite at the initial
    state, if the plant has one."""
    phi = a.plant.values.get("phi:compiled")
    if phi is None:
        return None
    for p, value in enumerate(phi(list(a.state0))):
        if not math.isfinite(value):
            return p, value
    return None


def _plugin_label(kind: str, name) -> str:
    """"law 'psillakis' (agentd 0.2.0)": how a message names a plug-in."""
    where = f" ({name.distribution} {name.version})" if name.distribution else ""
    return f"{kind} {name.name!r}{where}"


def _settings(c: _Checker, run: dict) -> tuple[RunSettings | None, Deployment]:
    before = len(c.problems)
    order = run.get("order")
    if order is not None and (order not in (1, 2) or isinstance(order, bool)):
        c.fail("[run]", "run.order", f"must be 1 or 2, got {order!r}")
    dt = c.number(run, "dt", "[run]", positive=True, prefix="run.")
    t_end = c.number(run, "t_end", "[run]", positive=True, prefix="run.")
    tol = c.number(run, "tolerance", "[run]", positive=True, prefix="run.", default=1e-3)
    coupling = run.get("coupling", "exact")
    if coupling not in COUPLINGS:
        c.fail("[run]", "run.coupling", f"must be one of {COUPLINGS}, got {coupling!r}")
    batch = run.get("telemetry_batch", 100)
    if isinstance(batch, bool) or not isinstance(batch, int) or batch < 1:
        c.fail("[run]", "run.telemetry_batch", f"must be an integer >= 1, got {batch!r}")
    every = run.get("checkpoint_every", Deployment.checkpoint_every)
    if isinstance(every, bool) or not isinstance(every, int) or not 0 <= every <= 100_000:
        c.fail("[run]", "run.checkpoint_every", f"must be an integer in 0..100000 (0: no "
                                                f"checkpoints), got {every!r}")
    restart = run.get("restart", "never")
    if restart not in RESTART_POLICIES:
        c.fail("[run]", "run.restart", f"must be one of {RESTART_POLICIES}, got {restart!r}")
    most = run.get("max_restarts", Deployment.max_restarts)
    if isinstance(most, bool) or not isinstance(most, int) or not 0 <= most <= 1000:
        c.fail("[run]", "run.max_restarts", f"must be an integer in 0..1000, got {most!r}")
    execution = run.get("execution", "lockstep")
    if execution not in EXECUTIONS:
        c.fail("[run]", "run.execution", f"must be one of {EXECUTIONS}, got {execution!r}")
    period = c.number(run, "period", "[run]", positive=True, prefix="run.", default=dt or 1.0)
    exchange = run.get("exchange", "lockstep")
    if exchange not in EXCHANGE_MODES:
        c.fail("[run]", "run.exchange", f"must be one of {EXCHANGE_MODES}, got {exchange!r}")
    window = run.get("window", Deployment.window)
    if isinstance(window, bool) or not isinstance(window, int) or not 1 <= window <= 10_000:
        c.fail("[run]", "run.window", f"must be an integer in 1..10000 (steps), got {window!r}")
    if "window" in run and exchange != "window":
        c.fail("[run]", "run.window", 'only with exchange = "window"')
    if exchange == "window" and execution == "realtime":
        c.fail("[run]", "run.exchange", 'exchange = "window" is an exact run\'s (a realtime '
                                        "run exchanges samples on its clock)")
    if len(c.problems) > before:
        return None, Deployment()
    if execution != "realtime" and "period" in run:       # said, and the rest checked too
        c.fail("[run]", "run.period", 'only with execution = "realtime"')
        period = dt
    period_steps = round(period / dt)
    if period_steps < 1 or abs(period_steps * dt - period) > 1e-9 * max(1.0, period):
        c.fail("[run]", "run.period", f"must be a whole number of steps dt={dt!r}, got "
                                      f"{period!r}")
        return None, Deployment()
    if execution == "realtime" and restart != "never":
        c.fail("[run]", "run.restart", 'restarts need execution = "lockstep" (a sampled agent '
                                       "keeps no checkpoints)")
        return None, Deployment()
    settings = RunSettings(order or 1, dt, t_end, tol, coupling, execution, period_steps)
    deployment = Deployment(batch, every, restart, most, exchange, window)
    settings = _check_grid(c, settings, deployment, "[run]")
    if settings is not None and execution == "realtime" and settings.n_steps % period_steps:
        c.fail("[run]", "run.t_end", f"must be a whole number of periods ({period!r} s), got "
                                     f"{t_end!r}")
        return None, deployment
    return settings, deployment


LINK_FIELDS = {"delay", "jitter", "jitter_distribution", "loss", "loss_model", "p_enter",
               "p_leave", "burst_loss"}


def _network(c: _Checker, raw: Any, s: RunSettings | None, graph: Graph
             ) -> NetworkModel | None:
    """[network]: the links' impairments of a realtime run (agentd.core.impairments): the
    defaults, `seed`, and [[network.links]] entries (from, to, and any field to override)."""
    if raw is None:
        if s is not None and s.execution == "realtime":
            return NetworkModel(LinkModel(delay=s.period))
        return None
    if not isinstance(raw, dict):
        c.fail("file", "network", f"must be a table, got {type(raw).__name__}")
        return None
    if s is None or s.execution != "realtime":       # lockstep: refused in parse
        return None
    c.unknown(raw, LINK_FIELDS | {"seed", "links"}, "[network]", "network.")
    seed = raw.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2 ** 63:
        c.fail("[network]", "network.seed", f"must be an integer in 0..2^63-1, got {seed!r}")
    default = _link(c, raw, {}, s, "[network]", "network.")
    links = []
    raw_links = raw.get("links", [])
    if not isinstance(raw_links, list):
        c.fail("[network]", "network.links", "must be an array of tables [[network.links]]")
        raw_links = []
    edges = {(e.source, e.listener) for e in graph.edges}
    for k, item in enumerate(raw_links):
        where = f"network.links[{k}]"
        if not isinstance(item, dict):
            c.fail(where, "entry", "must be a table")
            continue
        c.unknown(item, LINK_FIELDS | {"from", "to"}, where)
        pair = (str(item.get("from")), str(item.get("to")))
        if pair not in edges:
            c.fail(where, "from/to", f"no edge {pair[0]} -> {pair[1]} in [[edges]]")
            continue
        model = _link(c, item, raw, s, where, "")
        if model is not None:
            links.append((pair, model))
    if default is None or c.problems:
        return None
    return NetworkModel(default, tuple(links), seed)


def _link(c: _Checker, table: dict, base: dict, s: RunSettings, where: str, prefix: str
          ) -> LinkModel | None:
    """One link's model: `table`'s fields over `base`'s (the [network] defaults)."""
    merged = {**{k: v for k, v in base.items() if k in LINK_FIELDS}, **table}
    before = len(c.problems)
    delay = c.number(merged, "delay", where, default=s.period, prefix=prefix)
    jitter = c.number(merged, "jitter", where, default=0.0, prefix=prefix)
    loss = c.number(merged, "loss", where, default=0.0, prefix=prefix)
    p_enter = c.number(merged, "p_enter", where, default=0.0, prefix=prefix)
    p_leave = c.number(merged, "p_leave", where, default=1.0, prefix=prefix)
    burst = c.number(merged, "burst_loss", where, default=1.0, prefix=prefix)
    kind = merged.get("jitter_distribution", "uniform")
    model = merged.get("loss_model", "bernoulli")
    if kind not in JITTERS:
        c.fail(where, prefix + "jitter_distribution", f"must be one of {JITTERS}, got {kind!r}")
    if model not in LOSS_MODELS:
        c.fail(where, prefix + "loss_model", f"must be one of {LOSS_MODELS}, got {model!r}")
    if len(c.problems) > before:
        return None
    if delay < s.period * (1 - 1e-9):
        c.fail(where, prefix + "delay", f"must be at least one period ({s.period:g} s): a "
                                        f"sample is used at the earliest one tick after it is "
                                        f"taken, got {delay!r}")
    if jitter < 0:
        c.fail(where, prefix + "jitter", f"must be >= 0, got {jitter!r}")
    if not 0 <= loss < 1:
        c.fail(where, prefix + "loss", f"must be in [0, 1), got {loss!r}")
    for name, value in (("p_enter", p_enter), ("p_leave", p_leave), ("burst_loss", burst)):
        if not 0 <= value <= 1:
            c.fail(where, prefix + name, f"must be in [0, 1], got {value!r}")
    if model == "gilbert-elliott" and p_leave == 0:
        c.fail(where, prefix + "p_leave", "must be > 0 (the bad state would never end)")
    if len(c.problems) > before:
        return None
    return LinkModel(delay, jitter, kind, loss, model, p_enter, p_leave, burst)


def _check_grid(c: _Checker, s: RunSettings, d: Deployment, where: str
                ) -> RunSettings | None:
    flag = "--" if where == "command line" else "run."
    bad = False
    if s.dt < MIN_DT:
        c.fail(where, f"{flag}dt", f"must be >= {MIN_DT:g} s, got {s.dt!r}")
        bad = True
    if s.t_end > MAX_T_END:
        c.fail(where, f"{flag}t_end", f"must be <= {MAX_T_END:g} s, got {s.t_end!r}")
        bad = True
    if bad:
        return None
    steps = s.t_end / s.dt
    if steps > c.limits.max_steps + 0.5:
        c.fail(where, f"{flag}t_end", f"t_end/dt = {steps:.4g} steps, more than the limit of "
                                      f"{c.limits.max_steps} (raise it with --max-steps)")
        return None
    n = s.n_steps
    if n < 1 or abs(n * s.dt - s.t_end) > 1e-9 * max(1.0, s.t_end):
        c.fail(where, "run.t_end", f"must be a whole number of steps dt={s.dt!r}, "
                                   f"got t_end={s.t_end!r}")
        return None
    if d.restart == "on-failure" and d.checkpoint_every == 0:
        # Restarted from t = 0, an agent would need values its neighbours no longer serve:
        # they would all wait out the 30 s stall timeout and restart from t = 0 too.
        c.fail(where, "--checkpoint-every" if flag == "--" else "run.checkpoint_every",
               "must be >= 1 with restart = on-failure (a restarted agent resumes from its "
               "newest checkpoint), got 0")
        return None
    return s


def with_overrides(topo: Topology, limits: Limits = DEFAULT_LIMITS, **changes: Any
                   ) -> Topology:
    """Apply command-line overrides (dt, t_end, tolerance, ...) with the same validation."""
    changes = {k: v for k, v in changes.items() if v is not None}
    if not changes:
        return topo
    c = _Checker(topo.path)
    c.limits = limits
    for key in ("dt", "t_end", "tolerance"):
        if key in changes:
            c.number(changes, key, "command line", positive=True, prefix="--")
    if "coupling" in changes and changes["coupling"] not in COUPLINGS:
        c.fail("command line", "--coupling", f"must be one of {COUPLINGS}")
    if "restart" in changes and changes["restart"] not in RESTART_POLICIES:
        c.fail("command line", "--restart", f"must be one of {RESTART_POLICIES}")
    if "exchange" in changes and changes["exchange"] not in EXCHANGE_MODES:
        c.fail("command line", "--exchange", f"must be one of {EXCHANGE_MODES}")
    if "window" in changes and not (isinstance(changes["window"], int)
                                    and 1 <= changes["window"] <= 10_000):
        c.fail("command line", "--window", "must be an integer in 1..10000 (as in [run])")
    for key, most in (("checkpoint_every", 100_000), ("max_restarts", 1000)):
        if key in changes and not (isinstance(changes[key], int)
                                   and 0 <= changes[key] <= most):
            c.fail("command line", "--" + key.replace("_", "-"),
                   f"must be an integer in 0..{most} (as in [run])")
    if c.problems:
        raise TopologyError(c.problems)
    if topo.settings.execution == "realtime" and topo.effective:
        # The period and the links depend on dt and t_end: validate the whole file again.
        data = tomllib.loads(topo.effective)
        data.setdefault("run", {}).update(changes)
        return parse(data, topo.path, limits)
    deployed = {k: v for k, v in changes.items() if k in DEPLOYMENT_FIELDS}
    problem = {k: v for k, v in changes.items() if k not in DEPLOYMENT_FIELDS}
    deployment = replace(topo.deployment, **deployed)
    if "window" in changes and deployment.exchange != "window":
        c.fail("command line", "--window", 'only with exchange = "window" (--exchange window '
               "or [run])")
    settings = _check_grid(c, replace(topo.settings, **problem), deployment, "command line")
    if settings is None or c.problems:
        raise TopologyError(c.problems)
    data = tomllib.loads(topo.effective) if topo.effective else {}
    data.setdefault("run", {}).update(changes)
    return replace(topo, settings=settings, deployment=deployment, effective=to_toml(data))


DEPLOYMENT_FIELDS = ("telemetry_batch", "checkpoint_every", "restart", "max_restarts",
                     "exchange", "window")


def _agent(c: _Checker, raw: Any, k: int, order: int | None, defaults: dict, seen: set[str],
           gains: set[str]) -> AgentSpec | None:
    """One [[agents]] table: id, x0 (and v0 for order 2; `dim` numbers each for a vector
    plant), `plant = { model = ..., parameters }` and `controller = { law = ...,
    parameters }`, each validated against the named plug-in's declared parameters. A table
    without `model` is the paper's plant (`nonlinear`), without `law` the paper's law
    (`psillakis`). `gains` collects the law parameters [defaults] may give."""
    where = f"agents[{k}]"
    if not isinstance(raw, dict):
        c.fail(where, "agents", f"must be a table, got {type(raw).__name__}")
        return None
    before = len(c.problems)
    agent_id = raw.get("id")
    if isinstance(agent_id, int) and not isinstance(agent_id, bool):
        agent_id = str(agent_id)
    if not isinstance(agent_id, str) or not ID_PATTERN.match(agent_id):
        c.fail(where, "id", f"must be 1-64 characters of A-Z a-z 0-9 _ -, got {agent_id!r}")
        agent_id = None
    else:
        where = f"agents[{k}] (id {agent_id!r})"
        if agent_id in seen:
            c.fail(where, "id", "duplicate agent id")
        seen.add(agent_id)
    c.unknown(raw, {"id", "x0", "v0", "plant", "controller"}, where)
    x0 = c.numbers(raw, "x0", where)
    v0 = c.numbers(raw, "v0", where, default=[]) if "v0" in raw else None

    plant_table = c.table(raw, "plant", where)
    ctrl_table = c.table(raw, "controller", where, required=False)
    plant = _plugin_instance(c, "plant", plant_table, where, order, defaults, None, gains)
    if plant is None or x0 is None or (v0 is None and "v0" in raw):
        return None
    _plant_cls, plant_name, plant = plant
    if plant.order == 1 and v0 is not None:
        c.fail(where, "v0", "only second-order agents (run.order = 2) have a velocity")
        return None
    v0 = v0 if v0 is not None else [0.0] * plant.dim
    for key, values in (("x0", x0), ("v0", v0 if plant.order == 2 else None)):
        if values is not None and len(values) != plant.dim:
            c.fail(where, key, f"has {len(values)} entries, the plant's dim is {plant.dim}")
            return None
    try:
        state0 = tuple(float(v) for v in plant.initial_state(x0, v0))
        interface = plant.interface(state0)
    except Exception as exc:  # a plug-in may raise anything: name it
        c.fail(where, "plant", f"{_plugin_label('plant', plant_name)}: initial_state() or "
                               f"output() raised {type(exc).__name__}: {exc}")
        return None
    if len(state0) != plant.state_size:
        c.fail(where, "plant", f"{_plugin_label('plant', plant_name)}: initial_state() has "
                               f"{len(state0)} values, it declares {plant.state_size}")
        return None
    law = _plugin_instance(c, "law", ctrl_table, where, plant.order, defaults, interface,
                           gains)
    if law is None or len(c.problems) > before or agent_id is None:
        return None
    _, law_name, law = law
    return AgentSpec(id=agent_id, state0=state0, plant=plant, law=law,
                     plant_name=plant_name, law_name=law_name)


def _plugin_instance(c: _Checker, kind: str, table: dict, where: str, order: int | None,
                     defaults: dict, interface, gains: set[str]):
    """(class, ModelName, instance) of the plant (`interface` None) or law a table names,
    with its parameters validated; None (problems recorded) if it cannot be built."""
    from agentd.formats import plugins
    field = "plant" if kind == "plant" else "controller"
    name_key = "model" if kind == "plant" else "law"
    name = table.get(name_key, DEFAULT_PLANT if kind == "plant" else DEFAULT_LAW)
    if not isinstance(name, str):
        c.fail(where, f"{field}.{name_key}", "must be a string")
        return None
    try:
        cls, label = plugins.load(kind, name)
    except plugins.PluginError as exc:
        c.fail(where, f"{field}.{name_key}", str(exc))
        return None
    declared = {p.name: p for p in cls.params}
    c.unknown(table, {name_key, *declared}, where, f"{field}.")
    given = {key: v for key, v in table.items() if key != name_key}
    if kind == "plant" and "order" in declared and "order" not in given:
        if order is None:
            c.fail(where, "plant.order", "missing (and no run.order)")
            return None
        given["order"] = order
    if kind == "law":
        gains.update(p.name for p in cls.params if p.gain)
        for p in cls.params:            # known structure the plant declares public
            if p.from_plant and p.name not in given and p.name in interface.public:
                given[p.name] = interface.public[p.name]
    plant_order = given.get("order", order) if kind == "plant" else interface.order
    variables = ("x", "v") if plant_order == 2 else ("x",)

    def check_expr(pname: str, texts: Any) -> tuple[Any, str | None]:
        texts = texts if isinstance(texts, list) else [texts]
        if len(texts) > c.limits.max_regressor_terms:
            return None, (f"{len(texts)} terms, more than the limit of "
                          f"{c.limits.max_regressor_terms}")
        for p, text in enumerate(texts):
            try:
                compile_expression(text, variables)   # checked one by one: the term named
            except ExpressionError as exc:
                return None, f"[{p}] {exc} in {text!r}"
        return compile_vector(texts, variables), None

    values, problems = validate(cls.params, given, defaults, check_expr)
    label_text = _plugin_label(kind, label)
    shared = {p.name for p in cls.params if p.gain and p.name not in given and p.name in defaults}
    for pname, why in problems:
        if why.startswith("["):                  # an entry of a list: field[k]
            index, _, why = why.partition("] ")
            pname = f"{pname}{index}]"
        suffix = "" if name in (DEFAULT_PLANT, DEFAULT_LAW) else f" ({label_text})"
        problem = (("[defaults]", f"defaults.{pname}") if pname in shared
                   else (where, f"{field}.{pname}"))
        line = f"{c.path}: {problem[0]}: {problem[1]}: {why + suffix}"
        if line not in c.problems:               # a bad [defaults] value: named once
            c.fail(*problem, why + suffix)
    if problems:
        return None
    try:
        instance = cls(**values) if kind == "plant" else cls(interface, **values)
        own = instance.problems()
    except Exception as exc:  # a plug-in may raise anything: name it
        c.fail(where, field, f"{label_text}: could not be built: {type(exc).__name__}: {exc}")
        return None
    for pname, why in own:
        c.fail(where, f"{field}.{pname}" if pname != "law" else field, why)
    if own:
        return None
    if kind == "plant":
        for attr in ("states", "outputs", "inputs"):
            if not hasattr(instance, attr):
                c.fail(where, field, f"{label_text}: does not declare {attr}")
                return None
        if not 1 <= len(instance.outputs) <= 64:
            c.fail(where, field, f"{label_text}: its output must have 1..64 components")
            return None
    return cls, label, instance


def _edges(c: _Checker, raw: Any, ids: set[str]) -> list[Edge]:
    if not isinstance(raw, list) or not raw:
        c.fail("file", "edges", "need a non-empty array of tables [[edges]]")
        return []
    edges: list[Edge] = []
    seen: set[tuple[str, str]] = set()
    for k, e in enumerate(raw):
        where = f"edges[{k}]"
        if not isinstance(e, dict):
            c.fail(where, "edges", f"must be a table, got {type(e).__name__}")
            continue
        c.unknown(e, {"from", "to", "weight"}, where)
        ends = []
        for key in ("from", "to"):
            value = e.get(key)
            if isinstance(value, int) and not isinstance(value, bool):
                value = str(value)
            if value is None:
                c.fail(where, key, "missing")
            elif not isinstance(value, str) or value not in ids:
                c.fail(where, key, f"unknown agent id {value!r}")
            else:
                ends.append(value)
        weight = c.number(e, "weight", where, positive=True, default=1.0)
        if weight is not None and weight > MAX_WEIGHT:
            c.fail(where, "weight", f"must be <= {MAX_WEIGHT:g}, got {weight!r}")
            weight = None
        if len(ends) != 2 or weight is None:
            continue
        source, listener = ends
        if source == listener:
            c.fail(where, "to", f"self-loop on agent {source!r} is not allowed")
        elif (source, listener) in seen:
            c.fail(where, "to", f"duplicate edge {source!r} -> {listener!r}")
        else:
            seen.add((source, listener))
            edges.append(Edge(listener=listener, source=source, weight=weight))
    for agent, direction in _over_degree(edges):
        c.fail("edges", "graph", f"agent {agent!r} has more than {MAX_DEGREE} {direction}-edges")
    return edges


def _over_degree(edges: list[Edge]) -> list[tuple[str, str]]:
    """(agent, "in" or "out") for every agent with more than MAX_DEGREE edges that way."""
    counts: dict[tuple[str, str], int] = {}
    for e in edges:
        counts[(e.listener, "in")] = counts.get((e.listener, "in"), 0) + 1
        counts[(e.source, "out")] = counts.get((e.source, "out"), 0) + 1
    return sorted(k for k, n in counts.items() if n > MAX_DEGREE)


def to_toml(data: dict) -> str:
    """Write topology-file data as TOML (tables, arrays of tables, inline tables)."""

    def value(v: object) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            body = v.replace("\\", "\\\\").replace('"', '\\"')
            return '"' + "".join(ch if ch.isprintable() else f"\\u{ord(ch):04x}"
                                 for ch in body) + '"'
        if isinstance(v, float):
            if v != v:
                return "nan"
            if v in (float("inf"), float("-inf")):
                return "inf" if v > 0 else "-inf"
            return repr(v)
        if isinstance(v, int):
            return str(v)
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v) + "]"
        if isinstance(v, dict):
            return "{" + ", ".join(f"{k} = {value(x)}" for k, x in v.items()) + "}"
        raise TypeError(f"cannot write {type(v).__name__} as TOML")

    def is_table_array(v: object) -> bool:
        return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)

    lines = [f"{k} = {value(v)}" for k, v in data.items()
             if not isinstance(v, dict) and not is_table_array(v)]
    for k, v in data.items():
        if isinstance(v, dict):
            lines.append(f"[{k}]")
            lines += [f"{kk} = {value(vv)}" for kk, vv in v.items()]
        elif is_table_array(v):
            for item in v:
                lines.append(f"[[{k}]]")
                lines += [f"{kk} = {value(vv)}" for kk, vv in item.items()]
    return "\n".join(lines) + "\n"
