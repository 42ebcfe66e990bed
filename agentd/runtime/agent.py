"""One agent as its own asyncio process with its own Zenoh session: the Zenoh plumbing
(entities, liveliness, queries, telemetry, checkpoints) and the control plane around the
driver of its agentd.core.node.AgentNode (agentd.runtime.lockstep).

Protocol (README "Distributed execution"): declare subscriptions to the in-neighbours' stage
keys, then the `alive` token; wait until in- and out-neighbours (and the observer, when
recording) are alive; then drive the node: publish its stage values, deliver the
in-neighbours' values, advance. After the last sample, declare `done` and stay until every
out-neighbour is done and the observer has recorded this agent. Events go to stdout as JSON
lines.

Threads: the asyncio loop is the control plane (liveliness, signals, queries, progress,
watchdog); the lockstep runs in one worker thread that blocks on Zenoh ring channels, so no
Python code runs on Zenoh's threads and nothing a peer sends can block Zenoh's receive path
(a ring keeps the newest values and never waits). A value lost in a ring or on a link is
fetched from the sender's served window. The control plane wakes a blocked worker with a
session-local put.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import queue
import resource
import shutil
import time
from dataclasses import dataclass

import zenoh

from agentd.core.closed_loop import NonFiniteState
from agentd.core.node import AgentNode, build_node
from agentd.core.sampled import SampledNode, build_sampled_node
from agentd.core.schedule import STAGES
from agentd.core.spec import Topology
from agentd.core.twin import link_report
from agentd.core.window import WindowNode, build_window_node
from agentd.formats import checkpoint, wire
from agentd.runtime import faults
from agentd.runtime.exit_codes import ExitCode
from agentd.runtime.lifecycle import emit, run_process, run_thread, say
from agentd.runtime.lockstep import WAKE, LockstepDriver, NeighbourLost
from agentd.runtime.pacing import Pacer
from agentd.runtime.patience import Patience
from agentd.runtime.placement import express_stages
from agentd.runtime.presence import Presence
from agentd.runtime.realtime import RealtimeDriver
from agentd.runtime.served import BatchHistory, serve_queries
from agentd.runtime.window_driver import WindowDriver
from agentd.runtime.zenoh_config import NetworkOptions, open_session

EXIT_OK, EXIT_START_TIMEOUT, EXIT_RUN_FAILED, EXIT_END_TIMEOUT, EXIT_DISK = (
    ExitCode.OK, ExitCode.START_TIMEOUT, ExitCode.RUN_FAILED, ExitCode.END_TIMEOUT,
    ExitCode.DISK)
RING_CAPACITY = 1024          # stage messages kept per neighbour; older ones are evicted
RECOVERY_AFTER_S = 0.05       # waiting this long for one value: ask the sender's window,
RECOVERY_MAX_S = 1.0          # or up to this long while values come late (patience.py)
RECOVERY_HALF_LIFE_S = 5.0
WATCH_TICK_S = 0.02          # control-plane tick while queries come in (and the shortest)
FAILURE_SEND_S = 0.1          # a failed agent's last batch: time to leave before the close
IDLE_TICK_S = 0.1            # the longest: progress, stalls, departures; nudges when due
DEADLINE_WARN_S = 2.0         # realtime: missed ticks are said at most this often


class StartTimeout(RuntimeError):
    pass


class DiskFailure(RuntimeError):
    """The run directory cannot be written (full, read-only, I/O error) while checkpoints
    are needed for restarts: the run stops, naming it (a restart would fail the same way)."""


@dataclass(frozen=True)
class AgentOptions:
    run_id: str
    record: bool                 # an observer takes part: wait for it at start and end
    start_timeout: float = 30.0
    stall_timeout: float = 30.0  # longest wait for one stage value once running
    end_timeout: float = 30.0
    progress_interval: float = 0.5
    drop_fraction: float = 0.0   # testing only: discard this share of received stage values
    publish_pause: float = 0.0   # testing only: hold every 16th own stage value this long
    pace: float = 0.0            # at most this many simulated s per wall s (0: unpaced)
    run_dir: str | None = None   # checkpoints go to <run_dir>/agent-<id>/; None: none
    resume: bool = False         # start from the newest valid checkpoint there
    tolerate_departures: bool = False   # restart policy on: a neighbour may leave and return
    signal_at: tuple[tuple[int, str], ...] = ()   # testing only: (step, signal) to send self


class Agent:
    def __init__(self, topo: Topology, agent_id: str, opts: AgentOptions,
                 net: NetworkOptions) -> None:
        self.topo, self.id, self.opts, self.net = topo, agent_id, opts, net
        self.realtime = topo.settings.execution == "realtime"
        self.windowed = not self.realtime and topo.deployment.exchange == "window"
        self.node: AgentNode | SampledNode | WindowNode
        if self.realtime:
            self.node = build_sampled_node(topo, agent_id)
        elif self.windowed:
            self.node = build_window_node(topo, agent_id, checkpoints=bool(opts.run_dir))
        else:
            self.node = build_node(topo, agent_id)
        self.in_nbrs = self.node.neighbours
        self.out_nbrs = topo.graph.out_neighbours(agent_id)
        spill = (checkpoint.agent_dir(opts.run_dir, agent_id) / "telemetry.spill"
                 if opts.run_dir else None)
        self.history = BatchHistory(lambda k: wire.batch_key(opts.run_id, agent_id, k),
                                    spill=spill, on_spill_error=self._spill_failed)
        self._checkpoints: queue.SimpleQueue = queue.SimpleQueue()
        if self.realtime:
            self.driver: LockstepDriver | RealtimeDriver | WindowDriver = RealtimeDriver(
                self.node, put=lambda payload: None, rings={},
                publish_batches=self._publish_batches, period=topo.settings.period)
        elif self.windowed:
            self.driver = WindowDriver(self.node, opts.run_id, checkpoint=self._checkpoints.put,
                                       publish_batches=self._publish_batches,
                                       discarder=faults.Discarder(opts.drop_fraction, agent_id))
        else:
            self.driver = LockstepDriver(
                self.node, opts.run_id,
                pacer=Pacer(topo.settings.dt, opts.pace) if opts.pace > 0 else None,
                checkpoint_every=topo.deployment.checkpoint_every if opts.run_dir else 0,
                checkpoint=self._checkpoints.put, publish_batches=self._publish_batches,
                discarder=faults.Discarder(opts.drop_fraction, agent_id),
                publish_pause=opts.publish_pause)
        self._signal_at = faults.SignalAt(opts.signal_at)
        self.resumed_from: int | None = None
        self._next_beat = 0.0
        self.peers_at_start: int | None = None

    # -- Zenoh plumbing (entities live in an ExitStack: undeclared before the close) -------
    def _open(self, stack: contextlib.ExitStack) -> None:
        run, me = self.opts.run_id, self.id
        self.session = open_session(self.net)
        stack.callback(self.session.close)
        declared = []
        self._rings = {}
        for j in self.in_nbrs:
            self._rings[j] = self.session.declare_subscriber(
                wire.stage_key(run, j), zenoh.handlers.RingChannel(RING_CAPACITY))
            declared.append(self._rings[j])
        self.stage_pub = self.session.declare_publisher(    # express: placement.py
            wire.stage_key(run, me), express=express_stages(),
            congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE)
        # Telemetry never blocks the agent: a full queue drops, the observer asks again.
        self.telemetry_pub = self.session.declare_publisher(
            wire.telemetry_key(run, me), congestion_control=zenoh.CongestionControl.DROP,
            reliability=zenoh.Reliability.RELIABLE)
        self.window_q = self.session.declare_queryable(
            wire.window_key(run, me) + "/**", zenoh.handlers.RingChannel(64))
        self.history_q = self.session.declare_queryable(
            wire.history_key(run, me) + "/**", zenoh.handlers.RingChannel(64))
        declared += [self.stage_pub, self.telemetry_pub, self.window_q, self.history_q]
        if self.realtime:
            self.driver.put, self.driver.rings = self.stage_pub.put, self._rings
            self.start_sub = self.session.declare_subscriber(
                wire.start_key(run), zenoh.handlers.RingChannel(4))
            declared.append(self.start_sub)
        else:
            self.driver.attach(self.session, self._rings, self.stage_pub.put, self.window_q,
                               self._window_replies)
        keys = [wire.alive_key(run, j) for j in self.in_nbrs]
        keys += [wire.alive_key(run, j) for j in self.out_nbrs]
        keys += [wire.done_key(run, j) for j in self.out_nbrs]
        if self.opts.record:
            keys += [wire.observer_alive_key(run), wire.recorded_key(run, me)]
        in_alive = {wire.alive_key(run, j): j for j in self.in_nbrs}

        def on_change(key: str, alive: bool) -> None:
            if (not alive and key in in_alive and self._running
                    and not self.opts.tolerate_departures):
                self._abort(NeighbourLost(f"in-neighbour {in_alive[key]!r} left the run"))

        self._running = False
        self.presence = Presence(self.session, keys, on_change)
        tokens = [self.session.liveliness().declare_token(wire.alive_key(run, me))]
        self._tokens = tokens
        stack.callback(lambda: [e.undeclare() for e in reversed(declared + tokens)])
        stack.callback(self.presence.close)

    def _abort(self, error: BaseException) -> None:
        """Stop the lockstep thread (from the control plane)."""
        if self.driver.failure is None:
            self.driver.failure = error
        self._wake_all()

    def _wake_all(self) -> None:
        for j in self.in_nbrs:
            self._wake(j)

    def _wake(self, j: str) -> None:
        self.session.put(wire.stage_key(self.opts.run_id, j), WAKE,
                         allowed_destination=zenoh.Locality.SESSION_LOCAL)

    def _serve(self) -> int:
        answered = serve_queries(self.window_q, self._window_replies)
        answered += serve_queries(self.history_q, self.history.replies)
        now = time.monotonic()
        if now >= self._next_beat:               # the launcher's sign of life, every phase
            self._next_beat = now + self.opts.progress_interval
            emit("progress", id=self.id, step=self._step_now(),
                 steps=self.topo.settings.n_steps)
        return answered

    def _step_now(self) -> int:
        return self.node.steps if self.realtime else self.node.step

    def _window_replies(self, query: zenoh.Query) -> list[tuple[str, bytes]]:
        base = wire.window_key(self.opts.run_id, self.id)
        if self.windowed:           # one message: (window, iteration) or the final values
            asked = wire.iteration_request(query.parameters)
            msg = self.node.served(*asked) if asked is not None else None
            return [] if msg is None else [(f"{base}/{asked[0]}/{asked[1]}",
                                            wire.encode_window(self.id, msg))]
        first, count = wire.window_request(query.parameters)
        out = []
        for tag in range(first, first + count):
            value = self.node.served(tag)
            if value is not None:
                out.append((f"{base}/{tag}", wire.encode_stage(self.id, *value)))
        return out

    # -- phases --------------------------------------------------------------------------
    def _required_at_start(self) -> dict[str, str]:
        run = self.opts.run_id
        need = {wire.alive_key(run, j): f"agent {j}" for j in self.in_nbrs}
        need.update({wire.alive_key(run, j): f"agent {j}" for j in self.out_nbrs})
        if self.opts.record:
            need[wire.observer_alive_key(run)] = "observer"
        return need

    async def _start_barrier(self) -> None:
        need = self._required_at_start()
        ok = await self.presence.wait_until(lambda: need.keys() <= self.presence.present,
                                            self.opts.start_timeout, poll=self._serve)
        if not ok:
            missing = sorted(v for k, v in need.items() if k not in self.presence.present)
            raise StartTimeout(f"agent {self.id}: after {self.opts.start_timeout:g} s still "
                               f"missing: {', '.join(missing)} (run {self.opts.run_id}, "
                               f"connect {list(self.net.connect) or 'from config'})")
        # The Zenoh peers linked to us once everyone we need is there (the full mesh: every
        # process; the sparse mesh above MESH_LIMIT: our graph neighbours and the observer).
        self.peers_at_start = len(self.session.info.peers_zid())

    def _publish_failure(self, reason: str) -> None:
        """The samples since the last batch, with why this agent failed, for the observer:
        the recording then goes up to the failure and marks it. Given a moment to leave
        before the session closes (best effort: the run is failing anyway). Not with
        restarts on: a restarted agent mends the failure and sends the batch whole."""
        if (not self.opts.record or self.opts.tolerate_departures
                or getattr(self, "telemetry_pub", None) is None):
            return
        try:
            self.telemetry_pub.put(wire.encode_telemetry(self.node.failed_batch(reason)))
        except zenoh.ZError:
            return
        time.sleep(FAILURE_SEND_S)

    def _publish_batches(self) -> None:
        for batch in self.node.take_batches():
            payload = wire.encode_telemetry(batch)
            self.history.add(batch.first // self.topo.deployment.telemetry_batch, payload)
            self.telemetry_pub.put(payload)
        if self._signal_at:
            self._signal_at(self._step_now())

    def _write_checkpoints(self) -> None:
        """Checkpoint writer (its own thread): snapshots from the lockstep, to disk. A write
        that fails (a full disk) ends checkpointing, said once: with restarts on, the run
        stops (a restarted agent would need checkpoints it does not have); without, it goes
        on without them."""
        directory = checkpoint.agent_dir(self.opts.run_dir, self.id)
        failed = False
        while (item := self._checkpoints.get()) is not None:
            if failed:
                continue
            step, snapshot = item
            try:
                checkpoint.write(directory, step, snapshot)
            except OSError as exc:
                failed = True
                self._disk_failed("checkpoints", directory, exc)

    def _disk_failed(self, what: str, where: object, exc: OSError) -> None:
        """Reported as an event, which the launcher names once for all its agents."""
        why = exc.strerror or str(exc)
        needed = self.opts.tolerate_departures
        emit("disk", id=self.id, text=f"cannot write {what} in {self.opts.run_dir} ({why})",
             fatal=needed, then="the run stops (restarts need checkpoints)" if needed
             else f"the run goes on without {what}")
        if needed:
            self._abort(DiskFailure(f"cannot write {what} in {where} ({why})"))

    def _spill_failed(self, why: str) -> None:
        """The telemetry spill file could not be written: memory keeps the newest batches
        (an event, which the launcher names once for all its agents)."""
        emit("disk", id=self.id, text=f"cannot write the telemetry spill in "
             f"{self.opts.run_dir} ({why.rsplit(': ', 1)[-1]})", fatal=False,
             then="the observer is served from memory (the newest batches)")

    def _resume(self) -> None:
        directory = checkpoint.agent_dir(self.opts.run_dir, self.id)
        snapshot, refused = checkpoint.latest(directory)
        for line in refused:
            say(f"agent {self.id}: checkpoint refused: {line}")
        if snapshot is None and refused:
            # Its neighbours serve only the last checkpoint interval of stage values: from
            # t = 0 it would wait for values nobody has any more (and so would a restart).
            emit("disk", id=self.id, text=f"no usable checkpoint in {self.opts.run_dir} "
                 f"(every one of {len(refused)} is corrupt)", fatal=True,
                 then="the agent cannot resume; start the run again")
            raise DiskFailure(f"every checkpoint in {directory} is corrupt")
        if snapshot is not None:
            try:
                self.node.restore(snapshot)
            except (ValueError, KeyError, TypeError) as exc:   # another exchange's, say
                say(f"agent {self.id}: checkpoint refused: {exc}")
                snapshot = None
            else:
                self.resumed_from = self.node.step
        if snapshot is None:
            say(f"agent {self.id}: no usable checkpoint in {directory}; starting from t = 0")
        self.driver.catching_up = set(self.in_nbrs)
        emit("resumed", id=self.id, step=self.resumed_from or 0)

    async def _watch(self) -> None:
        """Progress, recovery nudges and the stall watchdog, while the lockstep runs."""
        loop = asyncio.get_running_loop()
        node, opts = self.node, self.opts
        last_tag, since, nudged = -1, loop.time(), loop.time()
        delay = WATCH_TICK_S
        patience = Patience(RECOVERY_AFTER_S, RECOVERY_MAX_S, RECOVERY_HALF_LIFE_S)
        while True:
            await asyncio.sleep(delay)
            answered = self._serve()
            self.presence.poll()                 # a departed in-neighbour aborts the run
            now = loop.time()
            wait_s = patience.update(self.driver.recovered_needlessly, now)
            tag = node.progress if self.windowed else node.tag
            waiting = tag == last_tag
            if not waiting:
                last_tag, since, nudged = tag, now, now
            elif now - since > opts.stall_timeout:
                self._abort(NeighbourLost(self._stall_text()))
                return
            elif now - nudged > wait_s and (j := self._awaited()) is not None:
                nudged = now
                self.driver.recover_due = True
                self._wake(j)
            # The next tick: soon while queries come in; while the lockstep waits, when the
            # next nudge is due (not every 20 ms: 64 waiting agents on 2 CPUs spent a third
            # of a CPU ticking); else the slow tick.
            if answered:
                delay = WATCH_TICK_S
            elif waiting:
                delay = min(IDLE_TICK_S, max(WATCH_TICK_S, nudged + wait_s - now))
            else:
                delay = IDLE_TICK_S

    def _awaited(self) -> str | None:
        """The in-neighbour the driver waits for, if any."""
        want = self.node.missing()
        return want[0] if self.windowed and want is not None else want

    def _stall_text(self) -> str:
        node, within = self.node, f"within {self.opts.stall_timeout:g} s"
        if self.windowed:
            want = node.missing()
            if want is None:
                return f"no progress in window {node.window.index} {within}"
            return (f"no window message from {want[0]!r} for window {want[1]} iteration "
                    f"{want[2]} {within}")
        step, stage = divmod(node.tag, STAGES)
        return f"no stage value from {node.missing()!r} for step {step} stage {stage} {within}"

    async def _watch_realtime(self) -> None:
        """Progress, departures and missed deadlines, said on stderr while it runs."""
        said, skipped = 0.0, 0
        loop = asyncio.get_running_loop()
        while True:
            await asyncio.sleep(IDLE_TICK_S)
            self._serve()
            self.presence.poll()
            now = loop.time()
            missed = self.driver.deadlines.skipped - skipped
            if missed and now - said >= DEADLINE_WARN_S:
                said, skipped = now, self.driver.deadlines.skipped
                say(f"agent {self.id}: missed {missed} tick(s) of {self.topo.settings.period:g} "
                    f"s (held u instead); {skipped} in all")

    async def _await_start(self) -> None:
        """A realtime run: the launcher's start time (tick 0) on this host's clock."""
        deadline = time.monotonic() + self.opts.start_timeout
        while (sample := self.start_sub.try_recv()) is None:
            if time.monotonic() > deadline:
                raise StartTimeout(f"agent {self.id}: no start time from the launcher within "
                                   f"{self.opts.start_timeout:g} s (run {self.opts.run_id})")
            self._serve()
            await asyncio.sleep(0.005)
        try:
            t0 = float(json.loads(sample.payload.to_bytes())["t0"])
        except (ValueError, KeyError, TypeError):
            raise StartTimeout(f"agent {self.id}: a start message that is not one") from None
        self.driver.t0 = time.monotonic() + (t0 - time.time())

    async def _integrate(self) -> None:
        self._running = True
        try:
            async with asyncio.TaskGroup() as tg:
                watch = tg.create_task(self._watch_realtime() if self.realtime
                                       else self._watch())
                if self.opts.run_dir:
                    tg.create_task(run_thread(self._write_checkpoints, f"checkpoints-{self.id}",
                                              stop=lambda: self._checkpoints.put(None)))
                try:
                    await run_thread(self.driver.run, f"driver-{self.id}",
                                     stop=lambda: self._abort(NeighbourLost("stopped")))
                finally:
                    watch.cancel()
                    self._checkpoints.put(None)
        except BaseExceptionGroup as group:
            raise group.exceptions[0] from None
        finally:
            self._running = False

    async def _finish(self) -> bool:
        run = self.opts.run_id
        self._tokens.append(self.session.liveliness().declare_token(wire.done_key(run, self.id)))
        p = self.presence

        def released() -> bool:
            for j in self.out_nbrs:
                if wire.done_key(run, j) not in p.present and wire.alive_key(run, j) in p.present:
                    return False
            # A recorded run waits for the observer's confirmation even while the observer
            # is away (paused, reconnecting, restarting), up to end_timeout.
            return not self.opts.record or wire.recorded_key(run, self.id) in p.present

        return await p.wait_until(released, self.opts.end_timeout, poll=self._serve)

    async def run(self) -> int:
        t0, cpu0 = time.perf_counter(), time.process_time()
        with contextlib.ExitStack() as stack:
            stack.callback(self.history.close)
            if self.opts.resume:
                try:
                    self._resume()
                except DiskFailure:
                    return EXIT_DISK         # the launcher names it (the `disk` event)
            self._open(stack)
            try:
                await self._start_barrier()
                t_start, cpu_start = time.perf_counter(), time.process_time()
                # `at`: this host's monotonic clock, which the launcher shares; it may
                # read this line late (at N = 64, seconds late while still spawning).
                emit("started", id=self.id, barrier_s=t_start - t0, at=time.monotonic())
                if self.realtime:
                    await self._await_start()
                await self._integrate()
                t_run = time.perf_counter() - t_start
                run_cpu = time.process_time() - cpu_start
                released = await self._finish()
            except StartTimeout as exc:
                say(str(exc))
                return EXIT_START_TIMEOUT
            except NeighbourLost as exc:
                say(f"agent {self.id}: run failed: {exc}")
                self._publish_failure(f"run failed: {exc}")
                return EXIT_RUN_FAILED
            except DiskFailure as exc:
                self._publish_failure(f"run failed: {exc}")
                return EXIT_DISK             # the launcher names it (the `disk` event)
            except NonFiniteState as exc:
                say(f"agent {self.id}: {exc}")
                emit("non_finite", id=self.id, step=exc.step, t=exc.t, what=exc.what)
                self._publish_failure(str(exc))
                return EXIT_RUN_FAILED
        if not released:
            say(f"agent {self.id}: end not confirmed within {self.opts.end_timeout:g} s "
                "(out-neighbours not done or observer did not confirm)")
        elif self.opts.run_dir:              # finished and recorded: nothing to resume
            shutil.rmtree(checkpoint.agent_dir(self.opts.run_dir, self.id), ignore_errors=True)
        node, driver = self.node, self.driver
        if self.realtime:
            own = {"steps": node.steps, "recovered": 0, "discarded": 0,
                   "realtime": {**driver.deadlines.report(self.topo.settings.period),
                                "fifo_priority": driver.priority, "driver_cpu_s": driver.cpu,
                                "links": link_report({self.id: node.stats})}}
        elif self.windowed:
            iterations = node.iterations or [0]
            own = {"steps": node.integrator.step, "recovered": driver.recovered,
                   "discarded": driver.discarder.count, "caught_up_wall": None,
                   "lockstep_cpu_s": driver.cpu,
                   "window": {"size": node.size, "windows": len(node.iterations),
                              "iterations_mean": sum(iterations) / len(iterations),
                              "iterations_max": max(iterations), "messages": node.sent,
                              "computed_steps": node.computed_steps}}
        else:
            own = {"steps": node.integrator.step, "recovered": driver.recovery.recovered,
                   "recovered_by_nudge": driver.recovered_by_nudge,
                   "recovered_needlessly": driver.recovered_needlessly,
                   "discarded": driver.discarder.count, "caught_up_wall": driver.caught_up_wall,
                   "pace_reanchored": driver.pacer.reanchored if driver.pacer else None,
                   "lockstep_cpu_s": driver.lockstep_cpu}
        emit("result", id=self.id, state=node.state, **own,
             dropped=node.dropped, drop_reasons=node.drop_reasons,
             resumed_from=self.resumed_from,
             run_s=t_run, run_cpu_s=run_cpu, peers_at_start=self.peers_at_start,
             cpu_s=time.process_time() - cpu0,
             rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
        return EXIT_OK if released else EXIT_END_TIMEOUT


def main(topo: Topology, agent_id: str, opts: AgentOptions, net: NetworkOptions) -> int:
    return run_process(lambda: Agent(topo, agent_id, opts, net).run(),
                       f"agent {agent_id}: stopped by signal")
