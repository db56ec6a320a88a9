"""RepetitiveReplay (section 4.1.1, Algorithm 2): serving order, counting and eviction."""

import pytest

from disastervc.common.algos.rer import RepetitiveReplay


def drain(replay: RepetitiveReplay, count: int) -> list:
    return [replay.sample() for _ in range(count)]


def test_each_batch_is_served_b_k_times_in_scrolling_order_then_discarded():
    replay = RepetitiveReplay(capacity=3, max_uses=2)
    for name in "abc":
        replay.add(name, n_transitions=10)
    assert replay.occupancy == 3 and replay.uses_histogram() == (3, 0)
    assert drain(replay, 3) == ["a", "b", "c"]
    assert replay.per_item_uses == [1, 1, 1]
    assert drain(replay, 3) == ["a", "b", "c"]  # second use retires each
    assert replay.occupancy == 0 and replay.sample() is None
    stats = replay.stats()
    assert (stats.added_total, stats.served_total, stats.served_transitions, stats.retired_total) == (3, 6, 60, 3)
    assert (stats.dropped_batches, stats.dropped_transitions) == (0, 0)


def test_peek_shows_the_next_sample_without_using_it():
    replay = RepetitiveReplay(capacity=2, max_uses=1)
    assert replay.peek() is None
    replay.add("a", n_transitions=5)
    replay.add("b", n_transitions=5)
    assert [replay.peek(), replay.peek()] == ["a", "a"]
    assert replay.per_item_uses == [0, 0] and replay.stats().served_total == 0
    assert replay.sample() == "a" and replay.peek() == "b"  # a's one use retired it
    assert replay.sample() == "b" and replay.peek() is None


def test_peek_uses_counts_the_uses_of_the_batch_peek_shows():
    replay = RepetitiveReplay(capacity=2, max_uses=3)
    assert replay.peek_uses() is None
    replay.add("a", n_transitions=5)
    replay.add("b", n_transitions=5)
    seen = []
    for _ in range(6):
        seen.append((replay.peek(), replay.peek_uses()))
        replay.sample()
    assert seen == [("a", 0), ("b", 0), ("a", 1), ("b", 1), ("a", 2), ("b", 2)]
    assert replay.peek_uses() is None  # both retired at their third use


def test_a_retired_slot_is_refilled_by_the_latest_batch_and_the_indicator_moves_on():
    replay = RepetitiveReplay(capacity=3, max_uses=2)
    for name in "abc":
        replay.add(name, 5)
    assert drain(replay, 4) == ["a", "b", "c", "a"]  # a retires, slot 0 is free
    assert replay.per_item_uses == [None, 1, 1]
    replay.add("d", 5)
    assert replay.per_item_uses == [0, 1, 1]  # d took slot 0
    assert replay.indicator == 1
    assert drain(replay, 3) == ["b", "c", "d"]  # b and c retire
    assert replay.per_item_uses == [1, None, None]
    assert drain(replay, 2) == ["d", None]


def test_when_full_the_most_used_then_oldest_batch_is_evicted_and_counted():
    replay = RepetitiveReplay(capacity=3, max_uses=3)
    for name in "abc":
        replay.add(name, 7)
    assert drain(replay, 2) == ["a", "b"]  # a and b used once, c never
    replay.add("d", 7)  # a and b tie on uses: the older, a, goes
    assert replay.per_item_uses == [0, 1, 0]
    assert replay.stats().dropped_transitions == 7
    replay.add("e", 9)  # now b has the most uses
    assert replay.per_item_uses == [0, 0, 0]
    replay.add("f", 11)  # all unused: the oldest, c (added third), goes
    assert replay.indicator == 2
    assert drain(replay, 3) == ["f", "d", "e"]
    stats = replay.stats()
    assert (stats.dropped_batches, stats.dropped_transitions, stats.added_total) == (3, 7 + 7 + 7, 6)


def test_eviction_order_among_fresh_batches_is_oldest_first():
    replay = RepetitiveReplay(capacity=2, max_uses=3)
    replay.add("a", 1)
    replay.add("b", 1)
    replay.add("c", 1)  # a (oldest, unused) goes, c takes its slot
    replay.add("d", 1)  # b goes
    assert drain(replay, 2) == ["c", "d"]
    assert replay.stats().dropped_batches == 2


def test_capacity_one_max_uses_one_is_a_use_once_queue():
    replay = RepetitiveReplay(capacity=1, max_uses=1)
    replay.add("a", 15)
    assert replay.sample() == "a"
    assert replay.sample() is None
    replay.add("b", 15)
    replay.add("c", 15)  # b had not been served: dropped
    assert replay.sample() == "c"
    stats = replay.stats()
    assert (stats.served_total, stats.retired_total, stats.dropped_batches, stats.dropped_transitions) == (2, 2, 1, 15)


def test_uses_histogram_counts_held_batches_by_uses():
    replay = RepetitiveReplay(capacity=4, max_uses=3)
    for name in "abcd":
        replay.add(name, 1)
    drain(replay, 6)  # a, b, c, d, a, b
    assert replay.uses_histogram() == (0, 2, 2)
    drain(replay, 2)  # c, d reach 2
    drain(replay, 1)  # a reaches 3: retired
    assert replay.uses_histogram() == (0, 0, 3)
    assert replay.occupancy == 3


def test_bad_arguments_are_rejected():
    with pytest.raises(ValueError, match="capacity"):
        RepetitiveReplay(capacity=0, max_uses=1)
    with pytest.raises(ValueError, match="n_transitions"):
        RepetitiveReplay(1, 1).add("x", -1)
