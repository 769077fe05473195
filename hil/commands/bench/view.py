"""`hil bench` stage 9: the live view's cost, in whole runs with and without it, alternating."""

from __future__ import annotations

import json
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from hil.commands.bench.cluster import BenchOptions, free_endpoint, free_port, run_up
from hil.errors import HilError

__all__ = ["view_cost"]


def view_cost(work: Path, options: BenchOptions, stop: threading.Event) -> dict[str, Any]:
    """(9) The faithful controller's steps per second in whole runs (ideal profile: bound by the CPU, so
    that what the view costs shows; the recorder on the same machine), with `hil up --view` and a
    Foxglove client subscribed to every channel and reading, and without a view, in alternation; the
    median of each, and what the client got."""
    with_view: list[float] = []
    without: list[float] = []
    received: list[float] = []
    for i in range(options.view_pairs):
        for viewed in (False, True):
            stem = f"view-{i}-{'on' if viewed else 'off'}"
            record = work / f"{stem}.mcap"
            port = free_port()
            argv = [
                sys.executable, "-m", "hil", "up", "--controller", "baornn", "--profile", "ideal",
                "--duration", str(options.view_run_s),
                "--record", str(record), "--force", "--router", free_endpoint(),
                *(["--view", str(port)] if viewed else []),
            ]  # fmt: skip
            client_stop = threading.Event()
            counted: list[int] = []
            client = threading.Thread(target=_view_client, args=(port, client_stop, counted), daemon=True)
            if viewed:
                client.start()
            try:
                code = run_up(argv, work / f"{stem}.log", stop)
            finally:
                client_stop.set()
                if viewed:
                    client.join(timeout=5)
            if code != 0:
                raise HilError(f"hil up{' --view' if viewed else ''} failed with code {code} (log: {work / stem}.log)")
            rate = json.loads(record.with_suffix(".json").read_text())["iteration_rate_hz"]
            (with_view if viewed else without).append(rate)
            if viewed:
                received.append(counted[0] / options.view_run_s if counted else 0.0)
    on, off = float(np.median(with_view)), float(np.median(without))
    return {
        "steps_per_s_with_client": with_view,
        "steps_per_s_without_view": without,
        "ratio": on / off if off else None,
        "client_messages_per_s": received,
    }


def _view_client(port: int, stop: threading.Event, counted: list[int]) -> None:
    """A Foxglove client (subprotocol foxglove.sdk.v1) subscribed to every channel, counting what comes."""
    from websockets.exceptions import ConnectionClosed, InvalidHandshake
    from websockets.sync.client import connect
    from websockets.typing import Subprotocol

    deadline = time.monotonic() + 60
    while not stop.is_set():
        try:
            ws = connect(f"ws://127.0.0.1:{port}", subprotocols=[Subprotocol("foxglove.sdk.v1")], open_timeout=2)
        except (OSError, InvalidHandshake):
            if time.monotonic() > deadline:
                return
            stop.wait(0.2)  # the view is not up yet
            continue
        n = 0
        with ws:
            while not stop.is_set():
                try:
                    frame = ws.recv(timeout=0.2)
                except TimeoutError:
                    continue
                except ConnectionClosed:  # the run is over, and its view with it
                    break
                if isinstance(frame, bytes):
                    n += 1
                elif (message := json.loads(frame)).get("op") == "advertise":  # each channel as it comes
                    subs = [{"id": c["id"], "channelId": c["id"]} for c in message["channels"]]
                    ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
        counted.append(n)
        return
