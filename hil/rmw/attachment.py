"""rmw_zenoh's sample attachment (attachment_helpers.cpp), and the checks a subscriber makes of it."""

from __future__ import annotations

from dataclasses import dataclass

import zenoh
from zenoh.ext import Int64, z_deserialize, z_serialize

from hil.errors import FaultCode
from hil.rmw.names import parse_data_key
from hil.rmw.tokens import GID_SIZE

__all__ = ["RmwAttachment", "SampleCheck"]


@dataclass(frozen=True, slots=True)
class RmwAttachment:
    """The attachment of every rmw_zenoh sample: (int64 sequence number, int64 source timestamp ns,
    16-byte gid) in zenoh-ext's serialization, the gid as a sequence of 16 uint8 (33 bytes in all)."""

    sequence_number: int
    source_timestamp: int
    source_gid: bytes

    def to_bytes(self) -> bytes:
        return bytes(
            z_serialize((Int64(self.sequence_number), Int64(self.source_timestamp), self.source_gid)).to_bytes()
        )

    @classmethod
    def from_bytes(cls, data: bytes | None) -> RmwAttachment | None:
        """The attachment in `data`; None if there is none or it is not of this layout."""
        if data is None or len(data) != 33:
            return None
        try:
            seq, stamp, gid = z_deserialize(tuple[Int64, Int64, bytes], zenoh.ZBytes(data))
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
            return FaultCode.BAD_ATTACHMENT, f"{self.topic}: expected rmw_zenoh's 33-byte attachment, got {what}"
        last = self._last.get(att.source_gid)
        self._last[att.source_gid] = att.sequence_number if last is None else max(last, att.sequence_number)
        if last is not None and att.sequence_number <= last:
            gid = att.source_gid.hex()
            return (
                FaultCode.SEQUENCE_BACKWARDS,
                f"{self.topic}: publisher {gid} sent {att.sequence_number} after {last}",
            )
        return None
