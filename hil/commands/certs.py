"""`hil certs`: a CA and a certificate per identity, for mutual TLS (`hil.security`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from hil import security
from hil.errors import ConfigError

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("out", metavar="DIR", help="directory to write ca.pem and NAME.pem, NAME.key into")
    parser.add_argument(
        "--host",
        action="append",
        metavar="NAME_OR_IP",
        help="a name or address clients reach the router at, repeatable (default localhost and 127.0.0.1)",
    )
    parser.add_argument("--days", type=int, default=825, help="validity, days (default %(default)s)")
    parser.add_argument("--force", action="store_true", help="replace an existing CA and its certificates")
    parser.add_argument("--if-missing", action="store_true", help="do nothing, successfully, if DIR holds a CA already")


def run(args: argparse.Namespace) -> int:
    if not 1 <= args.days <= 36500:
        raise ConfigError("days", f"must be within [1, 36500], got {args.days}")
    hosts = args.host or ["localhost", "127.0.0.1"]
    if args.if_missing and (Path(args.out) / "ca.pem").exists():
        print(f"hil certs: {args.out} holds a CA already; nothing issued")
        return 0
    written = security.write_certificates(args.out, hosts, days=args.days, force=args.force)
    identities = len(written) // 2 - 1
    print(f"hil certs: a CA and {identities} identities in {args.out}; the router's is for {', '.join(hosts)}")
    return 0
