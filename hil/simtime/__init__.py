"""Virtual time across processes: one clock owner grants time, every participant runs up to it, in lockstep.

The owner (`hil clock`) grants a time T in numbered rounds. A participant takes a grant only once it
has received every sample published in the rounds before (the grant carries the count per key, the
participants' reports their own), so what any process does in a round depends on nothing but what
was published before it: the same inputs give the same run, to the byte. It then does what is due by
T and reports how many samples it has published per key and when it next has something due. Until a
round publishes nothing, the owner grants the same T again (so a reaction at T is seen at T); then it
grants the earliest time anyone has something due. Time thus jumps from event to event, as fast as
the bus allows, and no process ever misses a step for being slow.

The controller and the arm do not wait for a round per command: within each round they hand a turn
to each other directly (`PairClock`), with a modelled bus delay between them.

`protocol` holds the rounds' keys and records and the owner's decision (`Schedule`, pure); `participant`
a participant's side on the bus (`SimClock`); `pair` the controller and the arm within a round (`PairClock`).
"""

from hil.simtime.pair import HostedEnd, PairClock, Turn, hosting
from hil.simtime.participant import SimClock
from hil.simtime.protocol import (
    LOOKAHEAD_NS,
    PAIR_WINDOW_NS,
    SIM_EPOCH_NS,
    Grant,
    Ready,
    Schedule,
    grant_key,
    participant_key,
    ready_key,
    turn_key,
)

__all__ = [
    "LOOKAHEAD_NS",
    "PAIR_WINDOW_NS",
    "SIM_EPOCH_NS",
    "Grant",
    "HostedEnd",
    "PairClock",
    "Ready",
    "Schedule",
    "SimClock",
    "Turn",
    "grant_key",
    "hosting",
    "participant_key",
    "ready_key",
    "turn_key",
]
