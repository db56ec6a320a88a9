"""Repetitive experience replay (RER) of section 4.1.1 and Algorithm 2, as a plain data structure.

Holds up to b_M batches, each with a visit counter b_{m,k}. ``sample`` serves the batch at the
indicator m, adds one to its counter and moves the indicator on to the next held batch ((m + 1) mod
b_M, skipping empty slots); a batch whose counter reaches b_K is discarded at once and its slot goes
to the next batch added.

When a batch arrives and every slot is taken (actors outpace the learner), it replaces the held
batch with the most uses, the oldest of those on a tie: that batch has the fewest replays left,
and among fresh batches the oldest is the most off-policy. Its unserved replays are counted in
``dropped_transitions``. With ``capacity=1, max_uses=1`` every batch is served once and a newer one
replaces an unserved older one: IMPALA's use-once queue, except that it drops instead of blocking.

Generic over the item, not thread-safe: a service wraps it in its own lock.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Generic, TypeVar, cast

Item = TypeVar("Item")


@dataclass
class _Slot(Generic[Item]):
    item: Item
    n_transitions: int
    uses: int
    added_index: int


@dataclass(frozen=True)
class ReplayStats:
    occupancy: int
    """Batches held now."""
    added_total: int
    """Batches ever added."""
    served_total: int
    """Batches ever served by ``sample`` (a batch served k times counts k)."""
    served_transitions: int
    """Transitions ever served (with repeats)."""
    retired_total: int
    """Batches discarded after their b_K-th use."""
    dropped_batches: int
    """Batches evicted before their b_K-th use."""
    dropped_transitions: int
    """Transitions of the batches evicted before their b_K-th use."""
    uses_histogram: tuple[int, ...]
    """Held batches by uses so far: entry k counts those used k times (k = 0 .. b_K - 1)."""


class RepetitiveReplay(Generic[Item]):
    """RER B(b_K, b_M): ``capacity`` = b_M slots, each batch served ``max_uses`` = b_K times.

    Slots are fixed: a new batch goes into the lowest empty slot (so a slot freed by a retired batch
    is refilled by the next batch added) and the indicator walks the slots in order, skipping
    empty ones.
    """

    def __init__(self, capacity: int, max_uses: int) -> None:
        if capacity < 1 or max_uses < 1:
            raise ValueError(f"capacity (b_M) and max_uses (b_K) must be >= 1, got {capacity}, {max_uses}")
        self.capacity = capacity
        self.max_uses = max_uses
        self._slots: list[_Slot[Item] | None] = [None] * capacity
        self._indicator = 0
        self.added_total = 0
        self.served_total = 0
        self.served_transitions = 0
        self.retired_total = 0
        self.dropped_batches = 0
        self.dropped_transitions = 0

    @property
    def occupancy(self) -> int:
        return sum(slot is not None for slot in self._slots)

    def __len__(self) -> int:
        return self.occupancy

    @property
    def indicator(self) -> int:
        """Slot index m the next ``sample`` starts looking from."""
        return self._indicator

    @property
    def per_item_uses(self) -> list[int | None]:
        """Visit counter b_{m,k} of each slot (None where empty)."""
        return [None if slot is None else slot.uses for slot in self._slots]

    def uses_histogram(self) -> tuple[int, ...]:
        counts = [0] * self.max_uses
        for slot in self._slots:
            if slot is not None:
                counts[slot.uses] += 1
        return tuple(counts)

    def add(self, item: Item, n_transitions: int) -> None:
        """Store a batch of ``n_transitions`` transitions; when full, evict as the module says."""
        if n_transitions < 0:
            raise ValueError(f"n_transitions must be >= 0, got {n_transitions}")
        new = _Slot(item=item, n_transitions=n_transitions, uses=0, added_index=self.added_total)
        self.added_total += 1
        empty = [m for m, slot in enumerate(self._slots) if slot is None]
        if empty:
            self._slots[empty[0]] = new
            return
        held = cast(list[_Slot[Item]], self._slots)  # no empty slot: every one holds a batch
        victim = max(range(self.capacity), key=lambda m: (held[m].uses, -held[m].added_index))
        self.dropped_batches += 1
        self.dropped_transitions += held[victim].n_transitions
        self._slots[victim] = new

    def _next_slot(self) -> int | None:
        """Index of the first held slot from the indicator on (None when empty)."""
        for step in range(self.capacity):
            m = (self._indicator + step) % self.capacity
            if self._slots[m] is not None:
                return m
        return None

    def peek(self) -> Item | None:
        """The batch the next ``sample`` returns, without using it (None when empty)."""
        m = self._next_slot()
        return None if m is None else self._slots[m].item  # type: ignore[union-attr]

    def peek_uses(self) -> int | None:
        """Uses so far of the batch ``peek`` returns (None when empty)."""
        m = self._next_slot()
        return None if m is None else self._slots[m].uses  # type: ignore[union-attr]

    def sample(self) -> Item | None:
        """The batch at the indicator (None when empty); counts the use, retires the batch at its b_K-th
        use and scrolls the indicator to the next slot."""
        m = self._next_slot()
        if m is None:
            return None
        slot = self._slots[m]
        assert slot is not None
        slot.uses += 1
        self.served_total += 1
        self.served_transitions += slot.n_transitions
        if slot.uses >= self.max_uses:
            self._slots[m] = None
            self.retired_total += 1
        self._indicator = (m + 1) % self.capacity
        return slot.item

    def stats(self) -> ReplayStats:
        return ReplayStats(
            occupancy=self.occupancy, added_total=self.added_total, served_total=self.served_total,
            served_transitions=self.served_transitions, retired_total=self.retired_total,
            dropped_batches=self.dropped_batches, dropped_transitions=self.dropped_transitions,
            uses_histogram=self.uses_histogram())
