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


def test_a_restart_whose_first_samples_were_missed_counts_them_as_lost() -> None:
    s = stats([7, 8, 9, 3, 4])  # the new life's 0, 1 and 2 never reached the recorder
    assert (s.count, s.published, s.gaps, s.restarts) == (5, 8, 3, 1)
    assert stats([7, 8, 8, 9]).restarts == 0  # a repeated number is not a restart
