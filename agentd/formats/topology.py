"""Topology files (TOML): agents, plants, gains, edges and run settings, fully validated.

Loading never executes anything from the file; regressors go through agentd.expr. Every
problem is reported as "<file>: <where>: <field>: <reason>", all of them at once.
"""

from __future__ import annotations

import math
import os
import re
import stat
import tomllib
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from agentd.core.closed_loop import build_integrator
from agentd.core.control import GAIN_FILE_NAMES, ControllerSpec, Gains
from agentd.core.expr import ExpressionError, compile_expression, compile_vector
from agentd.core.graph import Edge, Graph, unreachable_pairs
from agentd.core.plant import PlantParams
from agentd.core.spec import (
    COUPLINGS,
    RESTART_POLICIES,
    AgentSpec,
    HostSpec,
    RunSettings,
    Topology,
)

ID_PATTERN = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
# A host name is a certificate's common name and a file name in the keys directory.
HOST_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,62}$")
MAX_HOSTS = 256
GAIN_FIELDS = {file_name: attr for attr, file_name in GAIN_FILE_NAMES.items()}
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


def load(path: str | Path, limits: Limits = DEFAULT_LIMITS) -> Topology:
    """Read and validate a topology file; TopologyError lists every problem. Only a
    regular file of at most limits.max_file_bytes of UTF-8 TOML is read (a FIFO, a device
    or a directory is refused without being opened)."""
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
    if len(raw) > limits.max_file_bytes:
        raise TopologyError([f"{path}: larger than {limits.max_file_bytes} bytes"])
    global _last_loaded
    if _last_loaded is not None and _last_loaded[:3] == (path, raw, limits):
        return _last_loaded[3]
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
    topo = parse(data, path, limits)
    _last_loaded = (path, raw, limits, topo)
    return topo


# The last file load() validated: (path, its bytes, limits, the Topology). The same bytes
# give the same frozen Topology, so it is handed out again without parsing: a launcher's
# zygote loads the file once and every child it forks inherits this (at 64 agents the
# parse, ~45 ms each, was a third of a child's start-up CPU). The file is read every time.
_last_loaded: tuple[str, bytes, Limits, Topology] | None = None


def parse(data: dict, path: str = "<topology>", limits: Limits = DEFAULT_LIMITS) -> Topology:
    c = _Checker(path)
    c.limits = limits
    c.unknown(data, {"name", "description", "run", "defaults", "agents", "edges", "hosts"},
              "file")
    run = c.table(data, "run", "file")
    c.unknown(run, {"order", "dt", "t_end", "tolerance", "coupling", "telemetry_batch",
                    "checkpoint_every", "restart", "max_restarts"}, "[run]", "run.")
    settings = _settings(c, run)
    order = settings.order if settings else 1
    defaults = c.table(data, "defaults", "file", required=False)
    c.unknown(defaults, set(GAIN_FIELDS), "[defaults]", "defaults.")
    gains_default = {k: c.number(defaults, k, "[defaults]", positive=True, prefix="defaults.")
                     for k in GAIN_FIELDS if k in defaults}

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
    for k, raw in enumerate(raw_agents):
        agent = _agent(c, raw, k, order, gains_default, seen)
        if agent is not None:
            agents.append(agent)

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
    if c.problems:
        raise TopologyError(c.problems)
    topo = Topology(path, name, settings, tuple(agents), graph, hosts)
    _check_initial_values(c, topo)
    _check_predicted_point(c, topo)
    if c.problems:
        raise TopologyError(c.problems)
    return topo


