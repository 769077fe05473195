"""The executor (`hil.executor`) on its own: events in time order, priorities within an instant,
deliveries the bus delay after publication in virtual time, the newest sample taken when asked, `soon`, a
node that finishes or raises; the same nodes on the wall clock, with timers at their deadlines and samples
from another session handed to them; then composed runs whose samples a session in another process
receives."""

from __future__ import annotations

import os
import subprocess
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from hil.bus import BusConfig, open_session
from hil.clock import VirtualClock, WallClock
from hil.edge import ZenohEdge
from hil.executor import Context, Delivery, Executor, Newest, NodeError
from tests.conftest import Processes, free_port, hil_command, scaled, wait_for_port

MS = 1_000_000
START = 10**18
SOURCE, SEEN, WAKE = 0, 1, 2
"""The priorities the probes use: as the arm's own events, the samples a controller looks at, its wake-up."""


@dataclass
class Probe:
    """A node that does what it is told at the times it is told, and notes what happens to it."""

    name: str
    plan: list[tuple[int, int, str]] = field(default_factory=list)
    """(time, priority, what): `pub` publishes on `k`, `fail` raises, `end` finishes it, anything else is
    noted."""
    seen: list[tuple[int, str]] = field(default_factory=list)
    delay_ns: int = 0
    newest: Newest | None = None
    key: str = "k"

    def start(self, ctx: Context) -> None:
        self.ctx = ctx
        self.pub = ctx.publisher(self.key)
        if self.delay_ns:
            ctx.subscribe(self.key, self.take, self.delay_ns, SEEN)
            self.newest = ctx.newest(self.key, self.delay_ns)
        for t, priority, what in self.plan:
            ctx.at(t, lambda what=what: self.do(what), priority)

    def do(self, what: str) -> None:
        now = self.ctx.now_ns()
        if what == "pub":
            self.pub.put_raw(str(now).encode())
            self.ctx.soon(lambda: self.seen.append((self.ctx.now_ns(), "soon")))
        elif what == "fail":
            raise ValueError("as asked")
        elif what == "end":
            self.ctx.finish()
        elif what == "poll":
            assert self.newest is not None
            self.seen.append((now, f"newest {self.newest.poll()!r}"))
        self.seen.append((now, what))

    def take(self, sample: Delivery) -> None:
        self.seen.append((self.ctx.now_ns(), f"got {sample.payload.decode()}"))

    def close(self) -> int:
        self.seen.append((self.ctx.now_ns(), "closed"))
        return 0


def virtual(until_ns: int) -> Executor:
    return Executor(VirtualClock(START, until_ns))


def test_events_run_in_time_order_and_by_priority_within_an_instant() -> None:
    source = Probe("source", [(START + 2 * MS, SOURCE, "pub"), (START + 1 * MS, SOURCE, "early")])
    sink = Probe("sink", [(START + 3 * MS, WAKE, "woke"), (START + 3 * MS, WAKE, "poll")], delay_ns=MS)
    virtual(START + 10 * MS).run([sink, source])
    assert source.seen[:3] == [(START + MS, "early"), (START + 2 * MS, "pub"), (START + 2 * MS, "soon")]
    # published at 2 ms, due 1 ms later: delivered before the sink's own wake-up of that instant (SEEN < WAKE)
    assert sink.seen[:4] == [
        (START + 3 * MS, f"got {START + 2 * MS}"),
        (START + 3 * MS, "woke"),
        (START + 3 * MS, f"newest {str(START + 2 * MS).encode()!r}"),
        (START + 3 * MS, "poll"),
    ]


def test_the_newest_is_what_has_come_due_and_forget_drops_it() -> None:
    source = Probe("source", [(START + k * MS, SOURCE, "pub") for k in range(5)])
    sink = Probe("sink", [(START + 2 * MS + 1, WAKE, "poll")], delay_ns=2 * MS)
    executor = virtual(START + 2 * MS + 1)
    executor.run([source, sink])
    assert (START + 2 * MS + 1, f"newest {str(START).encode()!r}") in sink.seen  # only the first is due
    assert sink.newest is not None
    sink.newest.forget()
    assert sink.newest.poll() is None


def test_nothing_runs_after_the_end_a_node_that_finishes_is_closed_and_one_that_raises_is_named() -> None:
    late = Probe("late", [(START + 11 * MS, SOURCE, "never")])
    virtual(START + 10 * MS).run([late])
    assert late.seen == [(START, "closed")]  # closed at the end, never run (its clock never got there)
    ends = Probe("ends", [(START + MS, SOURCE, "end"), (START + 2 * MS, SOURCE, "after")])
    other = Probe("other", [(START + 3 * MS, SOURCE, "on")])
    virtual(START + 10 * MS).run([ends, other])
    assert ends.seen == [(START + MS, "closed"), (START + MS, "end")] and (START + 3 * MS, "on") in other.seen
    with pytest.raises(NodeError) as raised:
        virtual(START + 10 * MS).run([Probe("fine"), Probe("broken", [(START, SOURCE, "fail")])])
    assert raised.value.name == "broken" and isinstance(raised.value.cause, ValueError)


