"""`hil recover`: every complete chunk of a recording whose writer died, into a new, indexed file
(`services.recorder.segments.recover`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from services.recorder.segments import recover

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("broken", help="a recording cut short (the recorder killed, the machine lost power)")
    parser.add_argument("fixed", help="the new recording to write")
    parser.add_argument("--force", action="store_true", help="overwrite FIXED if it exists")


def run(args: argparse.Namespace) -> int:
    result = recover(Path(args.broken), Path(args.fixed), args.force)
    how = (
        "the file was complete"
        if result.stopped_by is None
        else f"stopped at an incomplete record ({result.stopped_by})"
    )
    print(f"recovered {result.messages} messages on {result.channels} channels into {args.fixed}; {how}")
    return 0
