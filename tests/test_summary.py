"""The run figures from arrays: pairing with the newest reference, convergence as the issue defines it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hil.messages import pose_stamped
from hil.recording import RecordedMessage
from hil.summary import convergence_time, stamped_positions, tracking_error


def test_each_sample_is_compared_with_the_newest_reference() -> None:
    t_ref = np.array([0.0, 1.0, 2.0])
    x_ref = np.array([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0]])
    t = np.array([-0.5, 0.0, 0.5, 1.0, 1.9, 2.5])
    x = np.array([[9.0, 0, 0], [0.0, 0, 0], [0.0, 0, 1], [1.0, 0, 0], [1.0, 0, 0], [9.0, 0, 0]])
    t_in, err = tracking_error(t_ref, x_ref, t, x)
    np.testing.assert_array_equal(t_in, [0.0, 0.5, 1.0, 1.9])  # outside the reference's span: dropped
    np.testing.assert_allclose(err, [0.0, 1.0, 0.0, 0.0])


@pytest.mark.parametrize(
    "err, expected",
    [
        ([0.5, 0.02, 0.005, 0.004, 0.003], 2.0),
        ([0.5, 0.005, 0.02, 0.004, 0.003], 3.0),  # a later excursion resets it
        ([0.5, 0.02, 0.005, 0.004, 0.011], None),  # over the threshold at the end: never
        ([0.001, 0.002, 0.003, 0.004, 0.005], 0.0),
    ],
)
def test_convergence_is_the_first_time_after_which_the_error_stays_under_10_mm(
    err: list[float], expected: float | None
) -> None:
    assert convergence_time(np.arange(5.0), np.array(err)) == expected


def test_pose_samples_are_put_in_stamp_order_and_non_finite_ones_dropped() -> None:
    def sample(t_ns: int, x: float) -> RecordedMessage:
        return RecordedMessage("k", t_ns, t_ns, pose_stamped(t_ns, np.array([x, 0.0, 0.0]), np.array([0, 0, 0, 1.0])))

    t, x = stamped_positions([sample(3, 3.0), sample(1, 1.0), sample(2, math.nan), sample(2, 2.0)])
    np.testing.assert_array_equal(t, [1, 2, 3])
    np.testing.assert_array_equal(x[:, 0], [1.0, 2.0, 3.0])
