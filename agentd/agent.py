"""One agent as its own asyncio process with its own Zenoh session.

Protocol (README "Distributed execution"): declare subscriptions to the in-neighbours' stage
keys, then the `alive` token; wait until in- and out-neighbours (and the observer, when
recording) are alive; then, per RK4 stage, publish the own stage value tagged (step, stage)
and wait for the same tag from every in-neighbour. After the last sample, declare `done` and
stay until every out-neighbour is done and the observer has recorded this agent, serving
history queries for telemetry the observer missed. Events go to stdout as JSON lines.

The asyncio loop is the control plane (liveliness, signals, queries, progress, watchdog).
The lockstep itself runs in one worker thread that blocks on Zenoh FIFO channels, so no
Python code runs on Zenoh's threads in the hot path (see tools/floor.py for the cost of the
alternatives). The control plane stops a blocked worker with a session-local wake-up put.
"""

from __future__ import annotations

import asyncio
import json
import resource
import sys
import threading
import time
from dataclasses import dataclass

import zenoh

from agentd import wire
from agentd.closed_loop import EXCHANGES, NonFiniteState, build_integrator
from agentd.mailbox import Mailbox, NeighbourLost
from agentd.presence import Presence
from agentd.process import run_until_signal
from agentd.samples import SampleLog
from agentd.topology import Topology
from agentd.zconfig import NetworkOptions, open_session

EXIT_OK, EXIT_START_TIMEOUT, EXIT_RUN_FAILED, EXIT_END_TIMEOUT = 0, 3, 4, 5
FIFO_CAPACITY = 1 << 14       # stage messages buffered per neighbour before Zenoh waits
WAKE = b"agentd-wake"         # session-local payload that unblocks the lockstep thread


@dataclass(frozen=True)
class AgentOptions:
    run_id: str
    record: bool                 # an observer takes part: wait for it at start and end
    start_timeout: float = 30.0
    stall_timeout: float = 30.0  # longest wait for one stage value once running
    end_timeout: float = 30.0
    progress_interval: float = 0.5


def emit(event: str, **fields: object) -> None:
    print(json.dumps({"event": event, **fields}), flush=True)


