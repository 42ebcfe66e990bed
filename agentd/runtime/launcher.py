"""The launcher: one OS process per agent plus an observer, on one machine, or the part of
a run that lives on one host of a LAN.

It opens a Zenoh "hub" session listening on a free 127.0.0.1 port, the rendezvous every
child connects to, starts the children in their own process groups (forked from a
pre-imported zygote, agentd.runtime.zygote, unless --spawn exec), relays their progress,
stops all of them when one fails or on Ctrl-C, and prints the summary. Children report JSON
lines on stdout; their stderr is shown prefixed.

Single machine (default): children are peers that find each other through the hub by
gossip and exchange directly. Above MESH_LIMIT processes a full mesh costs too much (63
links per agent at N = 64), so the peers link along the graph's edges only (each agent to
its neighbours, the observer to every agent), without gossip; with loopback TCP links they
are clients of the hub router instead. LAN (any of --listen, --connect, --multicast,
--zenoh-config): the hub is a Zenoh router that also listens/connects/scouts as asked,
and the children are Zenoh clients of their local hub, so hosts are joined by hub-to-hub
links only.
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import re
import secrets
import shutil
import signal
import socket
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

from agentd.core.samples import batch_count
from agentd.core.spec import Topology
from agentd.formats import results as results_doc
from agentd.formats import wire
from agentd.runtime.child import ChildSpec, resumed
from agentd.runtime.exit_codes import NOT_RESTARTED, ExitCode
from agentd.runtime.launch_plan import (
    OBSERVER_LINK,
    NetworkPlan,
    RunFacts,
    agent_link,
    needs_private_dir,
    plan_network,
    report,
    where_we_looked,
)
from agentd.runtime.lifecycle import PARENT_ENV, say, show
from agentd.runtime.placement import (
    MESH_LIMIT,
    child_environment,
    resolve,
    runtime_environment,
)
from agentd.runtime.signals import SignalBridge
from agentd.runtime.zenoh_config import NetworkOptions, open_session, with_lease
from agentd.runtime.zygote_client import ForkedProcess, Zygote

STOP_GRACE_S = 5.0
OBSERVER_GRACE_S = 20.0
MAX_LINE = 1 << 20            # a child's output line longer than this is cut (never fatal)
REPORT_GRACE_S = 5.0          # after a start-barrier failure: time for the others' reports
HUNG_AFTER_S = 5.0            # restart policy: a child silent this long is killed, once it
                              # has spoken; before its first line it has start_timeout (a
                              # restarted observer reads the recording so far first)
SILENT_AFTER_S = 1.5          # a live child reports every 0.5 s: silent this long when the
                              # run fails, it is named as the likely cause (a stopped agent)
RUN_ID_PROBE_S = 0.5          # LAN mode: how long to look for a run already using our id
START_MARGIN_S = 0.2          # realtime: tick 0 this long after the last agent's barrier
PRIVATE_DIR_PREFIX = "agentd-"   # Unix-socket links: <tmp>/agentd-<launcher pid>-<random>/


def new_run_id() -> str:
    return time.strftime("%Y%m%d-%H%M%S") + "-" + secrets.token_hex(3)


def free_loopback_endpoint() -> str:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


@dataclass(frozen=True)
class LaunchOptions:
    run_id: str
    record: str | None                    # .rrd path, or None for no observer
    child: ChildSpec | None = None        # what every child shares (role, network: its own)
    agents: tuple[str, ...] | None = None  # subset to start here (None: all; () : none)
    expect_observer: bool = False          # the run is recorded on another host
    start_timeout: float = 30.0
    json_path: str | None = None
    quiet: bool = False
    resume: bool = False                   # this host's processes continue from checkpoints
    error_estimate: Callable[[], dict | None] | None = None   # a centralised side run
    placement: str = "auto"               # CPUs of the children's threads (placement.py)
    local_links: str = "unix"              # this host's links: "unix" sockets or loopback "tcp"
    spawn: str = "fork"                    # children forked from a zygote, or "exec"
    hung_after: float = HUNG_AFTER_S       # restart policy: silent this long is hung


@dataclass
class Child:
    name: str
    proc: asyncio.subprocess.Process | ForkedProcess
    spec: ChildSpec
    index: int                             # its place among this host's children (its CPU)
    events: list[dict] = field(default_factory=list)
    step: int = 0
    heard: float = 0.0                     # monotonic time of its last output line
    spoke: bool = False                    # has output a line since it was (re)started
    restarts: int = 0

    def hung(self, now: float, start_grace: float, after: float = HUNG_AFTER_S) -> bool:
        """Silent for longer than a live child ever is (it reports every 0.5 s), or, before
        its first line, for longer than a start-up may take."""
        return now - self.heard > (after if self.spoke else start_grace)


class Launcher:
    def __init__(self, topo: Topology, opts: LaunchOptions, net: NetworkOptions) -> None:
        self.topo, self.opts, self.net = topo, opts, net
        self.children: list[Child] = []
        self.failed: list[tuple[str, int]] = []
        self.silent: list[str] = []              # children silent when the run failed
        self.disk: dict[str, list[str]] = {}     # run directory problems -> who had them
        self.interrupted = False
        self._stop = asyncio.Event()
        self._private_dir: str | None = None     # holds this run's Unix sockets (0700)
        self._zygote: Zygote | None = None       # forks the children (--spawn fork)
        self.spawned_s: float | None = None      # when every child had been started
        self._started_realtime = False           # the start time has been put

    def _spec(self, role: str, link: str, **own: object) -> ChildSpec:
        return replace(self.opts.child, role=role, network=self.plan.of(link), **own)

    async def _start(self, spec: ChildSpec, index: int
                     ) -> asyncio.subprocess.Process | ForkedProcess:
        placement = resolve(self.opts.placement, self._process_count(), MESH_LIMIT,
                            realtime=self.topo.settings.execution == "realtime")
        env = {**os.environ, PARENT_ENV: str(os.getpid()), **runtime_environment(),
               **child_environment(index, placement, role=spec.role,
                                   agents=len(self._local_agents()))}
        if self._zygote is not None:
            try:
                return await self._zygote.spawn(spec, env)
            except OSError as exc:
                self._say(f"launcher: cannot fork from the zygote ({exc}); starting "
                          "children with exec")
                zygote, self._zygote = self._zygote, None
                await zygote.close()
        return await asyncio.create_subprocess_exec(
            *spec.argv(), stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE,
            stdin=asyncio.subprocess.DEVNULL, start_new_session=True, env=env)

    async def _spawn(self, spec: ChildSpec) -> None:
        index = len(self.children)
        self.children.append(Child(spec.name, await self._start(spec, index), spec, index,
                                   heard=time.monotonic()))

    async def _read_events(self, child: Child) -> None:
        async for line in lines(child.proc.stdout):
            child.heard, child.spoke = time.monotonic(), True
            try:
                event = json.loads(line)
            except ValueError:
                self._say(f"[{child.name}] {line.decode(errors='replace').rstrip()}")
                continue
            if event.get("event") == "progress":
                child.step = event["step"]
            elif event.get("event") == "disk":
                self._note_disk(event)
            else:
                event["launcher_s"] = time.perf_counter() - self.t0   # when it arrived
                child.events.append(event)
                if event.get("event") == "started" and self.topo.settings.execution == \
                        "realtime":
                    self._start_realtime()

    async def _relay_stderr(self, child: Child) -> None:
        async for line in lines(child.proc.stderr):
            self._say(f"[{child.name}] {line.decode(errors='replace').rstrip()}")

    async def _watch(self, child: Child) -> None:
        while True:
            await asyncio.gather(self._read_events(child), self._relay_stderr(child))
            code = await child.proc.wait()
            if (code in (ExitCode.OK, ExitCode.RECORDING_SUSPECT) or self._stop.is_set()
                    or not self._may_restart(child, code)):
                break
            child.restarts += 1
            self._say(f"launcher: {child.name} {_ended(code)}; restarting it "
                      f"({child.restarts} of {self.topo.deployment.max_restarts}), it resumes "
                      "from its checkpoint")
            child.spec, child.heard, child.spoke = resumed(child.spec), time.monotonic(), False
            child.proc = await self._start(child.spec, child.index)
        if code == 0 or self._stop.is_set():
            return
        if code == ExitCode.RECORDING_SUSPECT and child.name == "observer":
            return                    # complete, and reported in _report (status suspect)
        self.failed.append((child.name, code))
        self._note_silent()
        if code == ExitCode.START_TIMEOUT:
            # The others are at their own start barriers: let each one report whom it
            # missed (bounded), then stop the rest.
            self._say(f"launcher: {child.name} gave up at the start barrier")
            await self._collect_start_reports()
        else:
            self._say(f"launcher: {child.name} exited with code {code}; stopping the run")
        self._stop.set()

    def _note_disk(self, event: dict) -> None:
        """A child could not use the run directory or the recording (a full disk, corrupt
        checkpoints): named once per problem, with every child it happened to (a full disk
        hits them all)."""
        text = str(event.get("text"))
        if text not in self.disk:
            self.disk[text] = []
            self._say(f"launcher: {text}; {event.get('then')}")
        self.disk[text].append(str(event.get("id")))

    def _disk_reasons(self) -> list[str]:
        def who(ids: list[str]) -> str:
            agents = sorted(set(ids) - {"observer"})
            names = ([f"agent{'s' if len(agents) > 1 else ''} {', '.join(agents)}"] if agents
                     else []) + (["the observer"] if "observer" in ids else [])
            return " and ".join(names)
        return [f"{text}: {who(ids)}" for text, ids in self.disk.items()]

    def _note_silent(self) -> None:
        """When the first child fails: the running children that have been silent for
        SILENT_AFTER_S. An agent that waited in vain names the sender it missed, which may
        itself be waiting; the one that stopped (SIGSTOP, a hang) is the one not talking."""
        if self.failed[1:]:
            return
        now = time.monotonic()
        for c in self.children:
            if c.proc.returncode is None and c.spoke and now - c.heard > SILENT_AFTER_S:
                self.silent.append(f"{c.name} had been silent for {now - c.heard:.1f} s "
                                   "when the run failed (stopped or hung?)")
                self._say(f"launcher: {self.silent[-1]}")

    def _may_restart(self, child: Child, code: int) -> bool:
        s = self.topo.deployment
        if s.restart != "on-failure" or code in NOT_RESTARTED:
            return False
        if child.restarts >= s.max_restarts:
            self._say(f"launcher: {child.name} {_ended(code)} after {child.restarts} "
                      "restarts (max_restarts); the run fails")
            return False
        return True

    async def _watch_for_hangs(self) -> None:
        """With restart = on-failure: a child silent for HUNG_AFTER_S (stopped, deadlocked:
        a live agent or observer reports every 0.5 s) is killed, and so restarted; one that
        has not spoken since it started gets the start timeout (start-up on a loaded machine,
        a restarted observer reading the recording so far, can take longer than 5 s)."""
        if self.topo.deployment.restart != "on-failure":
            return
        while True:
            await asyncio.sleep(0.5)
            now = time.monotonic()
            for c in self.children:
                if c.proc.returncode is None and c.hung(now, self.opts.start_timeout,
                                                        self.opts.hung_after):
                    self._say(f"launcher: {c.name} silent for {now - c.heard:.1f} s "
                              "(stopped or hung); killing it")
                    c.heard = now
                    _signal_group(c.proc.pid, signal.SIGKILL)

    async def _collect_start_reports(self) -> None:
        def settled() -> bool:
            return all(c.proc.returncode is not None
                       or any(e.get("event") == "started" for e in c.events)
                       for c in self.children if c.name != "observer")

        deadline = time.perf_counter() + self.opts.start_timeout + REPORT_GRACE_S
        while not settled() and time.perf_counter() < deadline:
            await asyncio.sleep(0.05)
        for c in self.children:
            if c.proc.returncode is not None and c.proc.returncode != 0 and c.name not in (
                    n for n, _ in self.failed):
                self.failed.append((c.name, c.proc.returncode))

    def _start_realtime(self) -> None:
        """Once every agent is past its barrier: tick 0's time, START_MARGIN_S from now, to
        every agent (wall-clock seconds; each turns it into its own monotonic clock)."""
        started = {c.name for c in self.children
                   if any(e.get("event") == "started" for e in c.events)}
        if self._started_realtime or not all(f"agent {a}" in started
                                             for a in self._local_agents()):
            return
        self._started_realtime = True
        self.hub.put(wire.start_key(self.opts.run_id),
                     json.dumps({"t0": time.time() + START_MARGIN_S}))

    def _say(self, text: str) -> None:
        say(text)            # a reader gone (`| head`) must not end the run or lose its JSON

    async def _progress(self) -> None:
        steps = self.topo.settings.n_steps
        tty = sys.stderr.isatty()
        while True:
            await asyncio.sleep(1.0)
            agents = [c for c in self.children if c.name != "observer"]
            if self.opts.quiet or not agents:
                continue
            n = min(c.step for c in agents)
            line = (f"step {n}/{steps} ({100 * n / steps:4.1f} %)  "
                    f"t = {n * self.topo.settings.dt:.2f} s  "
                    f"wall {time.perf_counter() - self.t0:.1f} s")
            observer = next((c for c in self.children if c.name == "observer"), None)
            if observer is not None:      # how far the recording is (its batches so far)
                total = len(self.topo.agents) * batch_count(steps,
                                                            self.topo.deployment.telemetry_batch)
                line += f"  recorded {observer.step}/{total} batches"
            say(f"\r{line}" if tty else line, end="" if tty else "\n")

    async def _terminate(self) -> None:
        """SIGTERM to every child still running; SIGKILL after a grace period (longer for
        the observer, which merges its recording's segments on the way out)."""
        alive = [c for c in self.children if c.proc.returncode is None]
        for c in alive:
            _signal_group(c.proc.pid, signal.SIGTERM)

        async def stop(c: Child) -> None:
            grace = OBSERVER_GRACE_S if c.name == "observer" else STOP_GRACE_S
            try:
                await asyncio.wait_for(c.proc.wait(), grace)
            except TimeoutError:
                self._say(f"launcher: {c.name} did not stop within {grace:g} s; killed")
                _signal_group(c.proc.pid, signal.SIGKILL)
                await c.proc.wait()

        await asyncio.gather(*(stop(c) for c in alive))

    def interrupt(self) -> None:
        if not self.interrupted:
            self.interrupted = True
            self._say("\nlauncher: interrupted; stopping every process")
        self._stop.set()

    async def run(self) -> int:
        self.t0 = time.perf_counter()
        self.t0_clock = time.monotonic()    # the children's clock for `started` events
        self.plan = self._network_plan()
        lease = self.opts.child.faults.lease_s if self.opts.child else 0.0
        try:
            hub = self.hub = open_session(with_lease(self.plan.hub, lease) if lease
                                          else self.plan.hub)
        except Exception as exc:        # zenoh.ZError: e.g. an endpoint that cannot be bound
            self._remove_private_dir()
            self._say(f"launcher: cannot open the Zenoh hub: {exc}")
            self._write_json({"status": "failed", "reasons": [f"Zenoh hub: {exc}"],
                              "run_id": self.opts.run_id})
            return ExitCode.BAD_INPUT
        progress = asyncio.create_task(self._progress())
        hangs = asyncio.create_task(self._watch_for_hangs())
        try:
            if self.opts.spawn == "fork":
                try:
                    self._zygote = await Zygote.start({**os.environ,
                                                       PARENT_ENV: str(os.getpid())})
                except OSError as exc:
                    self._say(f"launcher: cannot start the zygote ({exc}); starting "
                              "children with exec")
            if self.net.is_lan:
                clash = await self._already_running(hub)
                if clash:
                    self._say(f"launcher: run id {self.opts.run_id} is already in use on this "
                              f"Zenoh network by {', '.join(clash)}; choose another --run-id")
                    self._write_json({"status": "failed", "run_id": self.opts.run_id,
                                      "reasons": [f"run id in use by {', '.join(clash)}"]})
                    return ExitCode.BAD_INPUT
            if self.opts.record:
                await self._spawn(self._spec("observer", OBSERVER_LINK, out=self.opts.record))
            observed = bool(self.opts.record) or self.opts.expect_observer
            for k, a in enumerate(self._local_agents()):
                await self._spawn(self._spec("agent", agent_link(k), agent_id=a,
                                             record=observed))
            self.spawned_s = time.perf_counter() - self.t0
            watchers = [asyncio.create_task(self._watch(c)) for c in self.children]
            all_done = asyncio.ensure_future(asyncio.gather(*watchers))
            stop = asyncio.ensure_future(self._stop.wait())
            await asyncio.wait([all_done, stop], return_when=asyncio.FIRST_COMPLETED)
            if self._stop.is_set():
                await self._terminate()
            await all_done
            stop.cancel()
        finally:
            progress.cancel()
            hangs.cancel()
            if any(c.proc.returncode is None for c in self.children):
                await self._terminate()
            if self._zygote is not None:
                await self._zygote.close()
            hub.close()
            self._remove_private_dir()
        if sys.stderr.isatty() and not self.opts.quiet:
            say("")
        return self._report(time.perf_counter() - self.t0)

    def _network_plan(self) -> NetworkPlan:
        """This host's links (launch_plan.plan_network), after making the private
        directory of its Unix sockets or finding a free loopback port for its hub."""
        private = needs_private_dir(self.net, self.opts.local_links)
        if private:
            self._private_dir = private_dir()
        edges = ((e.source, e.listener) for e in self.topo.graph.edges)
        return plan_network(self.net, self._local_agents(), edges, bool(self.opts.record),
                            private_dir=self._private_dir,
                            loopback=None if private else free_loopback_endpoint())

    def _process_count(self) -> int:
        return len(self._local_agents()) + (1 if self.opts.record else 0)

    def _remove_private_dir(self) -> None:
        if self._private_dir:
            shutil.rmtree(self._private_dir, ignore_errors=True)
            self._private_dir = None

    async def _already_running(self, hub) -> list[str]:
        """Agents we would start (or the observer) already alive under this run id."""
        run = self.opts.run_id
        mine = {wire.alive_key(run, a): f"agent {a}" for a in self._local_agents()}
        if self.opts.record:
            mine[wire.observer_alive_key(run)] = "observer"
        await asyncio.sleep(RUN_ID_PROBE_S)          # let the hub's links come up

        def probe() -> list[str]:
            replies = hub.liveliness().get(f"agentd/{run}/alive/**", timeout=RUN_ID_PROBE_S)
            keys = {str(r.ok.key_expr) for r in replies if r.ok is not None}
            return sorted(mine[k] for k in keys & mine.keys())
        return await asyncio.to_thread(probe)

    def _local_agents(self) -> list[str]:
        if self.opts.agents is None:
            return [a.id for a in self.topo.agents]
        return list(self.opts.agents)

    def _passed_s(self, started: dict) -> float:
        """When (launcher time) an agent passed its start barrier: its `started` event's
        own time on this host's monotonic clock. The arrival time can be seconds later:
        the launcher reads its children's events only once it has started them all. The
        arrival time if `at` is missing or not plausible (never after the arrival)."""
        arrived = started["launcher_s"]
        at = started.get("at")
        if not isinstance(at, float) or not math.isfinite(at):
            return arrived
        return min(max(at - self.t0_clock, 0.0), arrived)

    def _results(self) -> dict[str, dict]:
        """Each child's result event; an agent's with `started_s`, when (launcher time) it
        passed its start barrier, so run_s can be placed on the launcher's clock."""
        out = {}
        for c in self.children:
            started = None
            for e in c.events:
                if e.get("event") == "started":
                    started = self._passed_s(e)
                elif e.get("event") in ("result", "recorded"):
                    out[e.get("id", "observer")] = (e if started is None
                                                    else {**e, "started_s": started})
        return out

    def _startup_s(self) -> float | None:
        """Seconds from launch until the last agent passed its start barrier."""
        times = [self._passed_s(e) for c in self.children for e in c.events
                 if e.get("event") == "started"]
        return max(times) if times else None

    def _report(self, wall: float) -> int:
        facts = RunFacts(
            run_id=self.opts.run_id, wall_s=wall, local_agents=tuple(self._local_agents()),
            results=self._results(), failed=tuple(self.failed),
            events=tuple(e for c in self.children for e in c.events),
            silent=tuple(self.silent), disk=tuple(self._disk_reasons()),
            interrupted=self.interrupted, split=self.opts.agents is not None,
            where_we_looked=where_we_looked(self.net, self.opts.run_id))
        outcome = report(self.topo, facts)
        for line in outcome.table:
            show(line)
        for line in outcome.warnings:
            self._say(f"launcher: {line}")
        document = dict(outcome.document)
        if outcome.succeeded or outcome.status == "suspect":
            estimate = self.opts.error_estimate() if self.opts.error_estimate else None
            document.update(error_estimate=estimate, launcher_cpu_s=time.process_time(),
                            startup_s=self._startup_s(), spawned_s=self.spawned_s)
        self._write_json({"status": outcome.status, **document})
        return outcome.code

    def _write_json(self, data: dict) -> None:
        if not self.opts.json_path:
            return
        data = results_doc.document("launch", self.topo, data.pop("status"), **data)
        try:
            with open(self.opts.json_path, "w") as fh:
                json.dump(data, fh, indent=1)
        except OSError as exc:
            self._say(f"launcher: could not write {self.opts.json_path}: {exc.strerror}")


async def lines(stream: asyncio.StreamReader):
    """The lines of a child's pipe, of any length: a line over MAX_LINE bytes is cut there
    (the rest of it is skipped), never an error."""
    pending, skipping = b"", False
    while chunk := await stream.read(1 << 16):
        pending += chunk
        *complete, pending = pending.split(b"\n")
        for line in complete:
            if skipping:                 # the tail of a line already cut
                skipping = False
                continue
            yield line[:MAX_LINE]
        if len(pending) > MAX_LINE:
            if not skipping:
                yield pending[:MAX_LINE]
            pending, skipping = b"", True
    if pending and not skipping:
        yield pending[:MAX_LINE]


SOCKET_PATH_MAX = 107     # bytes of a Unix socket path (sun_path holds 108 with the NUL)
LONGEST_SOCKET = "/a9999.sock"


def private_dir() -> str:
    """A new directory for this run's Unix sockets, only this user can enter (0700); in the
    system's temporary directory, or in /tmp if $TMPDIR is too long for socket paths. Ones
    left by launchers that were killed are removed first."""
    root = tempfile.gettempdir()
    longest = f"{root}/{PRIVATE_DIR_PREFIX}{os.getpid()}-{'x' * 8}{LONGEST_SOCKET}"
    if len(os.fsencode(longest)) > SOCKET_PATH_MAX:
        root = "/tmp"
    remove_stale_private_dirs(root)
    return tempfile.mkdtemp(prefix=f"{PRIVATE_DIR_PREFIX}{os.getpid()}-", dir=root)


def remove_stale_private_dirs(root: str) -> list[str]:
    """Remove the private directories of this user's launchers that are gone (a SIGKILLed
    launcher cannot clean up after itself); returns what was removed."""
    removed = []
    with os.scandir(root) as entries:
        for entry in entries:
            match = re.fullmatch(rf"{PRIVATE_DIR_PREFIX}(\d+)-\w+", entry.name)
            if (match is None or not entry.is_dir(follow_symlinks=False)
                    or entry.stat(follow_symlinks=False).st_uid != os.getuid()
                    or _process_exists(int(match[1]))
                    or _hub_answers(os.path.join(entry.path, "hub.sock"))):
                continue
            shutil.rmtree(entry.path, ignore_errors=True)
            removed.append(entry.path)
    return removed


def _hub_answers(path: str) -> bool:
    """A launcher in another PID namespace is not seen by its pid: a hub socket that accepts
    a connection belongs to a live run."""
    with socket.socket(socket.AF_UNIX) as probe:
        try:
            probe.connect(path)
        except OSError:
            return False
    return True


def _process_exists(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:          # another user's process
        return True
    return True


def _ended(code: int) -> str:
    return f"was killed by signal {-code}" if code < 0 else f"exited with code {code}"


def _signal_group(pid: int, sig: int) -> None:
    try:
        os.killpg(pid, sig)
    except ProcessLookupError:
        pass


def main(topo: Topology, opts: LaunchOptions, net: NetworkOptions) -> int:
    signals = SignalBridge((signal.SIGINT, signal.SIGTERM))

    async def run() -> int:
        launcher = Launcher(topo, opts, net)
        with signals.attached(asyncio.get_running_loop(), lambda _signum: launcher.interrupt()):
            return await launcher.run()

    return asyncio.run(run())
