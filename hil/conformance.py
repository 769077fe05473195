"""The arm-endpoint conformance check (`hil conformance`): whatever serves an arm's keys, checked against
the arm-endpoint contract over Zenoh.

Each rule of `schemas/README.md` is exercised by commanding the arm and watching what it publishes;
the result is a table of rules with what was measured. It needs the arm to itself: no controller may
command it during the check.
"""

from __future__ import annotations

import bisect
import itertools
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Final

import numpy as np
import numpy.typing as npt
import pinocchio as pin
import zenoh

from hil.bus import Attachment
from hil.codec import MsgType, codec, header_stamp_ns
from hil.edge import SeqPublisher
from hil.errors import ConfigError, DecodeError, HilError, MessageError
from hil.keys import Keys
from hil.kinematics import Kinematics
from hil.messages import FaultCode, diagnostic_values, joint_positions, joint_state, pose_position
from hil.realtime import RATE_KEPT, START, assess
from hil.robot import ArmSpec
from hil.runtime import HEALTH_PERIOD_NS

__all__ = ["RULES", "Check", "ConformanceOptions", "format_table", "run_checks"]

RULES: Final = (
    "description",
    "state_rates",
    "holds_still",
    "acknowledges",
    "follows_commands",
    "velocity_limits",
    "position_limits",
    "bad_commands",
    "stale_command",
    "noise",
    "calibration",
    "tf",
    "realtime",
)
MIN_SENSOR_RATE_HZ: Final = 100.0
"""The slowest state rate the contract allows (ros2_control's default update rate)."""
SPEED_MARGIN: Final = 1.05
MOVES: Final = 20
"""Small moves that measure command-to-state latency and acknowledgements."""
RATE_TOLERANCE: Final = 0.10
FAULT_TIMEOUT_S: Final = 2.0
"""How long a fault the contract asks for may take to come, s: a busy machine can hold one up for tens of
milliseconds, an arm that does not report it never sends it."""
FAULT_SETTLE_S: Final = 0.1
RESEND_PAUSE_S: Final = 0.01
"""Between a command refused as stale and the same command sent again, s."""

Vector = npt.NDArray[np.float64]
_UNREADABLE: Final[tuple[int, Vector, Attachment | None]] = (-1, np.zeros(0), None)
"""A joint state that does not decode, or has no stamp: left out."""


@dataclass(frozen=True)
class ConformanceOptions:
    match: str = "ack"
    """`ack`: the endpoint must acknowledge commands in its samples' attachments; `settle`: it need not."""
    sensor_rate_hz: float | None = None
    """Expected state rate; None accepts any rate of at least 100 Hz."""
    tolerance_rad: float = 1e-3
    """A joint is at its target when this close, rad."""
    skip: tuple[str, ...] = ()
    window_s: float = 1.5
    """How long the state streams are observed for rates, noise and calibration, s."""

    def __post_init__(self) -> None:
        for rule in self.skip:
            if rule not in RULES:
                raise ConfigError("skip", f"unknown rule {rule!r}; rules are {', '.join(RULES)}")
        if self.sensor_rate_hz is not None and not self.sensor_rate_hz > 0:
            raise ConfigError("sensor-rate", f"must be positive, got {self.sensor_rate_hz}")


@dataclass
class Check:
    rule: str
    status: str
    """PASS, FAIL, INFO or SKIP."""
    measured: str
    requirement: str
    figures: dict[str, float] = field(default_factory=dict)


class Stream:
    """Every sample of one key, as (receive time, payload, attachment), kept by a Zenoh callback.

    The checker looks at the newest samples every few milliseconds while the endpoint publishes at its
    full rate on the same machine: each look costs a search, not a pass over everything received, so
    the check does not take the CPU from the endpoint it measures."""

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self.samples: list[tuple[int, bytes, Attachment | None]] = []
        self._times: list[int] = []  # receive times, in order (one callback thread appends)
        self._subscriber = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        raw = sample.attachment
        now = max(time.time_ns(), self._times[-1] if self._times else 0)  # in order, whatever the clock does
        self._times.append(now)  # first: a reader takes as many samples as there are, each with its time
        self.samples.append((now, sample.payload.to_bytes(), Attachment.from_bytes(raw.to_bytes() if raw else None)))

    def since(self, t_ns: int) -> list[tuple[int, bytes, Attachment | None]]:
        first, end = self.span_since(t_ns)
        return self.samples[first:end]

    def span_since(self, t_ns: int) -> tuple[int, int]:
        """[first, end) indices of the samples received since `t_ns` (the callback may append meanwhile:
        only what is there now)."""
        n = len(self.samples)
        return bisect.bisect_left(self._times, t_ns, 0, n), n


