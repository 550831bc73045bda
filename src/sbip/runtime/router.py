"""``sbip router``: a Zenoh router that joins a stack's services across hosts.

Services in ``client`` mode (``[bus] mode``, ``SBIP_BUS_MODE``) connect to a router and
nowhere else; the router forwards between them, and between routers on other hosts
(``--connect``). It is the eclipse-zenoh session in router mode, nothing of our own on the
data path. Secured as every session is (``sbip.runtime.security``): with ``SBIP_CREDENTIALS`` it
takes the ``router`` identity, speaks mutual TLS only and applies every identity's access
rules to the clients it serves; without credentials it may listen on loopback only.
See docs/deployment.md.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
from pathlib import Path

from sbip.cli.args import endpoint_list
from sbip.runtime.access_rules import ROUTER
from sbip.runtime.bus import BusError, BusSettings, open_session
from sbip.runtime.credentials import STACK_FILE
from sbip.runtime.security import CREDENTIALS_ENV, SecurityError, session_identity

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"  # Zenoh's usual router port
DEFAULT_NAMESPACE = "sbip"


def default_namespace() -> str:
    """SBIP_NAMESPACE, else the namespace the credentials were made for (a container or a
    host given only its credentials serves their stack), else the stack default."""
    if os.environ.get("SBIP_NAMESPACE"):
        return os.environ["SBIP_NAMESPACE"]
    directory = os.environ.get(CREDENTIALS_ENV)
    if directory and (Path(directory) / STACK_FILE).is_file():
        return str(json.loads((Path(directory) / STACK_FILE).read_text())["namespace"])
    return DEFAULT_NAMESPACE


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="sbip router",
        description="Run a Zenoh router for services in client mode (docs/deployment.md).",
        epilog="example: SBIP_CREDENTIALS=/etc/sbip/router sbip router --namespace sbip/robot1 "
        "--listen tcp/0.0.0.0:7447",
    )
    p.add_argument("--listen", default=DEFAULT_LISTEN, help="comma-separated endpoints")
    p.add_argument("--connect", default="", help="other routers, comma-separated endpoints")
    p.add_argument(
        "--namespace",
        default=None,
        help="the stack's namespace (its credentials must be for it); default "
        f"SBIP_NAMESPACE, else the credentials', else {DEFAULT_NAMESPACE!r}",
    )
    args = p.parse_args(argv)
    if args.namespace is None:
        args.namespace = default_namespace()
    listen, connect = endpoint_list(args.listen) or [], endpoint_list(args.connect) or []
    if not listen:
        print("sbip router: --listen needs at least one endpoint", file=sys.stderr)
        return 2
    settings = BusSettings(args.namespace, tuple(listen), tuple(connect), "router")
    try:
        identity = session_identity(args.namespace, ROUTER, [*listen, *connect])
        if identity is not None and identity.name != ROUTER:
            raise SecurityError(f"the credentials hold no '{ROUTER}' identity (sbip certs DIR)")
        session = open_session(settings, identity)
    except (SecurityError, BusError) as exc:
        print(f"sbip router: {exc}", file=sys.stderr)
        return 6
    secured = "mutual TLS, access rules" if identity is not None else "open, loopback only"
    print(
        f"sbip router: {session.info.zid()} listening on {', '.join(listen)} ({secured})",
        flush=True,
    )
    try:
        signal.sigwait([signal.SIGINT, signal.SIGTERM])
    finally:
        session.close()
    return 0
