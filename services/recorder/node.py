"""The recorder as a node of the virtual-time executor (`hil.executor`): every sample as it is published,
written in the order of the times it was published at (then key, then number), as the recorder writes
them in the rounds of `hil.simtime`; what was published ahead for after the end of time is left out."""

from __future__ import annotations

import heapq
import logging
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO

from hil.bus import Attachment
from hil.executor import Context, Delivery
from services.recorder.sink import McapSink

__all__ = ["RecorderNode"]

NAME = "recorder"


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
    ) -> None:
        self.path, self.subscriptions = path, subscriptions
        self.until_ns = 0
        self._open_sink, self._create, self._sync, self._finish = open_sink, create, sync, finish
        self.log = logging.getLogger(NAME)
        self._held: list[tuple[int, str, int, int, bytes]] = []
        """(published at, key, number, order taken, payload) of what has not been written yet, as a heap."""
        self._taken = 0
        self._stream: BinaryIO | None = None
        self._sink: McapSink | None = None
        self._synced = 0

    def start(self, ctx: Context) -> None:
        self.until_ns = ctx.until_ns()
        self._stream = self._create()
        self._sink = self._open_sink(self._stream)
        self._synced = self._stream.tell()
        for key_expr in self.subscriptions:
            ctx.observe(key_expr, self._take)
        ctx.on_instant_done(self._write)
        self.log.info("recording %s into %s, in virtual time", ", ".join(self.subscriptions), self.path)

    def _take(self, sample: Delivery) -> None:
        att = Attachment.from_bytes(sample.attachment)
        at = att.time_ns if att is not None and att.time_ns is not None else sample.published_ns
        heapq.heappush(self._held, (at, sample.key, att.seq if att else -1, self._taken, sample.payload))
        self._taken += 1

    def _write(self, until_ns: int) -> None:
        """What was published for `until_ns` or before, in order."""
        assert self._sink is not None and self._stream is not None
        held, sink = self._held, self._sink
        if not held or held[0][0] > until_ns:
            return
        while held and held[0][0] <= until_ns:
            at, key, seq, _, payload = heapq.heappop(held)
            sink.write(key, at, payload, seq if seq >= 0 else None)
        self._synced = self._sync(self._stream, self._synced)

    def close(self) -> int:
        assert self._sink is not None and self._stream is not None
        self._write(self.until_ns)
        if self._held:  # the trajectory publishes ahead: what it published for after the end never came
            self.log.info("left out %d samples published for after the end of virtual time", len(self._held))
        self._sink.close()
        self._stream.close()
        self._finish(self._sink)
        return 0