class Endpoint:
    """The arm under test, seen through its keys."""

    def __init__(self, session: zenoh.Session, keys: Keys, arm: ArmSpec) -> None:
        self.keys, self.arm = keys, arm
        self.joints = Stream(session, keys.joints)
        self.poses = Stream(session, keys.ee_pose)
        self.faults = Stream(session, keys.faults)
        self.tf = Stream(session, keys.tf)
        self.command = SeqPublisher(session, keys.command, MsgType.JOINT_STATE)
        self._joint_codec = codec(MsgType.JOINT_STATE)
        self._fault_codec = codec(MsgType.FAULT)
        self._decoded: list[tuple[int, Vector, Attachment | None]] = []
        """The joint states decoded so far, index for index with `joints.samples`."""
        self.late_commands = 0
        """Commands the arm refused as stale that `move` sent again."""

    def joint_samples(self, since_ns: int) -> list[tuple[int, Vector, Attachment | None]]:
        """(stamp, positions, attachment) of the joint states received since `since_ns`; each sample is
        decoded once, the first time it is asked for."""
        first, end = self.joints.span_since(since_ns)
        for _, payload, att in self.joints.samples[len(self._decoded) : end]:
            self._decoded.append(self._decode_joints(payload, att))
        return [d for d in self._decoded[first:end] if d is not _UNREADABLE]

    def _decode_joints(self, payload: bytes, att: Attachment | None) -> tuple[int, Vector, Attachment | None]:
        try:
            q = joint_positions(self._joint_codec.decode(payload), self.arm.joint_names)
        except (DecodeError, MessageError):
            return _UNREADABLE
        stamp = header_stamp_ns(payload)
        return (stamp, q, att) if stamp is not None else _UNREADABLE

    def current(self) -> Vector:
        samples = self.joint_samples(0)
        if not samples:
            raise HilError(f"nothing on {self.keys.joints}")
        return samples[-1][1]

    def send(self, theta: Vector, stamp_ns: int | None = None, names: list[str] | None = None) -> tuple[int, int]:
        """Command theta; returns (sequence number, send time)."""
        seq, now = self.command.seq, time.time_ns()
        msg = joint_state(
            now if stamp_ns is None else stamp_ns, self.arm.joint_names if names is None else names, theta
        )
        self.command.put(msg, command_seq=seq)
        return seq, now

    def move(
        self, theta: Vector, timeout_s: float, tol: float, reach: Vector | None = None
    ) -> tuple[int, int, int | None]:
        """Command theta and wait until a joint state shows `reach` (theta itself by default), within the
        timeout: (sequence number, send time, stamp reached or None). A command the arm refuses as stale,
        sent a moment ago with a fresh stamp, came past its expiry, held up by the bus or a busy machine;
        it is sent again while time is left, and counted in `late_commands`."""
        target = theta if reach is None else reach
        deadline = time.monotonic() + timeout_s
        while True:
            seq, sent = self.send(theta)
            reached = self.wait_reached(target, sent, deadline - time.monotonic(), tol, until_refused=True)
            if reached is not None or not self.refused_as_stale(sent):
                return seq, sent, reached
            self.late_commands += 1
            if time.monotonic() >= deadline:
                return seq, sent, None
            time.sleep(RESEND_PAUSE_S)

    def wait_reached(
        self, theta: Vector, since_ns: int, timeout_s: float, tol: float, until_refused: bool = False
    ) -> int | None:
        """Stamp of the first joint state since `since_ns` within `tol` of theta, or None (at once, with
        `until_refused`, when a stale_command fault comes first)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for stamp, q, _ in self.joint_samples(since_ns):
                if stamp >= since_ns and float(np.max(np.abs(q - theta))) <= tol:
                    return stamp
            if until_refused and self.refused_as_stale(since_ns):
                return None
            time.sleep(0.002)
        return None

    def refused_as_stale(self, since_ns: int) -> bool:
        return any(f.code == FaultCode.STALE_COMMAND for f in self.faults_since(since_ns))

    def count_faults(self, code: str, since_ns: int, timeout_s: float = FAULT_TIMEOUT_S) -> int:
        """Faults of `code` since `since_ns`, counted `FAULT_SETTLE_S` after the first came (a second one
        for the same cause comes with it), or at the timeout."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if any(f.code == code for f in self.faults_since(since_ns)):
                time.sleep(FAULT_SETTLE_S)
                break
            time.sleep(0.005)
        return sum(f.code == code for f in self.faults_since(since_ns))

    def wait_ack(self, seq: int, since_ns: int, timeout_s: float) -> bytes | None:
        """The first pose since `since_ns` acknowledging command `seq`, or None."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for _, payload, att in self.poses.since(since_ns):
                if att is not None and att.command_seq == seq:
                    return payload
            time.sleep(0.002)
        return None

    def faults_since(self, t_ns: int) -> list[Any]:
        return [self._fault_codec.decode(p) for _, p, _ in self.faults.since(t_ns)]


def _rate(stamps: list[int]) -> tuple[float, float]:
    """(rate Hz, p99 interval over median interval) of a stream of stamps."""
    if len(stamps) < 3:
        return 0.0, math.inf
    dt = np.diff(np.array(stamps, dtype=np.float64))
    return (len(stamps) - 1) / ((stamps[-1] - stamps[0]) * 1e-9), float(np.percentile(dt, 99) / np.median(dt))


class _Checker:
    """One conformance run: the rules in order, each a method that adds its Check."""

    def __init__(self, session: zenoh.Session, keys: Keys, options: ConformanceOptions) -> None:
        self.session, self.keys, self.options = session, keys, options
        self.checks: list[Check] = []
        self.tol = options.tolerance_rad

    def add(self, rule: str, ok: bool | None, measured: str, requirement: str, **figures: float) -> None:
        status = "INFO" if ok is None else ("PASS" if ok else "FAIL")
        self.checks.append(Check(rule, status, measured, requirement, {k: float(v) for k, v in figures.items()}))

    def wanted(self, rule: str) -> bool:
        if rule in self.options.skip:
            self.checks.append(Check(rule, "SKIP", "skipped on request", ""))
            return False
        return True

    def run(self) -> list[Check]:
        urdf = self.description()
        if urdf is None:
            return self.checks
        self.urdf, self.arm = urdf, ArmSpec.from_urdf(urdf)
        self.endpoint = Endpoint(self.session, self.keys, self.arm)
        self.diagnostics = Stream(self.session, self.keys.diagnostics)
        if not self.observe():
            return self.checks
        self.margin_low, self.margin_high = self.arm.lower + 0.3, self.arm.upper - 0.3
        for rule in ("state_rates", "holds_still", "noise", "calibration", "tf"):
            if self.wanted(rule):
                getattr(self, rule)()
        self.position = self.start
        self.follows_commands()
        for rule in ("velocity_limits", "position_limits", "bad_commands", "stale_command", "realtime"):
            if self.wanted(rule):
                getattr(self, rule)()
        return self.checks

    def motion_time(self, a: Vector, b: Vector) -> float:
        return float(np.max(np.abs(b - a) / self.arm.velocity))

    def description(self) -> str | None:
        """The URDF, which gives the joint names and limits every later rule uses."""
        requirement = f"a URDF on {self.keys.robot_description}, answering queries"
        deadline = time.monotonic() + 5.0  # a fresh session learns of the queryable after a moment
        while time.monotonic() < deadline:
            for reply in self.session.get(self.keys.robot_description, timeout=1.0):
                if reply.ok is None:
                    continue
                try:
                    urdf = str(codec(MsgType.STRING).decode(reply.ok.payload.to_bytes()).data)
                    arm = ArmSpec.from_urdf(urdf)
                except (DecodeError, ConfigError):
                    continue
                self.add("description", True, f"URDF with {arm.dof} joints", requirement)
                return urdf
            time.sleep(0.1)
        self.add("description", False, "no URDF answered a query", requirement)
        return None

    def observe(self) -> bool:
        """Watch the state streams for a window without commanding anything. On an arm that reports its
        schedule the window opens as a report comes, so that its next report after the window gives the
        arm's own account of the window (rule realtime)."""
        asked = time.time_ns()
        deadline = time.monotonic() + 1.5e-9 * HEALTH_PERIOD_NS
        while time.monotonic() < deadline and not self._arm_reports(asked):
            time.sleep(0.01)
        self.t0 = time.time_ns()
        time.sleep(self.options.window_s)
        self.joints = self.endpoint.joint_samples(self.t0)
        self.poses = [p for _, p, _ in self.endpoint.poses.since(self.t0)]
        if not self.joints or not self.poses:
            self.add(
                "state_rates",
                False,
                f"joints {len(self.joints)}, poses {len(self.poses)} samples",
                "both streams publishing",
            )
            return False
        self.start = self.joints[-1][1]
        self.rate_j = _rate([s for s, _, _ in self.joints])[0]
        self.period_s = 1.0 / max(self.rate_j, 1.0)
        return True

    def state_rates(self) -> None:
        rate_j, jitter_j = _rate([s for s, _, _ in self.joints])
        rate_p, jitter_p = _rate([s for s in (header_stamp_ns(p) for p in self.poses) if s is not None])
        expected = self.options.sensor_rate_hz
        ok = min(rate_j, rate_p) >= MIN_SENSOR_RATE_HZ and max(jitter_j, jitter_p) < 5.0
        if expected is not None:
            ok = ok and all(abs(r - expected) <= RATE_TOLERANCE * expected for r in (rate_j, rate_p))
        need = f">= {MIN_SENSOR_RATE_HZ:.0f} Hz" + (f", {expected:g} Hz +- 10%" if expected else "")
        self.add(
            "state_rates",
            ok,
            f"joints {rate_j:.0f} Hz, pose {rate_p:.0f} Hz (p99/median interval {max(jitter_j, jitter_p):.2f})",
            need + ", steady",
            joints_hz=rate_j,
            pose_hz=rate_p,
        )

    def holds_still(self) -> None:
        spread = float(np.max(np.ptp(np.array([q for _, q, _ in self.joints]), axis=0)))
        self.add(
            "holds_still",
            spread <= self.tol,
            f"joint spread {spread:.2e} rad over {self.options.window_s:g} s",
            f"no motion without a command (<= {self.tol:g} rad)",
            spread_rad=spread,
        )

    def _pose_messages(self) -> list[Any]:
        return [codec(MsgType.POSE_STAMPED).decode(p) for p in self.poses]

    def noise(self) -> None:
        msgs = self._pose_messages()
        xs = np.array([pose_position(m) for m in msgs])
        R = [pin.Quaternion(o.w, o.x, o.y, o.z).toRotationMatrix() for o in (m.pose.orientation for m in msgs)]
        angles = np.degrees(np.array([pin.log3(R[0].T @ Ri) for Ri in R]))
        sigma_p, sigma_r = float(np.mean(np.std(xs, axis=0))), float(np.mean(np.std(angles, axis=0)))
        self.add(
            "noise",
            None,
            f"position {sigma_p * 1e3:.3g} mm, orientation {sigma_r:.3g} deg (std per axis)",
            "reported",
            position_m=sigma_p,
            orientation_deg=sigma_r,
        )

    def calibration(self) -> None:
        x_mean = np.mean([pose_position(m) for m in self._pose_messages()], axis=0)
        offset = float(np.linalg.norm(Kinematics(self.urdf).ee_position(self.start) - x_mean))
        self.add(
            "calibration",
            None,
            f"nominal FK differs from the measured pose by {offset * 1e3:.3g} mm",
            "reported",
            offset_m=offset,
        )

    def tf(self) -> None:
        rate = len(self.endpoint.tf.since(self.t0)) / self.options.window_s
        self.add("tf", None, f"{rate:.0f} Hz on {self.keys.tf}", "reported", rate_hz=rate)

    def follows_commands(self) -> None:
        """Small moves back and forth, sent at random phases of the sensor period so that the time to the
        first moving sample averages half a period over the latency; also checks acknowledgements."""
        endpoint, position = self.endpoint, self.start
        rng = np.random.default_rng(0)
        delays: list[float] = []
        latencies: list[float] = []
        reach_times: list[float] = []
        acked = ack_after_reach = 0
        for i in range(MOVES):
            target = np.clip(self.start + (0.05 if i % 2 == 0 else -0.05), self.margin_low, self.margin_high)
            time.sleep(rng.uniform(0.0, self.period_s))
            seq, sent, reached = endpoint.move(target, 1.0 + 2 * self.motion_time(position, target), self.tol)
            if reached is None:
                break
            reach_times.append((reached - sent) * 1e-9)
            first = next(
                (
                    (t, q)
                    for t, q, _ in endpoint.joint_samples(sent)
                    if t >= sent and np.max(np.abs(q - position)) > 1e-9
                ),
                None,
            )
            if first is not None:
                delays.append((first[0] - sent) * 1e-9)
                # a velocity-limited move says when it started: the fraction covered over its duration
                fraction = float(np.max(np.abs(first[1] - position)) / np.max(np.abs(target - position)))
                if fraction < 1.0:
                    latencies.append(delays[-1] - fraction * self.motion_time(position, target))
                else:
                    latencies.append(delays[-1] - self.period_s / 2)
            ack = endpoint.wait_ack(seq, sent, 0.2)
            if ack is not None:
                acked += 1
                stamp = header_stamp_ns(ack)
                ack_after_reach += int(stamp is not None and stamp >= reached - round(self.period_s * 1e9) - 1)
            position = target
        self.position = position
        n = len(reach_times)
        if self.wanted("follows_commands"):
            d = np.array(delays) * 1e3 if delays else np.array([math.nan])
            # the arm's own latency: motion start after the command, less the bus's one-way delay, measured
            # on the state samples as receive time minus stamp (clocks of one machine, or synchronised)
            one_way_ms = float(
                np.median([r - (header_stamp_ns(p) or r) for r, p, _ in endpoint.joints.since(self.t0)]) * 1e-6
            )
            latency_ms = max(0.0, float(np.median(latencies) * 1e3) - one_way_ms) if latencies else math.nan
            self.add(
                "follows_commands",
                n == MOVES,
                f"{n}/{MOVES} reached; command to first moving state p50 {np.median(d):.2f} ms, "
                f"p99 {np.percentile(d, 99):.2f} ms; actuation latency ~{latency_ms:.2f} ms (bus {one_way_ms:.2f} ms)",
                "every command reached within its motion time + 1 s",
                command_to_state_p50_ms=float(np.median(d)),
                command_to_state_p99_ms=float(np.percentile(d, 99)),
                actuation_latency_ms=latency_ms,
                bus_one_way_ms=one_way_ms,
                reach_p50_ms=float(np.median(reach_times) * 1e3) if reach_times else math.nan,
            )
        if self.options.match != "ack":
            self.checks.append(Check("acknowledges", "SKIP", "not required with --match settle", ""))
        elif self.wanted("acknowledges"):
            self.add(
                "acknowledges",
                acked == n and ack_after_reach == n and n > 0,
                f"{acked}/{n} commands acknowledged, {ack_after_reach} only once reached",
                "state samples carry the reached command's sequence number",
            )

    def velocity_limits(self) -> None:
        """One long move; speeds from consecutive joint states, from the last one before the command."""
        position, endpoint = self.position, self.endpoint
        far = np.clip(np.where(position > 0, position - 0.8, position + 0.8), self.margin_low, self.margin_high)
        _, sent, reached = endpoint.move(far, 2.0 + 2 * self.motion_time(position, far), self.tol)
        everything = [(s, q) for s, q, _ in endpoint.joint_samples(0)]
        start_index = next((i for i, (s, _) in enumerate(everything) if s >= sent), len(everything))
        ratio = 0.0
        for (s0, q0), (s1, q1) in itertools.pairwise(everything[max(0, start_index - 1) :]):
            if s1 > s0:
                ratio = max(ratio, float(np.max(np.abs(q1 - q0) / ((s1 - s0) * 1e-9) / self.arm.velocity)))
        self.add(
            "velocity_limits",
            reached is not None and ratio <= SPEED_MARGIN,
            f"fastest joint at {ratio:.2f} x its limit" + ("" if reached is not None else ", target not reached"),
            f"<= {SPEED_MARGIN:.2f} x the URDF velocity limits",
            max_speed_ratio=ratio,
        )
        self.position = far if reached is not None else endpoint.current()

    def position_limits(self) -> None:
        """One joint commanded past its upper limit."""
        arm, endpoint = self.arm, self.endpoint
        beyond = self.position.copy()
        beyond[0] = arm.upper[0] + 0.2
        saturated = arm.saturate(beyond)
        timeout = 2.0 + 2 * self.motion_time(self.position, saturated)
        _, sent, reached = endpoint.move(beyond, timeout, self.tol, reach=saturated)
        faults = endpoint.count_faults(FaultCode.OUT_OF_LIMITS, sent)  # and time for an overshoot to show
        peak = max((q[0] for _, q, _ in endpoint.joint_samples(sent)), default=math.nan)
        self.add(
            "position_limits",
            reached is not None and peak <= arm.upper[0] + self.tol and faults >= 1,
            f"joint 1 settled at {peak:.4f} rad (limit {arm.upper[0]:.4f}); {faults} out_of_limits fault(s)",
            "saturated at the limit and reported on faults",
            peak_rad=peak,
        )
        self.position = saturated if reached is not None else endpoint.current()

    def bad_commands(self) -> None:
        """Each refused with one fault; the arm keeps publishing and holding."""
        arm, endpoint, position, m = self.arm, self.endpoint, self.position, self.arm.dof
        cases: list[tuple[str, Callable[[], object]]] = [
            (
                FaultCode.WRONG_JOINT_COUNT,
                lambda: endpoint.send(position[: m - 1], names=list(arm.joint_names[: m - 1])),
            ),
            (FaultCode.NOT_FINITE, lambda: endpoint.send(np.r_[position[:-1], np.nan])),
            (FaultCode.NOT_FINITE, lambda: endpoint.send(np.r_[position[:-1], np.inf])),
            (FaultCode.WRONG_JOINT_NAMES, lambda: endpoint.send(position, names=["elbow"] * m)),
            (FaultCode.UNDECODABLE, lambda: endpoint.command.put_raw(b"\x00\x01\x00\x00not a JointState")),
        ]
        t_bad = time.time_ns()
        missing = []
        for code, send in cases:
            t = time.time_ns()
            send()
            if endpoint.count_faults(code, t) != 1:
                missing.append(code)
        time.sleep(0.2)
        after = endpoint.joint_samples(t_bad)
        rate_after = _rate([s for s, _, _ in after])[0]
        drift = float(np.max(np.abs(after[-1][1] - position))) if after else math.inf
        # publishing on: a stopped or crashed arm gives no state. The floor is half the arm's idle rate, at
        # most the contract's own (100 Hz): a machine busy beside a 1 kHz arm halved what it published in
        # this 1 s window once (419 against 879 Hz), which is for state_rates and realtime to judge
        floor_hz = min(0.5 * self.rate_j, MIN_SENSOR_RATE_HZ)
        self.add(
            "bad_commands",
            not missing and rate_after >= floor_hz and drift <= self.tol,
            f"faults for {len(cases) - len(missing)}/{len(cases)}"
            + (f" (not one each: {', '.join(missing)})" if missing else "")
            + f"; still {rate_after:.0f} Hz, moved {drift:.1e} rad",
            f"one fault each, publishing on (>= {floor_hz:.0f} Hz), holding the last valid configuration",
        )

    def stale_command(self) -> None:
        target = np.clip(self.position + 0.05, self.margin_low, self.margin_high)
        t = time.time_ns()
        self.endpoint.send(target, stamp_ns=t - 1_000_000_000)
        stale = self.endpoint.count_faults(FaultCode.STALE_COMMAND, t)
        time.sleep(max(0.0, 0.3 - (time.time_ns() - t) * 1e-9))  # time for a wrong move to show
        after = self.endpoint.joint_samples(t)
        drift = float(np.max(np.abs(after[-1][1] - self.position))) if after else math.inf
        self.add(
            "stale_command",
            drift <= self.tol and stale == 1,
            f"moved {drift:.1e} rad; {stale} stale_command fault(s)",
            "a command stamped 1 s ago is not acted on, and reported",
        )

    def _reports(self, since_ns: int = 0) -> list[tuple[int, str, dict[str, float]]]:
        """(receive time, service, figures) of each service's timing report received since `since_ns`."""
        out: list[tuple[int, str, dict[str, float]]] = []
        for t, payload, _ in self.diagnostics.since(since_ns):
            try:
                statuses = diagnostic_values(codec(MsgType.DIAGNOSTICS).decode(payload, self.keys.diagnostics))
            except DecodeError:
                continue
            out.extend((t, name, values) for name, values in statuses)
        return out

    def _arm_reports(self, since_ns: int = 0) -> list[tuple[int, dict[str, float]]]:
        """The reports of the arm: whichever service reports its sensor's schedule."""
        return [(t, values) for t, _, values in self._reports(since_ns) if "sensor_due" in values]

    def _window_rate(self) -> tuple[float, float] | None:
        """The arm's states published over those due by its own account, and its sensor rate, from the
        report that opened the rate window to the first one after it closed; None without both (or with a
        restart between them)."""
        reports = self._arm_reports()
        closed = self.t0 + round(self.options.window_s * 1e9)
        opened = [v for t, v in reports if t <= self.t0]
        after = [v for t, v in reports if t >= closed]
        if not opened or not after or opened[-1].get(START) != after[0].get(START):
            return None
        a, b = opened[-1], after[0]
        due, rate_hz = b["sensor_due"] - a["sensor_due"], b.get("sensor_rate_hz", 0.0)
        if not due > 0 or not rate_hz > 0:
            return None
        return (b.get("sensor_done", 0.0) - a.get("sensor_done", 0.0)) / due, rate_hz

    def realtime(self) -> None:
        """The endpoint's own account of real time (`hil.realtime`), from its report after the checks and
        over the rate window: an emulator that fell behind is not the arm it was configured as, and the
        figures above are not its. A command refused as stale and sent again is this machine's, or the
        bus's, lateness too."""
        ended = time.time_ns()
        deadline = time.monotonic() + 2.5e-9 * HEALTH_PERIOD_NS
        while time.monotonic() < deadline and not self.diagnostics.since(ended):
            time.sleep(0.05)
        reports: dict[str, list[dict[str, float]]] = {}
        for _, name, values in self._reports():
            reports.setdefault(name, []).append(values)
        verdict = assess(reports)
        requirement = "an endpoint that reports its timing keeps it"
        why = [] if verdict is None else list(verdict.why)
        figures = {} if verdict is None else {k: v for k, v in verdict.to_json().items() if isinstance(v, float)}
        window = self._window_rate()
        if window is not None and window[0] < RATE_KEPT:
            ratio, rate_hz = window
            why.append(
                f"the arm published {ratio * rate_hz:.0f} of {rate_hz:.0f} states/s while its rates were measured"
            )
        if late := self.endpoint.late_commands:
            why.append(f"{late} command{'s' if late != 1 else ''} came past the arm's expiry (refused, sent again)")
        at = ""  # the priority the endpoint says it runs at (hil.priority), where it says
        if verdict is not None and verdict.priorities:
            priority = max(verdict.priorities.values())
            figures["realtime_priority"] = float(priority)
            at = f"; at SCHED_FIFO priority {priority}" if priority else "; at normal priority"
        if why:
            self.add("realtime", False, "did not keep real time: " + "; ".join(why) + at, requirement, **figures)
        elif verdict is None:
            self.add("realtime", None, f"no timing reported on {self.keys.diagnostics}", requirement)
        else:
            rate = "" if verdict.sensor_rate_ratio is None else f"{verdict.sensor_rate_ratio:.1%} of its states"
            p99 = verdict.command_latency_p99_s
            ack = "" if p99 is None else f", commands acknowledged within {p99 * 1e3:.2f} ms (p99, motion aside)"
            self.add("realtime", True, f"kept real time: {rate}{ack}{at}", requirement, **figures)


def run_checks(session: zenoh.Session, keys: Keys, options: ConformanceOptions) -> list[Check]:
    """Every rule of the contract against the endpoint serving `keys`, in order."""
    return _Checker(session, keys, options).run()


def format_table(checks: list[Check]) -> str:
    width = max(len(c.rule) for c in checks)
    lines = [f"{'rule':<{width}}  result  measured  [requirement]"]
    for c in checks:
        req = f"  [{c.requirement}]" if c.requirement else ""
        lines.append(f"{c.rule:<{width}}  {c.status:<6}  {c.measured}{req}")
    return "\n".join(lines)