def _check_predicted_point(c: _Checker, topo: Topology) -> None:
    """The consensus point the summary compares with must be a number: initial values near
    the largest float (1e308) make omega^T xbar overflow."""
    with np.errstate(all="ignore"):
        point = topo.predicted_consensus()
    if not math.isfinite(point):
        c.fail("agents", "controller.xbar", f"the predicted consensus point is {point!r} "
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
    """Evaluate every regressor and law at the initial state: a non-finite value there
    (`1e999`, `x/0`, `log(-1)`, `9**9**9**9`) is refused before anything runs."""
    x0 = {a.id: a.x0 for a in topo.agents}
    v0 = {a.id: a.v0 for a in topo.agents}
    for k, a in enumerate(topo.agents):
        where = f"agents[{k}] (id {a.id!r})"
        measured = [a.x0, a.v0][:topo.settings.order]
        for p, value in enumerate(a.plant.phi(measured)):
            if not math.isfinite(value):
                c.fail(where, f"plant.phi[{p}]", f"is {value!r} at the initial state "
                                                 f"({a.phi_text[p]!r})")
                break
        else:
            nbrs = topo.graph.in_neighbours(a.id)
            integ = build_integrator(a, [w for _, w in nbrs], topo.settings.dt, traced=False)
            d, signals = integ.dynamics.derivative(integ.y, [x0[j] for j, _ in nbrs],
                                                   [v0[j] for j, _ in nbrs])
            if not all(math.isfinite(v) for v in [*d, *signals]):
                c.fail(where, "controller", "the control law is not finite at the initial "
                                            "state (gains or initial values too large)")


def _settings(c: _Checker, run: dict) -> RunSettings | None:
    before = len(c.problems)
    order = run.get("order")
    if order not in (1, 2) or isinstance(order, bool):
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
    every = run.get("checkpoint_every", RunSettings.checkpoint_every)
    if isinstance(every, bool) or not isinstance(every, int) or not 0 <= every <= 100_000:
        c.fail("[run]", "run.checkpoint_every", f"must be an integer in 0..100000 (0: no "
                                                f"checkpoints), got {every!r}")
    restart = run.get("restart", "never")
    if restart not in RESTART_POLICIES:
        c.fail("[run]", "run.restart", f"must be one of {RESTART_POLICIES}, got {restart!r}")
    most = run.get("max_restarts", RunSettings.max_restarts)
    if isinstance(most, bool) or not isinstance(most, int) or not 0 <= most <= 1000:
        c.fail("[run]", "run.max_restarts", f"must be an integer in 0..1000, got {most!r}")
    if len(c.problems) > before:
        return None
    settings = RunSettings(order, dt, t_end, tol, coupling, batch, every, restart, most)
    return _check_grid(c, settings, "[run]")


def _check_grid(c: _Checker, s: RunSettings, where: str) -> RunSettings | None:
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
    if s.restart == "on-failure" and s.checkpoint_every == 0:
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
    for key, most in (("checkpoint_every", 100_000), ("max_restarts", 1000)):
        if key in changes and not (isinstance(changes[key], int)
                                   and 0 <= changes[key] <= most):
            c.fail("command line", "--" + key.replace("_", "-"),
                   f"must be an integer in 0..{most} (as in [run])")
    if c.problems:
        raise TopologyError(c.problems)
    settings = _check_grid(c, replace(topo.settings, **changes), "command line")
    if settings is None:
        raise TopologyError(c.problems)
    return replace(topo, settings=settings)


def _agent(c: _Checker, raw: Any, k: int, order: int, gains_default: dict,
           seen: set[str]) -> AgentSpec | None:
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
    x0 = c.number(raw, "x0", where)
    v0 = c.number(raw, "v0", where, default=0.0)
    if order == 1 and "v0" in raw:
        c.fail(where, "v0", "only second-order agents (run.order = 2) have a velocity")

    plant = c.table(raw, "plant", where)
    c.unknown(plant, {"b", "theta", "phi"}, where, "plant.")
    b = c.number(plant, "b", where, nonzero=True, prefix="plant.")
    theta = c.numbers(plant, "theta", where, prefix="plant.")
    phi_text, phi = _regressor(c, plant, where, order)
    if theta is not None and phi_text is not None and len(theta) != len(phi_text):
        c.fail(where, "plant.theta", f"has {len(theta)} entries but plant.phi has "
                                     f"{len(phi_text)} (theta_i and phi_i must both be in R^l_i)")

    ctrl = c.table(raw, "controller", where, required=False)
    c.unknown(ctrl, {"xbar", "theta_hat0", "zeta0", *GAIN_FIELDS}, where, "controller.")
    xbar = c.number(ctrl, "xbar", where, default=x0 if x0 is not None else 0.0,
                    prefix="controller.")
    gains = {}
    for name, attr in GAIN_FIELDS.items():
        if name in ctrl:
            gains[attr] = c.number(ctrl, name, where, positive=True, prefix="controller.")
        elif name in gains_default:
            gains[attr] = gains_default[name]
        elif name == "lambda" and order == 1:
            gains[attr] = 0.0
        else:
            c.fail(where, f"controller.{name}", "missing (and no [defaults] value)")
    n_params = len(phi_text) if phi_text else 0
    theta_hat0 = c.numbers(ctrl, "theta_hat0", where, prefix="controller.",
                           default=[0.0] * n_params)
    if theta_hat0 is not None and phi_text is not None and len(theta_hat0) != n_params:
        c.fail(where, "controller.theta_hat0", f"has {len(theta_hat0)} entries, "
                                               f"phi has {n_params}")
    zeta0 = c.number(ctrl, "zeta0", where, default=0.0, prefix="controller.")
    if len(c.problems) > before or agent_id is None:
        return None
    g = Gains(**gains)
    return AgentSpec(
        id=agent_id, x0=x0, v0=v0 if order == 2 else 0.0,
        plant=PlantParams(order, b, tuple(theta), phi),
        controller=ControllerSpec(order, xbar, g, phi, n_params, tuple(theta_hat0), zeta0),
        phi_text=tuple(phi_text))


def _regressor(c: _Checker, plant: dict, where: str, order: int):
    raw = plant.get("phi")
    if raw is None:
        c.fail(where, "plant.phi", "missing")
        return None, None
    texts = raw if isinstance(raw, list) else [raw]
    if not texts or not all(isinstance(t, str) for t in texts):
        c.fail(where, "plant.phi", "must be an expression string or a non-empty list of them")
        return None, None
    if len(texts) > c.limits.max_regressor_terms:
        c.fail(where, "plant.phi", f"{len(texts)} terms, more than the limit of "
                                   f"{c.limits.max_regressor_terms}")
        return None, None
    variables = ("x",) if order == 1 else ("x", "v")
    for k, text in enumerate(texts):
        try:
            compile_expression(text, variables)   # checked one by one: the term named
        except ExpressionError as exc:
            c.fail(where, f"plant.phi[{k}]", f"{exc} in {text!r}")
            return None, None
    return texts, compile_vector(texts, variables)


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
