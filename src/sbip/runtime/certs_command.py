"""``sbip certs DIR``: make a stack's credentials, for hosts or containers
(docs/security.md)."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from sbip.runtime.access_rules import ROUTER
from sbip.runtime.credentials import CA_KEY, create_credentials
from sbip.runtime.manifest import Manifest, stack_manifests


def main(argv: list[str] | None = None) -> int:
    """``sbip certs DIR``: credentials for a stack (for hosts or containers)."""
    from sbip.cli.args import add_common_args, config_from_args
    from sbip.runtime.launcher import backend_service

    p = argparse.ArgumentParser(
        prog="sbip certs",
        description="Make a stack's credentials: a CA, one key and certificate per identity "
        "(mutual TLS) and the access rules generated from the manifests (docs/security.md).",
        epilog="example: sbip certs /etc/sbip/robot1 --namespace sbip/robot1 --keep-ca-key; "
        "then SBIP_CREDENTIALS=/etc/sbip/robot1 sbip up ... The stack's flags (--namespace, "
        "--config, ...) select it as for sbip up; other flags are ignored, so a container "
        "can pass its service's command line.",
    )
    p.add_argument("dir", help="output folder (created 0700, files 0600)")
    p.add_argument(
        "--identity",
        action="append",
        default=None,
        help="make only this identity (repeatable; needs the CA key of an earlier "
        "--keep-ca-key run to add to a stack)",
    )
    p.add_argument(
        "--host",
        action="append",
        default=[],
        help="a host name or address the certificates name (besides loopback)",
    )
    p.add_argument("--days", type=float, default=None, help="validity (default config)")
    p.add_argument("--keep-ca-key", action="store_true", help="keep ca.key to add identities")
    p.add_argument("--split", action="store_true", help="one sub-folder per identity")
    p.add_argument("--quiet", action="store_true", help="no summary line")
    add_common_args(p)
    args, _ = p.parse_known_args(argv)
    cfg = config_from_args(args)
    namespace = args.namespace or os.environ.get("SBIP_NAMESPACE") or cfg["bus"]["namespace"]
    manifests = stack_manifests(backend_service(cfg))
    directory = Path(args.dir)
    if args.identity and not (directory / CA_KEY).is_file():
        print(
            f"sbip certs: {directory / CA_KEY} is missing: cannot add identities", file=sys.stderr
        )
        return 2
    days = args.days if args.days is not None else float(cfg["security"]["cert_days"])
    extra = {n: Manifest(n, (), ()) for n in args.identity or [] if n not in manifests}
    if extra:
        print(
            f"sbip certs: {', '.join(extra)}: no manifest, so no rights (a hardware adapter "
            "takes the backend's identity: --identity "
            f"{backend_service(cfg)})",
            file=sys.stderr,
        )
    create_credentials(
        directory,
        namespace,
        {**manifests, **extra},
        identities=args.identity,
        hosts=args.host,
        days=days,
        keep_ca_key=args.keep_ca_key or bool(args.identity),
        split=args.split,
    )
    if not args.quiet:
        names = ", ".join(sorted(args.identity or {*manifests, ROUTER}))
        print(f"sbip certs: {directory}: namespace {namespace!r}, identities {names}")
    return 0
