"""Per-actor fairness of the replay's intake, as a pure structure (no sockets).

The replay takes a trajectory only into a free slot of the RER, and ZeroMQ's PULL socket fair-queues
per *connection*: an actor with four connections, or one that sends faster than the others, would be
read four times as often and fill most of the slots. :class:`FairIntake` counts the actor ids of the
last ``window`` batches taken. An actor *over its share* (more than ``max_share`` times an equal share
of that window, among the actors seen in it) does not get a free slot while another actor's batch
waits: the replay sets its batch aside (at most one per actor, so memory stays bounded) and reads on,
and refuses what that actor sends while one is set aside. The slot goes to the set-aside batch only
when no other actor's batch is waiting, so the intake never idles because of fairness (a lone actor,
or one the others cannot keep up with, still fills every slot).
"""

from __future__ import annotations

from collections import Counter, OrderedDict, deque
from typing import Generic, TypeVar

T = TypeVar("T")


class FairIntake(Generic[T]):
    """``over_share(actor)`` before taking a batch; ``taken(actor)`` when one went into the RER;
    ``set_aside`` / ``next_set_aside`` for the batches of actors over their share."""

    def __init__(self, window: int, max_share: float = 1.25) -> None:
        if isinstance(window, bool) or not isinstance(window, int) or window < 0:
            raise ValueError(f"window must be an integer >= 0 (0: no fairness), got {window!r}")
        if isinstance(max_share, bool) or not isinstance(max_share, int | float) or not max_share >= 1.0:
            raise ValueError(f"max_share must be a number >= 1 (1: exactly an equal share), got {max_share!r}")
        self.window = window
        self.max_share = float(max_share)
        self._recent: deque[int] = deque()
        self._counts: Counter[int] = Counter()
        self._set_aside: OrderedDict[int, T] = OrderedDict()

    def over_share(self, actor_id: int) -> bool:
        """Whether ``actor_id`` took more than its share of the last ``window`` batches (never with
        window 0, nor for an actor alone in the window)."""
        if self.window == 0:
            return False
        actors = len(self._counts.keys() | self._set_aside.keys() | {actor_id})
        return self._counts[actor_id] > self.max_share * self.window / actors

    def taken(self, actor_id: int) -> None:
        """A batch of ``actor_id`` went into the RER."""
        if self.window == 0:
            return
        self._recent.append(actor_id)
        self._counts[actor_id] += 1
        while len(self._recent) > self.window:
            oldest = self._recent.popleft()
            self._counts[oldest] -= 1
            if self._counts[oldest] <= 0:
                del self._counts[oldest]

    def set_aside(self, actor_id: int, item: T) -> bool:
        """Keep ``item`` of an actor over its share; False (refuse it) if that actor has one set aside."""
        if actor_id in self._set_aside:
            return False
        self._set_aside[actor_id] = item
        return True

    def has_set_aside(self, actor_id: int) -> bool:
        return actor_id in self._set_aside

    def next_set_aside(self, only_within_share: bool) -> tuple[int, T] | None:
        """The oldest set-aside batch whose actor is now within its share, or with ``only_within_share``
        False the oldest of all (no other actor's batch waits); removed. None if there is none."""
        for actor_id in self._set_aside:
            if not only_within_share or not self.over_share(actor_id):
                return actor_id, self._set_aside.pop(actor_id)
        return None

    def drain(self) -> list[T]:
        """Every set-aside batch, removed (at a stop)."""
        items = list(self._set_aside.values())
        self._set_aside.clear()
        return items

    def __len__(self) -> int:
        return len(self._set_aside)
