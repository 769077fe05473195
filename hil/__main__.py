"""`python -m hil` and the `hil` console script: the `hil` command line (`hil.commands.cli`)."""

import os
import sys


def run() -> int:
    # One BLAS thread per process, unless the user asked for more: every service's linear algebra is on
    # 7x7 matrices, too small for OpenBLAS to share out, and the several services of a run share the
    # machine's cores. A pool of its own per process costs each about 0.1 s of CPU at start.
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    from hil.commands.cli import main  # after the line above: numpy reads it when first imported

    return main()


if __name__ == "__main__":
    sys.exit(run())
