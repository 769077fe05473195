"""`python -m hil`: the `hil` command line (`hil.commands.cli`)."""

import sys

from hil.commands.cli import main

if __name__ == "__main__":
    sys.exit(main())
