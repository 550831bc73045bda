#!/opt/sbip/bin/python
"""Container health check: is this service up on the bus?

``sbip-healthcheck SLOT [the service's flags]`` exits 0 when the liveliness token of the
service in stack slot SLOT (sim, estimator, planner, wbc, recorder) is seen, 1 otherwise:
in peer mode through that service's own endpoint, in client mode (``SBIP_BUS_MODE``,
``--bus-mode``) through the routers the service connects to (``SBIP_CONNECT``, ``[bus]
router``), so healthy also means "joined through the router". It takes the same flags as
the service (unknown ones are ignored), so ``--base-port``, ``--namespace``, ``--config``
and the environment resolve the endpoints and the namespace exactly as the service did. A
service declares its token once its inputs are subscribed, so healthy means "ready to be
talked to", which is what the sim waits for before its first state.

``sbip-healthcheck router`` exits 0 when a client session to the router's endpoints
(``SBIP_CONNECT``, else ``[bus] router``) completes its (mutual TLS) handshake and sees the
router: the credentials in ``SBIP_CREDENTIALS`` are accepted by it.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

from sbip.cli.args import add_common_args, config_from_args, endpoint_list
from sbip.runtime.bus import Bus, BusError, bus_settings, service_endpoint
from sbip.runtime.launcher import backend_service
from sbip.runtime.manifest import stack_services

ROUTER = "router"


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="sbip-healthcheck", description=__doc__)
    parser.add_argument(
        "slot", choices=[*stack_services(), ROUTER], help="the service's slot in the stack"
    )
    parser.add_argument("--timeout", type=float, default=5.0, help="[s] give up after this")
    add_common_args(parser)
    args, _ = parser.parse_known_args(argv)
    cfg = config_from_args(args)
    mode = args.bus_mode or os.environ.get("SBIP_BUS_MODE") or cfg["bus"]["mode"]
    if args.slot == ROUTER or mode == "client":
        # Through the routers, as a client: the service's --connect, else the environment,
        # else [bus] router.
        mode, endpoints = "client", endpoint_list(args.connect)
    else:
        # Where the service listens: its flag, else its environment, else the stack default.
        endpoints = (
            endpoint_list(args.listen)
            or endpoint_list(os.environ.get("SBIP_LISTEN"))
            or [service_endpoint(cfg["bus"], args.slot)]
        )
    settings = bus_settings(
        cfg["bus"], None, args.namespace, listen=[], connect=endpoints, mode=mode
    )
    endpoints = list(settings.connect)
    # The "sim" slot runs the configured backend, which announces its own name.
    name = backend_service(cfg) if args.slot == "sim" else args.slot
    try:
        bus = Bus(settings, "healthcheck")
    except BusError as exc:  # a client whose routers do not answer (yet)
        print(f"{args.slot}: {exc}", file=sys.stderr)
        return 1
    try:
        deadline = time.monotonic() + args.timeout
        while True:
            if args.slot == ROUTER:
                if list(bus.session.info.routers_zid()):
                    return 0
            elif name in bus.alive_services():
                return 0
            if time.monotonic() > deadline:
                print(f"{name} not alive in {settings.namespace} via {endpoints}", file=sys.stderr)
                return 1
            time.sleep(0.2)
    finally:
        bus.close()


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