class Agent:
    def __init__(self, topo: Topology, agent_id: str, opts: AgentOptions,
                 net: NetworkOptions) -> None:
        self.topo, self.id, self.opts, self.net = topo, agent_id, opts, net
        spec = topo.agent(agent_id)
        self.in_nbrs = topo.graph.in_neighbours(agent_id)
        self.out_nbrs = topo.graph.out_neighbours(agent_id)
        self.integrator = build_integrator(spec, [w for _, w in self.in_nbrs], topo.settings.dt)
        self.log = SampleLog(topo.settings.order, spec.controller.n_params)
        self.mailbox = Mailbox([j for j, _ in self.in_nbrs],
                               max_lead_steps=len(topo.agents) + 1, receive=self._receive)
        self.history: list[bytes] = []   # every telemetry batch sent, for replay
        self._declared: list = []
        self._stage_subs: dict = {}
        self._thread: threading.Thread | None = None
        self.step = 0                    # last step started by the lockstep thread

    def _receive(self, j: str) -> bytes:
        return self._stage_subs[j].recv().payload.to_bytes()

    def _abort(self, error: Exception) -> None:
        """Stop the lockstep thread (from the control plane)."""
        self.mailbox.abort(error)
        for j, _ in self.in_nbrs:
            self.session.put(wire.stage_key(self.opts.run_id, j), WAKE,
                             allowed_destination=zenoh.Locality.SESSION_LOCAL)

    # -- Zenoh plumbing ------------------------------------------------------------------
    def _open(self, loop: asyncio.AbstractEventLoop) -> None:
        run, me = self.opts.run_id, self.id
        self.session = open_session(self.net)
        for j, _ in self.in_nbrs:
            self._stage_subs[j] = self.session.declare_subscriber(
                wire.stage_key(run, j), zenoh.handlers.FifoChannel(FIFO_CAPACITY))
            self._declared.append(self._stage_subs[j])
        self.stage_pub = self.session.declare_publisher(
            wire.stage_key(run, me), express=False,
            congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE)
        # Telemetry never blocks the agent: a full queue drops, the observer asks again.
        self.telemetry_pub = self.session.declare_publisher(
            wire.telemetry_key(run, me), congestion_control=zenoh.CongestionControl.DROP,
            reliability=zenoh.Reliability.RELIABLE)
        self.history_q = self.session.declare_queryable(wire.history_key(run, me))
        self._declared += [self.stage_pub, self.telemetry_pub, self.history_q]
        keys = [wire.alive_key(run, j) for j, _ in self.in_nbrs]
        keys += [wire.alive_key(run, j) for j in self.out_nbrs]
        keys += [wire.done_key(run, j) for j in self.out_nbrs]
        if self.opts.record:
            keys += [wire.observer_alive_key(run), wire.recorded_key(run, me)]
        in_alive = {wire.alive_key(run, j): j for j, _ in self.in_nbrs}

        def on_change(key: str, alive: bool) -> None:
            if not alive and key in in_alive and self.running:
                self._abort(NeighbourLost(f"in-neighbour {in_alive[key]!r} left the run"))

        self.running = False
        self.presence = Presence(self.session, loop, keys, on_change)
        self._tokens = [self.session.liveliness().declare_token(wire.alive_key(run, me))]

    def _close(self) -> None:
        self.presence.close()
        for entity in reversed(self._declared):
            entity.undeclare()
        for token in self._tokens:
            token.undeclare()
        self.session.close()

    def _serve_history(self) -> None:
        while (query := self.history_q.try_recv()) is not None:
            wanted = query.parameters.get("batch") or ""
            for part in wanted.split(","):
                if part.isdigit() and int(part) < len(self.history):
                    query.reply(query.key_expr, self.history[int(part)])
            query.drop()

    # -- phases --------------------------------------------------------------------------
    def _required_at_start(self) -> dict[str, str]:
        run = self.opts.run_id
        need = {wire.alive_key(run, j): f"agent {j}" for j, _ in self.in_nbrs}
        need.update({wire.alive_key(run, j): f"agent {j}" for j in self.out_nbrs})
        if self.opts.record:
            need[wire.observer_alive_key(run)] = "observer"
        return need

    async def _start_barrier(self) -> None:
        need = self._required_at_start()
        ok = await self.presence.wait_until(lambda: need.keys() <= self.presence.present,
                                            self.opts.start_timeout)
        if not ok:
            missing = sorted(v for k, v in need.items() if k not in self.presence.present)
            raise StartTimeout(f"agent {self.id}: after {self.opts.start_timeout:g} s still "
                               f"missing: {', '.join(missing)} (run {self.opts.run_id}, "
                               f"connect {list(self.net.connect) or 'from config'})")

    def _flush_telemetry(self, final: bool) -> None:
        if not len(self.log):
            return
        n = len(self.history) * self.topo.settings.telemetry_batch
        batch = wire.TelemetryBatch(self.id, n, len(self.log), self.log.n_params, final,
                                    self.mailbox.dropped, self.log.columns, self.log.theta_hat)
        payload = wire.encode_telemetry(batch)
        self.history.append(payload)
        self.telemetry_pub.put(payload)
        self.log.clear()

    def _lockstep(self) -> None:
        """The lockstep loop (lockstep thread): 4 exchanges per RK4 step ("exact") or 1
        ("hold"), plus one stage-0 exchange at t_end for the last sample's signals."""
        s = self.topo.settings
        integ, collect, me = self.integrator, self.mailbox.collect, self.id
        put, encode, log = self.stage_pub.put, wire.encode_stage, self.log
        exchange = EXCHANGES[s.coupling]
        for n in range(s.n_steps + 1):
            self.step = n
            last = n == s.n_steps
            for stage in range(1 if last else 4):
                if exchange[stage]:
                    x, v = integ.stage_output()
                    put(encode(me, n, stage, x, v))
                    nx, nv = collect(n, stage)
                y_n = integ.y
                signals = integ.advance(nx, nv, integrate=not last)
                if stage == 0:
                    log.append(n * s.dt, y_n, signals)
            if len(log) == s.telemetry_batch or last:
                self._flush_telemetry(final=last)

    async def _integrate(self) -> None:
        """Run the lockstep thread; meanwhile report progress and watch for stalls."""
        loop = asyncio.get_running_loop()
        done = loop.create_future()
        failure: list[BaseException] = []

        def body() -> None:
            try:
                self._lockstep()
            except BaseException as exc:  # handed to the control plane
                failure.append(exc)
            finally:
                loop.call_soon_threadsafe(lambda: done.done() or done.set_result(None))

        self.running = True
        self._thread = threading.Thread(target=body, name=f"lockstep-{self.id}", daemon=True)
        self._thread.start()
        last_tag, since = -1, loop.time()
        while not done.done():
            await asyncio.wait([done], timeout=self.opts.progress_interval)
            emit("progress", id=self.id, step=self.step, steps=self.topo.settings.n_steps)
            tag = self.mailbox.current
            if tag != last_tag:
                last_tag, since = tag, loop.time()
            elif loop.time() - since > self.opts.stall_timeout:
                step, stage = divmod(tag, 4)
                self._abort(NeighbourLost(
                    f"no stage value from {self.mailbox.waiting_on!r} for step {step} stage "
                    f"{stage} within {self.opts.stall_timeout:g} s"))
                since = float("inf")
        self.running = False
        if failure:
            raise failure[0]

    def _stop_lockstep(self) -> None:
        if self._thread is not None and self._thread.is_alive():
            self._abort(NeighbourLost("stopped"))
            self._thread.join(timeout=5.0)

    async def _finish(self) -> bool:
        run = self.opts.run_id
        self._tokens.append(self.session.liveliness().declare_token(wire.done_key(run, self.id)))
        p = self.presence

        def released() -> bool:
            for j in self.out_nbrs:
                if wire.done_key(run, j) not in p.present and wire.alive_key(run, j) in p.present:
                    return False
            if self.opts.record:
                obs = wire.observer_alive_key(run) in p.present
                if obs and wire.recorded_key(run, self.id) not in p.present:
                    return False
            return True

        return await p.wait_until(released, self.opts.end_timeout, poll=self._serve_history)

    async def run(self) -> int:
        loop = asyncio.get_running_loop()
        t0, cpu0 = time.perf_counter(), time.process_time()
        self._open(loop)
        try:
            await self._start_barrier()
            t_start, cpu_start = time.perf_counter(), time.process_time()
            emit("started", id=self.id, barrier_s=t_start - t0)
            await self._integrate()
            t_run = time.perf_counter() - t_start
            run_cpu = time.process_time() - cpu_start
            released = await self._finish()
            if not released:
                print(f"agent {self.id}: end not confirmed within {self.opts.end_timeout:g} s "
                      "(out-neighbours not done or observer did not confirm)", file=sys.stderr)
            emit("result", id=self.id, state=self.integrator.y, steps=self.integrator.step,
                 dropped=self.mailbox.dropped, drop_reasons=self.mailbox.drop_reasons,
                 run_s=t_run, run_cpu_s=run_cpu, cpu_s=time.process_time() - cpu0,
                 rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
            return EXIT_OK if released else EXIT_END_TIMEOUT
        except StartTimeout as exc:
            print(str(exc), file=sys.stderr)
            return EXIT_START_TIMEOUT
        except (NeighbourLost, NonFiniteState) as exc:
            print(f"agent {self.id}: run failed: {exc}", file=sys.stderr)
            return EXIT_RUN_FAILED
        finally:
            self._stop_lockstep()
            self._close()


class StartTimeout(RuntimeError):
    pass


def main(topo: Topology, agent_id: str, opts: AgentOptions, net: NetworkOptions) -> int:
    return run_until_signal(lambda: Agent(topo, agent_id, opts, net).run(),
                            f"agent {agent_id}: stopped by signal")
