"""N window nodes (agentd.core.window) exchanging their window messages in memory: the test
bed of the windowed exchange, with the lockstep's faults (agentd.core.memory_network.Faults:
reordered, delayed, duplicated and lost messages, all drawn from a seeded random.Random)
and crashes (a node replaced by one restored from its newest checkpoint).

A lost message is recovered the way the agent process recovers it: a node that waits for a
sender although a later message of it is in, or that cannot go on while nothing is in
flight, asks the sender's served messages (`WindowNode.served`); here the answer is
immediate.
"""

from __future__ import annotations

from collections.abc import Callable

from agentd.core.memory_network import Deadlock, Faults, Links
from agentd.core.window import WindowMessage, WindowNode


class WindowNetwork(Links):
    def __init__(self, nodes: dict[str, WindowNode], faults: Faults | None = None, *,
                 crash: Callable[[str, WindowNode], bool] | None = None,
                 rebuild: Callable[[str], WindowNode] | None = None) -> None:
        """`crash(i, node)`: True to crash node i now (after a poll); it is rebuilt by
        `rebuild(i)` and restored from the newest snapshot it handed out."""
        super().__init__(nodes, faults)
        self.crash, self.rebuild = crash, rebuild
        self.checkpoints: dict[str, dict] = {}
        self.crashes = 0

    def _deliver(self, sender: str, receiver: str, msg: WindowMessage) -> None:
        node = self.nodes[receiver]
        node.deliver(sender, msg)
        self.traffic.delivered += 1
        if node.conflict is not None:
            raise RuntimeError(f"conflicting values at {receiver}: {node.conflict}")
        if node.waits_after_gap(sender):
            self._ask(receiver)

    def _ask(self, receiver: str) -> bool:
        """The node asks the sender it waits for; True if the answer was new to it."""
        node = self.nodes[receiver]
        want = node.missing()
        if want is None:
            return False
        sender, window, iteration = want
        answer = self.nodes[sender].served(window, iteration)
        if answer is None:
            return False
        new = node.deliver(sender, answer) is None
        self.traffic.recovered += new
        return new

    def _crash(self, i: str) -> None:
        node = self.rebuild(i)
        if i in self.checkpoints:
            node.restore(self.checkpoints[i])
        self.nodes[i] = node
        self.crashes += 1
        # What was in flight to it is lost with the process.
        self.in_flight = [m for m in self.in_flight if m[2] != i]

    def run(self) -> None:
        """Drive every node to its end; Deadlock if no message or recovery can help."""
        while True:
            progressed = False
            for i in list(self.nodes):
                node = self.nodes[i]
                before = (node.window.index, node.n)
                for msg in node.poll():
                    self._send(i, msg)
                for _, snap in node.take_snapshots():
                    self.checkpoints[i] = snap
                progressed |= (node.window.index, node.n) != before
                if self.crash is not None and self.crash(i, node):
                    self._crash(i)
                    progressed = True
            if all(node.finished for node in self.nodes.values()):
                return
            self.round += 1
            if progressed or self._deliver_due():
                continue
            if self.in_flight:
                continue
            if not any([self._ask(i) for i in self.nodes]):
                raise Deadlock(f"no node can go on at round {self.round}: " + ", ".join(
                    f"{i} in window {n.window.index} iteration {n.n} waits for "
                    f"{n.missing()}" for i, n in self.nodes.items() if not n.finished))
