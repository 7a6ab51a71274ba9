"""``amrd certs``: a certificate authority for the bus's mutual TLS, for a team without a PKI.

    amrd certs init DIR [--host NAME ...]       CA (ca.pem, ca.key) + the robot's certificate
    amrd certs issue DIR NAME --role ROLE       NAME.pem, NAME.key for a client (viewer|operator|admin)
    amrd certs list DIR                         every certificate: common name, role, expiry

The daemon's config then names the files (``bus.tls``) and gives each client's common name its
role (``bus.access.clients``); ``amrd sim --secure DIR`` does both from DIR. Keep ``ca.key``
off the robot once the certificates are issued.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from amrd.security import pki


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
    p = sub.add_parser("init", help="write a CA and the robot's certificate into DIR")
    p.add_argument("dir", metavar="DIR")
    p.add_argument("--host", action="append", default=[], metavar="NAME",
                   help="extra host name or IP address the robot is reached at (repeatable); localhost, "
                        "127.0.0.1, ::1 and this host's name are always included")
    p.add_argument("--force", action="store_true", help="replace an existing CA (every issued certificate stops working)")
    p = sub.add_parser("issue", help="write NAME.pem and NAME.key signed by the CA in DIR")
    p.add_argument("dir", metavar="DIR")
    p.add_argument("name", metavar="NAME", help="the client's common name (what bus.access.clients lists)")
    p.add_argument("--role", required=True, choices=list(pki.ROLES))
    p.add_argument("--days", type=int, default=pki.CERT_DAYS, help=f"validity (default {pki.CERT_DAYS} days)")
    p = sub.add_parser("list", help="print every certificate in DIR")
    p.add_argument("dir", metavar="DIR")


def run(args: argparse.Namespace) -> int:
    try:
        if args.action == "init":
            for path in pki.init_ca(args.dir, hosts=args.host, force=args.force):
                print(path)
            print(f"next: amrd certs issue {args.dir} NAME --role operator", file=sys.stderr)
        elif args.action == "issue":
            if args.days < 1:
                raise pki.PkiError(f"--days must be >= 1, got {args.days}")
            for path in pki.issue(args.dir, args.name, args.role, days=args.days):
                print(path)
            print(f"give {args.name} its role in the daemon's config: bus.access.clients: {{{args.name}: {args.role}}}",
                  file=sys.stderr)
        else:
            for pem in sorted(Path(args.dir).glob("*.pem")):
                info = pki.describe(pem)
                kind = "CA" if info.is_ca else (info.role or "robot")
                print(f"{pem.name:24s} {info.common_name:24s} {kind:9s} valid until {info.not_after:%Y-%m-%d}")
    except pki.PkiError as exc:
        print(f"amrd certs: {exc}", file=sys.stderr)
        return 1
    return 0
