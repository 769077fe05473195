"""The recorder's per-key counts: gaps from sequence numbers, and publishers that restart."""

from __future__ import annotations

from services.recorder.sink import KeyStats


def stats(seqs: list[int]) -> KeyStats:
    s = KeyStats()
    for seq in seqs:
        s.add(seq)
    return s


def test_gaps_are_the_sequence_numbers_never_seen() -> None:
    s = stats([5, 6, 9, 10])
    assert (s.count, s.published, s.gaps) == (4, 6, 2)
    assert KeyStats.published_of(s.encode()) == 6


def test_a_restarted_publisher_adds_its_new_numbers_to_the_old_ones() -> None:
    s = stats([3, 4, 5, 0, 1, 3])
    assert (s.count, s.published, s.gaps, s.restarts) == (6, 7, 1, 1)
    assert s.encode() == "recorded=6 published=7 restarts=1"
    assert KeyStats.published_of(s.encode()) == 7
