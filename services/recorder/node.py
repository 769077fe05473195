"""The recorder as a node (`hil.executor`): every sample as it is published (or, from the bus, as it comes),
written in the order of the times it was published at (on the wall clock, for a sample from the bus, when
it came), then key, then number, once every sample of
those times is here (`Context.on_settled`): the file is the same from run to run in virtual time, and
in log-time order. What was published ahead for after the end of time is left out.

Standing by, it holds only the last `standby_window_ns` in memory and writes nothing until it is
promoted (SIGUSR1, `promoted`): then it takes over from a recorder that died, from what it held on."""

from __future__ import annotations

import heapq
import logging
import threading
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO, Final

from hil.bus import Attachment
from hil.executor import NEVER_NS, Context, Delivery
from services.recorder.sink import McapSink

__all__ = ["STANDBY_LOOK_NS", "RecorderNode"]

NAME = "recorder"
STANDBY_LOOK_NS: Final = 5_000_000
"""How often a standby looks whether it has been promoted, and drops what left its window."""


class RecorderNode:
    name = NAME

    def __init__(
        self,
        path: Path,
        subscriptions: list[str],
        open_sink: Callable[[BinaryIO], McapSink],
        create: Callable[[], BinaryIO],
        sync: Callable[[BinaryIO, int], int],
        finish: Callable[[McapSink], None],
        promoted: threading.Event | None = None,
        standby_window_ns: int = 0,
        service: str = NAME,
    ) -> None:
        self.service = service
        """The service it is known as on the bus: a standby's own name until it takes over."""
        self.path, self.subscriptions = path, subscriptions
        self._open_sink, self._create, self._sync, self._finish = open_sink, create, sync, finish
        self._promoted, self._window_ns = promoted, standby_window_ns
        self.log = logging.getLogger(NAME)
        self._held: list[tuple[int, str, int, int, bytes]] = []
        """(published at, key, number, order taken, payload) of what has not been written yet, as a heap."""
        self._standby: deque[tuple[int, str, int, int, bytes]] = deque()
        """Standing by: what was taken within the window, in the order it came."""
        self._taken = 0
        self._stream: BinaryIO | None = None
        self._sink: McapSink | None = None
        self._synced = 0
        self._ctx: Context | None = None

    @property
    def standing_by(self) -> bool:
        return self._promoted is not None and not self._promoted.is_set()

    def start(self, ctx: Context) -> None:
        self._ctx = ctx
        for key_expr in self.subscriptions:
            ctx.observe(key_expr, self._take)
        ctx.on_settled(self._write)
        if self.standing_by:
            window_s = self._window_ns * 1e-9
            self.log.info("standing by, holding the last %.1f s, to record into %s", window_s, self.path)
            ctx.at(ctx.now_ns(), self._stand_by)
        else:
            self._open()

    def _open(self) -> None:
        self._stream = self._create()
        self._sink = self._open_sink(self._stream)
        self._synced = self._stream.tell()
        self.log.info("recording %s into %s", ", ".join(self.subscriptions), self.path)

    def _stand_by(self) -> None:
        assert self._ctx is not None and self._promoted is not None
        now = self._ctx.now_ns()
        if self._promoted.is_set():
            held_s = (now - self._standby[0][0]) * 1e-9 if self._standby else 0.0
            self.log.info("taking over, from the %d samples of the last %.1f s", len(self._standby), held_s)
            self._ctx.known_as(NAME)
            self._open()
            for entry in self._standby:
                heapq.heappush(self._held, entry)
            self._standby.clear()
            self._write(now)
            return
        while self._standby and self._standby[0][0] < now - self._window_ns:
            self._standby.popleft()
        self._ctx.at(now + STANDBY_LOOK_NS, self._stand_by)

    def _take(self, sample: Delivery) -> None:
        att = Attachment.from_bytes(sample.attachment)
        entry = (sample.published_ns, sample.key, att.seq if att else -1, self._taken, sample.payload)
        self._taken += 1
        if self._sink is None:
            self._standby.append(entry)
        else:
            heapq.heappush(self._held, entry)

    def _write(self, until_ns: int) -> None:
        """What was published for `until_ns` or before, in order."""
        held, sink = self._held, self._sink
        if sink is None or not held or held[0][0] > until_ns:
            return
        assert self._stream is not None
        while held and held[0][0] <= until_ns:
            at, key, seq, _, payload = heapq.heappop(held)
            sink.write(key, at, payload, seq if seq >= 0 else None)
        self._synced = self._sync(self._stream, self._synced)

    def close(self) -> int:
        assert self._ctx is not None
        if self._sink is None:
            return 0  # a standby never promoted: nothing to write
        assert self._stream is not None
        until = self._ctx.until_ns()
        self._write(until if until != NEVER_NS else NEVER_NS - 1)
        if self._held:  # published ahead for after the end of time: never came
            self.log.info("left out %d samples published for after the end of virtual time", len(self._held))
        self._sink.close()
        self._stream.close()
        self._finish(self._sink)
        return 0
