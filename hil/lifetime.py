"""No process outlives the one that started it: children that stop when their launcher ends, by any signal.

A launcher (`hil up`, `hil experiment`, `hil bench`, the test fixtures) starts each child with `spawn`,
which names the launcher in the child's environment (`PARENT_ENV`). The child's entry point calls
`follow_parent`, which does two things:

- on Linux, asks the kernel for SIGTERM when the parent dies (`prctl(PR_SET_PDEATHSIG)`): the child
  stops as it does on Ctrl-C, closing its session and finalising its recording, at once, even when the
  launcher was killed with SIGKILL;
- on every system, watches its parent from a daemon thread: once the parent is gone it sends itself
  SIGTERM (where the kernel did not), and if it has still not exited `EXIT_GRACE_S` later, it exits
  without further cleanup. A child whose clean stop hangs is thus gone within seconds, never orphaned.

The kernel's signal is tied to the thread that started the child: launchers start children from a
thread that outlives them (the main thread, or a worker that waits for the child). The watcher has
no such limit, so a child is stopped either way.
"""

from __future__ import annotations

import ctypes
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Mapping, Sequence
from typing import IO, Any, Final

__all__ = ["EXIT_GRACE_S", "PARENT_ENV", "follow_parent", "launcher_ended", "spawn"]

PARENT_ENV: Final = "HIL_PARENT_PID"
"""Environment variable naming the launcher a child must not outlive."""
EXIT_GRACE_S: Final = 10.0
"""How long a child whose parent is gone has to stop cleanly before it exits without cleanup: a clean
stop takes well under a second here, a recorder finalising a long file on a busy machine longer."""
WATCH_PERIOD_S: Final = 0.2
_PR_SET_PDEATHSIG: Final = 1
_followed: list[int] = []
"""The launcher this process follows, once `follow_parent` has been given one."""


def spawn(
    argv: Sequence[str],
    *,
    stdout: int | IO[Any] | None = None,
    stderr: int | IO[Any] | None = None,
    stdin: int | IO[Any] | None = subprocess.DEVNULL,
    new_group: bool = True,
    text: bool = False,
    env: Mapping[str, str] | None = None,
) -> subprocess.Popen[Any]:
    """Start `argv` as a child that ends when this process does (see the module's docstring); in a new
    session and process group by default, so that a signal to the group reaches it and its own
    children, and a terminal's signals reach only the launcher."""
    child_env = dict(os.environ if env is None else env)
    child_env[PARENT_ENV] = str(os.getpid())
    return subprocess.Popen(
        list(argv),
        stdin=stdin,
        stdout=stdout,
        stderr=stderr,
        start_new_session=new_group,
        text=text,
        env=child_env,
    )


def follow_parent(parent: str | None) -> None:
    """At a child's entry point: stop when the launcher whose pid `parent` names ends (None or empty:
    started by hand, nothing to follow). Exits at once if that launcher is already gone."""
    if not parent:
        return
    try:
        pid = int(parent)
    except ValueError:
        print(f"ERROR: {PARENT_ENV} must be a process id, got {parent!r}", file=sys.stderr)
        raise SystemExit(2) from None
    _followed[:] = [pid]
    _ask_kernel_for_sigterm()
    if os.getppid() != pid:  # gone before the request was made: nothing would signal this process
        print(f"hil: the process that started this one (pid {pid}) has ended; not starting", file=sys.stderr)
        raise SystemExit(1)
    threading.Thread(target=_watch, args=(pid,), name="parent-watch", daemon=True).start()


def launcher_ended() -> bool:
    """Whether the launcher this process follows has ended (False for one started by hand): what it
    would still report has no one to read it."""
    return bool(_followed) and os.getppid() != _followed[0]


def _ask_kernel_for_sigterm() -> None:
    if not sys.platform.startswith("linux"):
        return
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
    except (OSError, AttributeError):
        pass  # the watcher still stops this process


def _watch(parent: int) -> None:
    while os.getppid() == parent:
        time.sleep(WATCH_PERIOD_S)
    os.kill(os.getpid(), signal.SIGTERM)  # a second one, after the kernel's, changes nothing
    time.sleep(EXIT_GRACE_S)
    sys.stderr.write(f"hil: still running {EXIT_GRACE_S:g} s after its launcher ended; exiting now\n")
    sys.stderr.flush()
    os._exit(1)
