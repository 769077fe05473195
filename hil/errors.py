"""The project's exceptions: one root, subclasses that format their own one-line message."""

from __future__ import annotations

__all__ = ["BusError", "ConfigError", "DecodeError", "HilError", "MessageError", "RecordingError"]


class HilError(Exception):
    """Root of every error the project raises on purpose."""


class ConfigError(HilError):
    """A setting, flag or input file is wrong; names the field."""

    def __init__(self, field: str, problem: str) -> None:
        self.field = field
        self.problem = problem
        super().__init__(f"{field}: {problem}")


class DecodeError(HilError):
    """A payload could not be decoded as the type its key carries."""

    def __init__(self, key: str, typename: str, cause: str) -> None:
        self.key = key
        self.typename = typename
        super().__init__(f"{key}: payload is not a valid CDR {typename} ({cause})")


class MessageError(HilError):
    """A message decoded but its content is refused; `code` is one of `hil.messages.FaultCode`."""

    def __init__(self, code: str, reason: str) -> None:
        self.code = code
        self.reason = reason
        super().__init__(f"{code}: {reason}")


class BusError(HilError):
    """The Zenoh session could not be opened or an endpoint is unusable."""


class RecordingError(HilError):
    """A recording could not be written or read."""
