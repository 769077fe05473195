"""The view's listening socket: the WebSocket handshake for either name of Foxglove's protocol, in front of
foxglove-sdk's server.

foxglove-sdk's server negotiates only its own subprotocols (`foxglove.sdk.v1`, `foxglove.sdk.v1.1`).
Clients built on Foxglove's protocol library `@foxglove/ws-protocol`, and Lichtblick before 1.22, offer
only `foxglove.websocket.v1`: the same ops and binary frames under the name they had before the SDK.
The front reads each connection's opening request and

- passes it on as it is when it offers a name of the SDK's (the SDK picks the newest);
- hands it on offering `foxglove.sdk.v1` alone when it offers `foxglove.websocket.v1` (the SDK's v1
  advertises inline schemas, as the v1 protocol does; v1.1 does not), and answers with the name the
  client asked for (the handshake's accept key does not depend on it);
- answers HTTP 400 naming the two it takes when it offers neither.

Then it relays the bytes both ways, reading from one side only as fast as the other takes them, so a
slow client's backlog is still the SDK's to bound and drop (`--backlog`).

`handshake` and `answer` are the pure part; `Front` runs them on one thread with asyncio.
"""

from __future__ import annotations

import asyncio
import contextlib
import socket
import threading
from dataclasses import dataclass
from typing import Final

__all__ = ["ACCEPTED", "LEGACY", "Front", "Handshake", "answer", "handshake"]

SDK_SUBPROTOCOLS: Final = ("foxglove.sdk.v1", "foxglove.sdk.v1.1")
LEGACY: Final = "foxglove.websocket.v1"
ACCEPTED: Final = ("foxglove.sdk.v1", LEGACY)
"""What a client may offer, as the refusal names them."""
HEAD_LIMIT: Final = 16 * 1024
"""Most bytes of an opening request or its answer: a handshake is a few hundred."""
CHUNK: Final = 64 * 1024
UPSTREAM_BUFFER: Final = 64 * 1024
"""The kernel's receive buffer toward the SDK: what the front holds beyond what the client has not read."""
HEADER: Final = b"sec-websocket-protocol"
END: Final = b"\r\n\r\n"


@dataclass(frozen=True)
class Handshake:
    """What to do with one opening request: hand `request` to the SDK, answering with `legacy`'s name; or,
    when `request` is None, answer `refusal` and close."""

    request: bytes | None
    legacy: bool = False
    refusal: bytes = b""


def _offered(lines: list[bytes]) -> list[str]:
    names: list[str] = []
    for line in lines:
        name, sep, value = line.partition(b":")
        if sep and name.strip().lower() == HEADER:
            names += [n.strip() for n in value.decode("latin-1").split(",") if n.strip()]
    return names


def _refusal(reason: str) -> bytes:
    body = f"{reason}: offer the WebSocket subprotocol {ACCEPTED[0]} or {ACCEPTED[1]}\n".encode()
    head = (
        "HTTP/1.1 400 Bad Request\r\nContent-Type: text/plain; charset=utf-8\r\n"
        f"Content-Length: {len(body)}\r\nConnection: close\r\n\r\n"
    )
    return head.encode() + body


def handshake(head: bytes) -> Handshake:
    """The opening request `head` (up to and with its blank line), as it goes on to the SDK."""
    lines = head[: -len(END)].split(b"\r\n") if head.endswith(END) else head.split(b"\r\n")
    offered = _offered(lines[1:])
    if any(name in SDK_SUBPROTOCOLS for name in offered):
        return Handshake(head)
    if LEGACY not in offered:
        what = ", ".join(offered) if offered else "none"
        return Handshake(None, refusal=_refusal(f"no Foxglove subprotocol offered ({what})"))
    kept = [line for line in lines if line.partition(b":")[0].strip().lower() != HEADER]
    kept.append(b"Sec-WebSocket-Protocol: " + SDK_SUBPROTOCOLS[0].encode())
    return Handshake(b"\r\n".join(kept) + END, legacy=True)


def answer(head: bytes) -> bytes:
    """The SDK's answer to a request handed on for a `foxglove.websocket.v1` client, with that name."""
    lines = head[: -len(END)].split(b"\r\n")
    out = [lines[0]]
    for line in lines[1:]:
        name, _, value = line.partition(b":")
        if name.strip().lower() == HEADER and value.strip() == SDK_SUBPROTOCOLS[0].encode():
            line = name + b": " + LEGACY.encode()
        out.append(line)
    return b"\r\n".join(out) + END


async def _pipe(source: asyncio.StreamReader, sink: asyncio.StreamWriter) -> None:
    while data := await source.read(CHUNK):
        sink.write(data)
        await sink.drain()  # the other side's pace: nothing piles up here


class Front:
    """The view's public socket, bound at construction (a port in use fails there, before anything starts),
    serving on a thread of its own from `start` to `stop`, each connection handed to the SDK's server on
    loopback port `upstream_port`."""

    def __init__(self, host: str, port: int) -> None:
        self._sock = socket.create_server((host, port))
        self.port: int = self._sock.getsockname()[1]
        self._upstream = 0
        self._loop = asyncio.new_event_loop()
        self._stopping = asyncio.Event()  # bound to the loop at its first use, on the front's thread
        self._thread = threading.Thread(target=self._serve, name="view-front", daemon=True)
        self._connections: set[asyncio.Task[None]] = set()

    def start(self, upstream_port: int) -> None:
        self._upstream = upstream_port
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        if self._thread.is_alive():
            self._loop.call_soon_threadsafe(self._stop_serving)
            self._thread.join(timeout_s)
        else:
            self._sock.close()

    def _stop_serving(self) -> None:
        self._stopping.set()

    def _serve(self) -> None:
        asyncio.set_event_loop(self._loop)
        try:
            self._loop.run_until_complete(self._main())
        finally:
            self._loop.close()

    async def _main(self) -> None:
        server = await asyncio.start_server(self._accept, sock=self._sock, limit=HEAD_LIMIT)
        async with server:
            await self._stopping.wait()
            server.close()
            for task in list(self._connections):
                task.cancel()
            await asyncio.gather(*self._connections, return_exceptions=True)

    async def _accept(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        assert task is not None
        self._connections.add(task)
        upstream: asyncio.StreamWriter | None = None
        try:
            try:
                plan = handshake(await reader.readuntil(END))
            except (asyncio.IncompleteReadError, asyncio.LimitOverrunError, ConnectionError):
                return
            if plan.request is None:
                writer.write(plan.refusal)
                await writer.drain()
                return
            up_reader, upstream = await asyncio.open_connection("127.0.0.1", self._upstream, limit=HEAD_LIMIT)
            up_socket = upstream.get_extra_info("socket")
            if up_socket is not None:
                up_socket.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, UPSTREAM_BUFFER)
            upstream.write(plan.request)
            if plan.legacy:
                writer.write(answer(await up_reader.readuntil(END)))
            pipes = [asyncio.ensure_future(_pipe(reader, upstream)), asyncio.ensure_future(_pipe(up_reader, writer))]
            try:
                await asyncio.wait(pipes, return_when=asyncio.FIRST_COMPLETED)  # either side gone: both go
            finally:
                for pipe in pipes:
                    pipe.cancel()
                await asyncio.gather(*pipes, return_exceptions=True)
        except (ConnectionError, asyncio.IncompleteReadError, asyncio.LimitOverrunError, OSError):
            pass  # a client or the SDK that went away: that connection ends, the front goes on
        finally:
            self._connections.discard(task)
            for side in (writer, upstream):
                if side is not None:
                    side.close()
                    with contextlib.suppress(Exception):
                        await side.wait_closed()