def test_on_the_wall_clock_timers_run_at_their_deadlines_and_samples_are_delivered_as_they_come() -> None:
    """The same nodes on the wall clock: a timer never runs before its deadline, a sample published in the
    process is delivered at once (the bus delay is the bus's own), and the run ends on stop."""
    clock = WallClock()
    t0 = clock.now_ns() + 20 * MS
    source = Probe("source", [(t0, SOURCE, "pub"), (t0 + 30 * MS, SOURCE, "pub")])
    sink = Probe("sink", [(t0 + 50 * MS, WAKE, "poll")], delay_ns=5 * MS)
    stop = threading.Event()
    threading.Timer(scaled(0.5), stop.set).start()
    started = time.monotonic()
    Executor(clock).run([source, sink], stop)
    assert time.monotonic() - started < scaled(5.0)  # it ended on stop
    pubs = [t for t, what in source.seen if what == "pub"]
    assert len(pubs) == 2 and pubs[0] >= t0 and pubs[1] >= t0 + 30 * MS  # never early
    got = [(t, what) for t, what in sink.seen if what.startswith("got")]
    assert [what for _, what in got] == [f"got {t}" for t in pubs]
    assert all(t - p < 5 * MS for (t, _), p in zip(got, pubs, strict=True))  # at once, not 5 ms later
    assert (sink.seen[-3][1], sink.seen[-2][1]) == (f"newest {str(pubs[1]).encode()!r}", "poll")


def test_a_sample_from_another_session_wakes_the_wall_clock_executor_and_reaches_the_node(router: str) -> None:
    """Zenoh's thread only hands the sample over; the node's callback runs on the executor's thread, at
    once, however far its next timer is."""
    bus = BusConfig(connect=(router,))
    with open_session(bus) as ours, open_session(bus) as theirs:
        sink = Probe("sink", [(WallClock().now_ns() + 60_000 * MS, WAKE, "far")], delay_ns=1, key="test/wake")
        stop = threading.Event()
        came: list[float] = []
        thread = threading.Thread(target=lambda: Executor(WallClock(), ZenohEdge(ours)).run([sink], stop))
        thread.start()
        try:
            pub = theirs.declare_publisher("test/wake")
            deadline = time.monotonic() + scaled(10)
            while not any(w.startswith("got") for _, w in sink.seen) and time.monotonic() < deadline:
                sent = time.monotonic()
                pub.put(b"hello")
                time.sleep(0.05)
                if any(w.startswith("got") for _, w in sink.seen):
                    came.append(time.monotonic() - sent)
        finally:
            stop.set()
            thread.join(scaled(5))
        assert not thread.is_alive()
        assert ("got hello" in [w for _, w in sink.seen]) and sink.seen[-1][1] == "closed"
        assert "far" not in [w for _, w in sink.seen]


def _up_composed(tmp_path: Path, record: Path, router: str, *args: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        hil_command(
            "up", "--clock", "sim", "--compose", "all", "--record", str(record), "--router", router, *args,
        ),
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True, cwd=tmp_path,
    )  # fmt: skip


def test_a_session_elsewhere_joining_mid_run_gets_every_sample_from_then_on_as_recorded(tmp_path: Path) -> None:
    """A composed run in virtual time publishes a key on Zenoh only while someone outside its process wants
    it: a session that subscribes mid-run receives every joint state from the first it gets on, each with
    the bytes the recorder beside the components wrote."""
    from mcap.reader import make_reader

    port = free_port()
    router = f"tcp/127.0.0.1:{port}"
    record = tmp_path / "run.mcap"
    up = _up_composed(tmp_path, record, router, "--duration", "10")
    received: list[bytes] = []
    try:
        wait_for_port(port, timeout_s=60)
        with open_session(BusConfig(connect=(router,))) as session:
            statuses: list[int] = []
            watch = session.declare_subscriber("hil/iiwa14/controller/status", lambda _: statuses.append(1))
            deadline = time.monotonic() + scaled(60)
            while len(statuses) < 20 and up.poll() is None and time.monotonic() < deadline:
                time.sleep(0.01)  # well into the run
            assert statuses, "the run never stepped"
            joints = session.declare_subscriber(
                "hil/iiwa14/state/joints", lambda s: received.append(s.payload.to_bytes())
            )
            output = up.communicate(timeout=scaled(120))[0]
            del joints, watch
    finally:
        if up.poll() is None:
            up.kill()
            up.wait()
    assert up.returncode == 0, output
    with open(record, "rb") as f:
        recorded = [m.data for _, _, m in make_reader(f).iter_messages(topics=["/hil/iiwa14/state/joints"])]
    assert len(received) > 500, len(received)  # it came in mid-run and stayed to the end
    first = recorded.index(received[0])
    assert first > 0  # it did join mid-run
    assert recorded[first : first + len(received)] == received  # every one from then on, byte for byte


def test_a_composed_component_that_fails_is_named_in_one_line(tmp_path: Path, processes: Processes) -> None:
    """Run on the executor, the recorder writes to a device that is full: the container stops with one line
    naming it."""
    if not os.path.exists("/dev/full"):
        pytest.skip("/dev/full is missing: it is what fails the recorder's writes")
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    processes.start("router", hil_command("router", "--listen", endpoint))
    wait_for_port(port)
    full = tmp_path / "full.mcap"
    full.symlink_to("/dev/full")
    container = processes.start(
        "container",
        hil_command(
            "container", "clock+trajectory+emulator+controller+recorder", "--connect", endpoint, "--clock", "sim",
            "--clock.duration", "10", "--recorder.out", str(full), "--recorder.force",
        ),
    )  # fmt: skip
    assert container.wait(scaled(120)) == 1, processes.log("container")
    errors = [ln for ln in processes.log("container").splitlines() if ln.startswith("ERROR")]
    assert len(errors) == 1 and errors[0].startswith("ERROR: component recorder: OSError: "), errors
    assert "No space left on device" in errors[0]
