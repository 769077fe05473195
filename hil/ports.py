"""Whether a router can listen where it is asked to, and if not, which process holds the port."""

from __future__ import annotations

import errno
import socket
from pathlib import Path

__all__ = ["holder_of", "listen_conflict"]

_STREAM_PROTOCOLS = ("tcp", "tls", "ws")
_DATAGRAM_PROTOCOLS = ("udp", "quic")
_LISTEN = "0A"
"""The state of a listening TCP socket in /proc/net/tcp."""


def _split(endpoint: str) -> tuple[str, str, int] | None:
    """(protocol, host, port) of a Zenoh endpoint such as `tcp/127.0.0.1:7447`; None if it is not one."""
    protocol, sep, address = endpoint.partition("/")
    host, sep2, port = address.split("#", 1)[0].rpartition(":")
    if not sep or not sep2 or not port.isdigit():
        return None
    return protocol, host.strip("[]"), int(port)


def listen_conflict(endpoint: str) -> str | None:
    """Why nothing can listen on `endpoint`, in a few words naming what holds it; None if something can
    (or if it cannot be told: an ephemeral port, a protocol without ports, a name that does not resolve,
    which the router itself then reports)."""
    parts = _split(endpoint)
    if parts is None or parts[2] == 0:
        return None
    protocol, host, port = parts
    if protocol in _STREAM_PROTOCOLS:
        kind = socket.SOCK_STREAM
    elif protocol in _DATAGRAM_PROTOCOLS:
        kind = socket.SOCK_DGRAM
    else:
        return None
    try:
        infos = socket.getaddrinfo(host or None, port, type=kind)
    except OSError:
        return None
    for family, socktype, proto, _, address in infos:
        with socket.socket(family, socktype, proto) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as a router binds: TIME_WAIT is no conflict
            try:
                s.bind(address)
            except OSError as exc:
                if exc.errno != errno.EADDRINUSE:
                    continue  # an address this machine does not have (say ::1): the router says so itself
                holder = holder_of(port) if kind == socket.SOCK_STREAM else None
                return f"port {port} is in use" + (f" by {holder}" if holder else "")
    return None


def holder_of(port: int) -> str | None:
    """`pid N (command line)` of the process listening on TCP `port`, as far as /proc tells (Linux; a
    process of another user is not seen)."""
    inodes = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            fields = line.split()
            if len(fields) > 9 and fields[3] == _LISTEN and int(fields[1].rsplit(":", 1)[1], 16) == port:
                inodes.add(f"socket:[{fields[9]}]")
    if not inodes:
        return None
    for proc in Path("/proc").glob("[0-9]*"):
        try:
            for fd in (proc / "fd").iterdir():
                if fd.readlink().as_posix() in inodes:
                    argv = (proc / "cmdline").read_bytes().rstrip(b"\0").split(b"\0")
                    return f"pid {proc.name} ({' '.join(a.decode(errors='replace') for a in argv)[:120]})"
        except OSError:
            continue
    return None
