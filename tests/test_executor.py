"""The virtual-time executor (`hil.executor`) on its own: events in time order, ranks within an instant,
deliveries the bus delay after publication, the newest sample taken when asked, `soon`, and a node that
raises named; then composed runs whose samples a session in another process receives."""

from __future__ import annotations

import os
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from hil.bus import BusConfig, open_session
from hil.executor import Context, Delivery, Newest, NodeError, Rank, VirtualExecutor
from tests.conftest import Processes, free_port, hil_command, scaled, wait_for_port

MS = 1_000_000
START = 10**18


@dataclass
class Probe:
    """A node that does what it is told at the times it is told, and notes what happens to it."""

    name: str
    plan: list[tuple[int, Rank, str]] = field(default_factory=list)
    """(time, rank, what): `pub` publishes on `k`, `fail` raises, anything else is noted."""
    seen: list[tuple[int, str]] = field(default_factory=list)
    delay_ns: int = 0
    newest: Newest | None = None

    def start(self, ctx: Context) -> None:
        self.ctx = ctx
        self.pub = ctx.publisher("k")
        if self.delay_ns:
            ctx.subscribe("k", self.take, self.delay_ns, Rank.SEEN)
            self.newest = ctx.newest("k", self.delay_ns)
        for t, rank, what in self.plan:
            ctx.at(t, lambda what=what: self.do(what), rank)

    def do(self, what: str) -> None:
        now = self.ctx.now_ns()
        if what == "pub":
            self.pub.put_raw(str(now).encode())
            self.ctx.soon(lambda: self.seen.append((self.ctx.now_ns(), "soon")))
        elif what == "fail":
            raise ValueError("as asked")
        elif what == "poll":
            assert self.newest is not None
            self.seen.append((now, f"newest {self.newest.poll()!r}"))
        self.seen.append((now, what))

    def take(self, sample: Delivery) -> None:
        self.seen.append((self.ctx.now_ns(), f"got {sample.payload.decode()}"))

    def close(self) -> int:
        return 0


def test_events_run_in_time_order_and_by_rank_within_an_instant() -> None:
    source = Probe("source", [(START + 2 * MS, Rank.SOURCE, "pub"), (START + 1 * MS, Rank.SOURCE, "early")])
    sink = Probe("sink", [(START + 3 * MS, Rank.WAKE, "woke"), (START + 3 * MS, Rank.WAKE, "poll")], delay_ns=MS)
    VirtualExecutor(START, START + 10 * MS).run([sink, source])
    assert source.seen == [(START + MS, "early"), (START + 2 * MS, "pub"), (START + 2 * MS, "soon")]
    # published at 2 ms, due 1 ms later: delivered before the sink's own wake-up of that instant (SEEN < WAKE)
    assert sink.seen == [
        (START + 3 * MS, f"got {START + 2 * MS}"),
        (START + 3 * MS, "woke"),
        (START + 3 * MS, f"newest {str(START + 2 * MS).encode()!r}"),
        (START + 3 * MS, "poll"),
    ]


def test_the_newest_is_what_has_come_due_and_forget_drops_it() -> None:
    source = Probe("source", [(START + k * MS, Rank.SOURCE, "pub") for k in range(5)])
    sink = Probe("sink", [(START + 2 * MS + 1, Rank.WAKE, "poll")], delay_ns=2 * MS)
    executor = VirtualExecutor(START, START + 2 * MS + 1)
    executor.run([source, sink])
    assert (START + 2 * MS + 1, f"newest {str(START).encode()!r}") in sink.seen  # only the first is due
    assert sink.newest is not None
    sink.newest.forget()
    assert sink.newest.poll() is None


def test_nothing_runs_after_the_end_and_a_node_that_raises_is_named() -> None:
    late = Probe("late", [(START + 11 * MS, Rank.SOURCE, "never")])
    VirtualExecutor(START, START + 10 * MS).run([late])
    assert late.seen == []
    with pytest.raises(NodeError) as raised:
        VirtualExecutor(START, START + 10 * MS).run([Probe("fine"), Probe("broken", [(START, Rank.SOURCE, "fail")])])
    assert raised.value.name == "broken" and isinstance(raised.value.cause, ValueError)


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
