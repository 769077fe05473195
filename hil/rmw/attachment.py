"""rmw_zenoh's sample attachment (attachment_helpers.cpp), and the checks a subscriber makes of it."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

import zenoh
from zenoh.ext import Int64, z_deserialize, z_serialize

from hil.errors import FaultCode
from hil.rmw.names import parse_data_key
from hil.rmw.tokens import GID_SIZE

__all__ = ["RmwAttachment", "SampleCheck"]


SIZE: Final = 33
"""rmw_zenoh 0.2.4 and later (Jazzy), 0.6.0 and later (Rolling, Kilted), 0.1.2 and later (Humble)."""
NAMED: Final = ("sequence_number", "source_timestamp", "source_gid")
"""The names before each field in the releases before those (0.2.0-0.2.3, 0.3.0-0.5.0, 0.1.0-0.1.1)."""
NAMED_SIZE: Final = SIZE + sum(1 + len(name) for name in NAMED)
LAYOUTS: Final = f"{SIZE} bytes (rmw_zenoh 0.2.4, 0.6.0 and later) or {NAMED_SIZE} with named fields (before)"


@dataclass(frozen=True, slots=True)
class RmwAttachment:
    """The attachment of every rmw_zenoh sample: (int64 sequence number, int64 source timestamp ns,
    16-byte gid) in zenoh-ext's serialization, the gid as a sequence of 16 uint8 (33 bytes in all).

    Releases before 0.2.4 (Jazzy) and 0.6.0 (Rolling) wrote each field after its name, a string in the
    same serialization (`ze_serializer_serialize_str(serializer, "sequence_number")`, then the value:
    77 bytes); rmw_zenoh PRs #605 and #601 dropped the names. Both are read; the current one is written."""

    sequence_number: int
    source_timestamp: int
    source_gid: bytes

    def to_bytes(self) -> bytes:
        return bytes(
            z_serialize((Int64(self.sequence_number), Int64(self.source_timestamp), self.source_gid)).to_bytes()
        )

    @classmethod
    def from_bytes(cls, data: bytes | None) -> RmwAttachment | None:
        """The attachment in `data`, of either layout; None if there is none or it is of neither."""
        if data is None or len(data) not in (SIZE, NAMED_SIZE):
            return None
        try:
            if len(data) == SIZE:
                seq, stamp, gid = z_deserialize(tuple[Int64, Int64, bytes], zenoh.ZBytes(data))
            else:
                fields = z_deserialize(tuple[str, Int64, str, Int64, str, bytes], zenoh.ZBytes(data))
                if fields[0::2] != NAMED:
                    return None
                seq, stamp, gid = fields[1::2]
        except (zenoh.ext.ZDeserializeError, ValueError, TypeError):
            return None
        if len(gid) != GID_SIZE:
            return None
        return cls(int(seq), int(stamp), bytes(gid))


class SampleCheck:
    """What rmw_zenoh's wire promises of every sample on one topic: its type name and hash, its attachment,
    and sequence numbers that only go up per publisher. `refusal` says which promise a sample breaks."""

    def __init__(self, key: str) -> None:
        self.key = key
        parsed = parse_data_key(key)
        assert parsed is not None, key
        self.topic, self.typename, self.hash = parsed[1:]
        self.pattern = f"{key.rsplit('/', 2)[0]}/*/*"
        """Every type and hash on the topic: subscribed to, so that a sample of another is seen and refused."""
        self._last: dict[bytes, int] = {}

    def refusal(self, key: str, attachment: bytes | None) -> tuple[str, str] | None:
        """(code, one-line reason) if the sample on `key` with `attachment` is to be refused; None if it is good."""
        if key != self.key:
            parsed = parse_data_key(key)
            theirs = f"{parsed[2]} {parsed[3]}" if parsed else key.rsplit("/", 2)[-2]
            return FaultCode.WRONG_TYPE, f"{self.topic}: got {theirs}, expected {self.typename} {self.hash}"
        att = RmwAttachment.from_bytes(attachment)
        if att is None:
            what = "none" if attachment is None else f"{len(attachment)} bytes"
            return FaultCode.BAD_ATTACHMENT, f"{self.topic}: expected rmw_zenoh's attachment of {LAYOUTS}, got {what}"
        last = self._last.get(att.source_gid)
        self._last[att.source_gid] = att.sequence_number if last is None else max(last, att.sequence_number)
        if last is not None and att.sequence_number <= last:
            gid = att.source_gid.hex()
            return (
                FaultCode.SEQUENCE_BACKWARDS,
                f"{self.topic}: publisher {gid} sent {att.sequence_number} after {last}",
            )
        return None
