"""A runaway real-time thread, as a bug in a component would make one: the process takes SCHED_FIFO at
the given priority with a small RLIMIT_RTTIME bound, as a service does (`hil.priority.grant`), then its
main thread spins without ever blocking. tests/test_priority.py checks that the kernel stops it.

    python tests/runaway.py PRIORITY RTTIME_S
"""

from __future__ import annotations

import sys

from hil.priority import grant


def main() -> None:
    granted = grant(int(sys.argv[1]), "runaway", rttime_s=float(sys.argv[2]))
    print(f"spinning at SCHED_FIFO {granted.priority}", flush=True)
    while True:
        pass


if __name__ == "__main__":
    main()
