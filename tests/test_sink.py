"""The recorder's per-key counts: gaps from sequence numbers, links that reorder or duplicate, and publishers
that restart."""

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
    s = stats([500, 501, 502, 0, 1, 3])
    assert (s.count, s.published, s.gaps, s.restarts) == (6, 7, 1, 1)
    assert s.encode() == "recorded=6 published=7 restarts=1"
    assert KeyStats.published_of(s.encode()) == 7


def test_a_restart_whose_first_samples_were_missed_counts_them_as_lost() -> None:
    s = stats([700, 701, 702, 3, 4])  # the new life's 0, 1 and 2 never reached the recorder
    assert (s.count, s.published, s.gaps, s.restarts) == (5, 8, 3, 1)


def test_a_late_sample_fills_its_gap_and_a_repeated_one_is_not_published_twice() -> None:
    s = stats([0, 1, 3, 4, 2, 5, 5, 6, 6])
    assert (s.count, s.published, s.gaps, s.restarts) == (9, 7, 0, 0)
    s = stats([*range(300), 250, 299, *range(301, 400), 300])  # repeats and a sample late by 99 samples
    assert (s.published, s.gaps, s.restarts) == (400, 0, 0)
