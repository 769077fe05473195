"""The replay's selection and schedule, without Zenoh."""

from __future__ import annotations

import numpy as np
import pytest

from hil.errors import ConfigError
from hil.keys import Keys
from services.replay.plan import RawMessage, ReplayPlan
from services.replay.service import recorded_namespace

NS = "hil/iiwa14"
MESSAGES = [
    RawMessage(f"{NS}/{suffix}", 1_000_000_000 + i * 10_000_000, i, bytes([i]))
    for i, suffix in enumerate(["reference/pose", "state/joints", "command/joint_position", "reference/pose", "tf"])
]


def test_the_schedule_keeps_the_recorded_timing_scaled_by_the_rate() -> None:
    assert [m.due_s for m in ReplayPlan().schedule(MESSAGES, MESSAGES[0].log_time_ns)] == pytest.approx(
        [0.0, 0.01, 0.02, 0.03, 0.04]
    )
    assert [m.due_s for m in ReplayPlan(rate=2).schedule(MESSAGES, MESSAGES[0].log_time_ns)] == pytest.approx(
        [0.0, 0.005, 0.01, 0.015, 0.02]
    )
    assert {m.due_s for m in ReplayPlan(rate=0).schedule(MESSAGES, MESSAGES[0].log_time_ns)} == {0.0}


def test_start_end_filters_and_replace_select_messages() -> None:
    first = MESSAGES[0].log_time_ns
    cut = list(ReplayPlan(start_s=0.01, end_s=0.03).schedule(MESSAGES, first))
    assert [m.sequence for m in cut] == [1, 2, 3] and cut[0].due_s == 0.0
    assert [m.sequence for m in ReplayPlan(key_globs=("*/reference/*",)).schedule(MESSAGES, first)] == [0, 3]
    only = ReplayPlan(replace="trajectory", keys=Keys(NS)).schedule(MESSAGES, first)
    assert [m.key for m in only] == [f"{NS}/reference/pose"] * 2
    emulator = ReplayPlan(replace="emulator", keys=Keys(NS)).schedule(MESSAGES, first)
    assert [m.sequence for m in emulator] == [1, 4]


def test_another_namespace_renames_the_keys_and_payloads_stay_as_recorded() -> None:
    plan = ReplayPlan(from_ns=NS, to_ns="lab/arm2")
    out = list(plan.schedule(MESSAGES, MESSAGES[0].log_time_ns))
    assert out[0].key == "lab/arm2/reference/pose" and [m.payload for m in out] == [m.payload for m in MESSAGES]
    assert recorded_namespace(["lab/arm2/state/joints", "other"]) == "lab/arm2"


@pytest.mark.parametrize(
    ("field", "kwargs"),
    [("rate", {"rate": -1.0}), ("start", {"start_s": -2.0}), ("end", {"start_s": 3.0, "end_s": 1.0}),
     ("replace", {"replace": "router"})],
)  # fmt: skip
def test_bad_options_name_the_option(field: str, kwargs: dict[str, float | str]) -> None:
    with pytest.raises(ConfigError, match=field):
        ReplayPlan(**kwargs)  # type: ignore[arg-type]


def test_restamping_moves_header_stamps_into_the_replays_time_and_keeps_the_rest() -> None:
    from hil.codec import MsgType, codec, header_stamp_ns, with_header_stamp
    from hil.messages import pose_stamped

    payload = codec(MsgType.POSE_STAMPED).encode(
        pose_stamped(5_000_000_123, np.array([0.1, 0.2, 0.3]), np.array([0.0, 0.0, 0.0, 1.0]))
    )
    moved = with_header_stamp(payload, 42_000_000_007)
    assert header_stamp_ns(moved) == 42_000_000_007 and len(moved) == len(payload) and moved[12:] == payload[12:]
    plan = ReplayPlan(rate=2.0)
    assert plan.restamped(6_000_000_000, 5_000_000_000, 100_000_000_000) == 100_500_000_000
