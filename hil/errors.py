"""The project's exceptions (one root, subclasses that format their own one-line message), and the codes
of the faults a refused input is reported with."""

from __future__ import annotations

from typing import Final

__all__ = ["BusError", "ConfigError", "DecodeError", "FaultCode", "HilError", "MessageError", "RecordingError"]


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


class FaultCode:
    """Values of `hil_msgs/msg/Fault.code` (the constants of Fault.msg)."""

    UNDECODABLE: Final = "undecodable"
    WRONG_JOINT_COUNT: Final = "wrong_joint_count"
    WRONG_JOINT_NAMES: Final = "wrong_joint_names"
    NOT_FINITE: Final = "not_finite"
    OUT_OF_LIMITS: Final = "out_of_limits"
    STALE_COMMAND: Final = "stale_command"
    MEASUREMENT_TIMEOUT: Final = "measurement_timeout"
    STEP_LIMITED: Final = "step_limited"
    WRONG_TYPE: Final = "wrong_type"
    """On the rmw_zenoh wire: a sample of another type name or hash than the topic's (another distro)."""
    BAD_ATTACHMENT: Final = "bad_attachment"
    """On the rmw_zenoh wire: a sample without rmw_zenoh's attachment, or with one of another layout."""
    SEQUENCE_BACKWARDS: Final = "sequence_backwards"
    """On the rmw_zenoh wire: a publisher's sequence number at or below one it sent before."""
