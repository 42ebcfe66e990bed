"""N agent nodes exchanging stage values in memory: the centralised reference solver's
transport, and a test bed that can reorder, delay, duplicate and lose messages.

Lost messages are recovered the way the runtime recovers them (agentd.core.recovery, the
same policy): a gap behind a later value, or a node that cannot advance while nothing is in
flight, asks the sender's served window (`AgentNode.served`); here the answer is immediate.
All faults are drawn from a seeded random.Random, so a faulty run is reproducible.
"""

from __future__ import annotations

import random
from dataclasses import dataclass
from typing import Any

from agentd.core.node import AgentNode, StageValue
from agentd.core.recovery import Recovery, Request, answer
from agentd.core.schedule import tag_of


@dataclass(frozen=True)
class Faults:
    """Per message probabilities; `delay` holds a message back up to `max_delay` rounds."""

    reorder: bool = False
    delay: float = 0.0
    max_delay: int = 5
    duplicate: float = 0.0
    lose: float = 0.0        # dropped in transit, recovered from the sender's window
    seed: int = 0


class Deadlock(RuntimeError):
    pass


@dataclass
class Traffic:
    sent: int = 0
    delivered: int = 0
    lost: int = 0
    recovered: int = 0


class Links:
    """Who hears whom, and each message's faults: a message sent is delivered at once
    without faults, else lost, duplicated or held back for rounds. The nodes' networks
    (this one and agentd.core.window_network) say what delivering means."""

    def __init__(self, nodes: dict, faults: Faults | None) -> None:
        self.nodes = nodes
        self.faults = faults
        self.rng = random.Random(faults.seed if faults else 0)
        self.listeners: dict[str, list[str]] = {i: [] for i in nodes}
        for i, node in nodes.items():
            for j in node.neighbours:
                self.listeners[j].append(i)
        self.in_flight: list[tuple[int, str, str, Any]] = []   # (due round, from, to, msg)
        self.round = 0
        self.traffic = Traffic()

    def _send(self, sender: str, msg: Any) -> None:
        f = self.faults
        for receiver in self.listeners[sender]:
            self.traffic.sent += 1
            if f is None:
                self._deliver_at_once(sender, receiver, msg)
                continue
            if self.rng.random() < f.lose:
                self.traffic.lost += 1
                continue
            copies = 2 if self.rng.random() < f.duplicate else 1
            for _ in range(copies):
                due = self.round + (self.rng.randint(1, f.max_delay)
                                    if self.rng.random() < f.delay else 0)
                self.in_flight.append((due, sender, receiver, msg))

    def _deliver_due(self) -> bool:
        if not self.in_flight:
            return False
        if self.faults and self.faults.reorder:
            self.rng.shuffle(self.in_flight)
        due = [m for m in self.in_flight if m[0] <= self.round]
        self.in_flight = [m for m in self.in_flight if m[0] > self.round]
        for _, sender, receiver, msg in due:
            self._deliver(sender, receiver, msg)
        return bool(due)

    def _deliver_at_once(self, sender: str, receiver: str, msg: Any) -> None:
        self._deliver(sender, receiver, msg)

    def _deliver(self, sender: str, receiver: str, msg: Any) -> None:
        raise NotImplementedError


class MemoryNetwork(Links):
    def __init__(self, nodes: dict[str, AgentNode], faults: Faults | None = None) -> None:
        super().__init__(nodes, faults)
        self.recovery = {i: Recovery(node) for i, node in nodes.items()}

    def _deliver_at_once(self, sender: str, receiver: str, value: StageValue) -> None:
        # Nothing is lost without faults: no gap to look for (the reference solver's path).
        self.nodes[receiver].deliver(sender, value)
        self.traffic.delivered += 1

    def _deliver(self, sender: str, receiver: str, value: StageValue) -> None:
        self.nodes[receiver].deliver(sender, value)
        self.traffic.delivered += 1
        request = self.recovery[receiver].after(sender, tag_of(value.step, value.stage))
        if request is not None:
            self._ask(receiver, request)

    def _ask(self, receiver: str, request: Request) -> int:
        """A window query, answered at once; how many values were new to the receiver."""
        got = len(self.recovery[receiver].take(
            request.sender, answer(self.nodes[request.sender], request)))
        self.traffic.recovered += got
        return got

    def _recover(self) -> bool:
        """Nothing is in flight: every blocked node asks the neighbour it waits for."""
        got = 0
        for i, recovery in self.recovery.items():
            request = recovery.stalled()
            if request is not None:
                got += self._ask(i, request)
        return got > 0

    def run(self) -> None:
        """Drive every node to its end; Deadlock if no message or recovery can help."""
        nodes = list(self.nodes.items())
        while True:
            progressed = False
            for i, node in nodes:
                before = node.tag
                for value in node.poll():
                    self._send(i, value)
                progressed |= node.tag != before
            if all(node.finished for _, node in nodes):
                return
            self.round += 1
            if progressed or self._deliver_due():
                continue
            if self.in_flight:
                continue                       # delayed messages still to come
            if not self._recover():
                raise Deadlock(f"no node can advance at round {self.round}: "
                               + ", ".join(f"{i} at tag {n.tag} waits for {n.missing()}"
                                           for i, n in nodes if not n.finished))
