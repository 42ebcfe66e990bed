"""How a node gets back a stage value that did not come: one policy, used by the in-memory
network (agentd.core.memory_network) and by the agent process over Zenoh.

Every node keeps its own recent stage values in a served window (`AgentNode.served`); a
receiver that misses one asks the sender's window for it. It asks on two occasions:

- a gap: a later value of the sender is in while the current point still waits for an
  earlier one. An honest sender publishes in tag order, so the awaited one was lost: ask
  for a chunk of tags from the awaited one (once per awaited tag, however many later values
  come: a flood of future tags costs one request);
- a stall: nothing has come for a while (the runner decides how long: in memory, when no
  message is in flight; over a network, after the agent's patience, agentd.runtime.patience):
  ask for the awaited value and a few of its successors (a late value's successors are
  usually late too).

The answer is delivered like any message: a value the node already has is dropped as a
duplicate or stale, so recovery can never change what the node computes.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

from agentd.core.node import AgentNode, StageValue

GAP_CHUNK = 64       # tags a gap asks for (one window query's most: wire.MAX_PER_QUERY)
STALL_CHUNK = 8      # tags a stall asks for


@dataclass(frozen=True)
class Request:
    """Ask `sender`'s served window for the values of tags first .. first + count - 1."""

    sender: str
    first: int
    count: int


class Recovery:
    def __init__(self, node: AgentNode, gap_chunk: int = GAP_CHUNK,
                 stall_chunk: int = STALL_CHUNK) -> None:
        self.node, self.gap_chunk, self.stall_chunk = node, gap_chunk, stall_chunk
        self.recovered = 0                    # values that came by a request and were new
        self._gap_asked = -1                  # the awaited tag a gap request was made for

    def after(self, sender: str, tag: int) -> Request | None:
        """After a value of `sender` for `tag` reached the node: a request if it revealed a
        gap before it."""
        node = self.node
        if tag > node.tag and self._gap_asked != node.tag and node.waits_after_gap(sender):
            self._gap_asked = node.tag
            return Request(sender, node.tag, self.gap_chunk)
        return None

    def stalled(self) -> Request | None:
        """The node has waited too long: a request to the sender it waits for, if any."""
        sender = self.node.missing()
        if sender is None:
            return None
        return Request(sender, self.node.tag, self.stall_chunk)

    def take(self, sender: str, values: Iterable[StageValue]) -> list[StageValue]:
        """Deliver the answer to a request; the values that were new to the node."""
        deliver, new = self.node.deliver, []
        for value in values:
            if deliver(sender, value) is None:
                new.append(value)
        self.recovered += len(new)
        return new


def answer(node: AgentNode, request: Request) -> list[StageValue]:
    """What the sender's served window holds of the request's tags."""
    values = (node.served(tag) for tag in range(request.first, request.first + request.count))
    return [v for v in values if v is not None]
