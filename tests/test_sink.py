"""The recorder's per-key counts: gaps from sequence numbers, links that reorder or duplicate, publishers
that restart, and segments joined after a standby took over."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hil.keys import Keys
from hil.messages import joint_state_layout
from hil.recording import metadata
from services.recorder.segments import join
from services.recorder.sink import RECORDED_METADATA, KeyStats, McapSink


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


def test_a_sample_a_standby_kept_fills_its_gap_or_moves_the_first_number_back() -> None:
    s = stats([1, 2, 3, 5, *range(6, 3048)])  # the recorder missed 0 and 4
    for seq in (0, 4, 2):  # joined from the standby's window: missed, missed, and one seen already
        s.add_missed(seq)
    assert (s.published, s.gaps, s.restarts) == (3048, 0, 0)
    assert s.count == 3046 + 3
    s = stats([300, 301])
    s.add_missed(150)  # far before the first one seen, but the same life: 151 to 299 are lost
    s.add_missed(302)  # after the last: counted as any sample
    assert (s.first_seq, s.last_seq, s.gaps, s.published, s.restarts) == (150, 302, 149, 153, 0)
    s.add(0)  # the same number from the live bus: a new life, as before
    assert s.restarts == 1


def test_joining_a_standby_segment_counts_what_the_recorder_missed_as_recorded_not_as_a_restart(
    tmp_path: Path,
) -> None:
    key = Keys().joints
    payload = joint_state_layout([f"iiwa_joint_{i}" for i in range(1, 8)], with_velocity=True)

    def segment(name: str, seqs: range) -> Path:
        path = tmp_path / name
        with open(path, "wb") as f:
            sink = McapSink(f, Keys())
            for seq in seqs:  # a sample a millisecond
                sink.write(key, 1_000_000 * (seq + 1), payload.encode(seq, np.zeros(14)), seq)
            sink.close()
        return path

    # the recorder missed its publisher's first sample and died after 3,047; the standby held from the start
    joined = join([segment("run.0.mcap", range(1, 3048)), segment("run.1.mcap", range(0, 5000))], tmp_path / "j.mcap")
    assert joined.duplicates == 3047
    assert metadata(tmp_path / "j.mcap")[RECORDED_METADATA][key] == "recorded=5000 published=5000"
