"""``sbip foxglove``: a live Foxglove view of a stack (a bridge process on the bus).

Subscribes to every key of the stack's namespace (identity ``foxglove``: reads
everything, publishes nothing; ``src/sbip/manifests/foxglove.toml``) and serves the scene
of ``sbip.foxglove.scene`` on a Foxglove WebSocket server (foxglove-sdk, subprotocol
``foxglove.sdk.v1``). The server's clock (``Time`` capability) is robot time, and so is
every message's log time. Open it in Foxglove: Open connection > Foxglove WebSocket >
``ws://127.0.0.1:PORT``, then import ``docs/foxglove-layout.json``.

The bridge is not on the control path: Zenoh's callback only queues (past
``foxglove.queue_limit`` waiting messages it drops and counts), a worker thread decodes
and builds the scene, and only what a viewer subscribed to is built. ``sbip up
--foxglove`` starts it before the robot (which waits for its liveliness, like the
recorder's) and stops it at the end; a bridge that dies is reported but ends nothing.
"""

from __future__ import annotations

import argparse
import logging
import os
import queue
import signal
import sys
import threading
from typing import Any

from sbip.runtime.security import SECURITY_ENV

log = logging.getLogger("sbip.foxglove")
NAME = "foxglove"
STATIC_TOPICS = ("/scene/robot", "/scene/terrain")


def check_host(host: str) -> str | None:
    """Why the WebSocket may not listen on ``host`` (None: it may). It has no client
    authentication, so beyond loopback only when ``SBIP_SECURITY=off`` says so."""
    import ipaddress

    if host == "localhost":
        return None
    try:
        if ipaddress.ip_address(host).is_loopback:
            return None
    except ValueError:
        pass
    if os.environ.get(SECURITY_ENV, "").lower() == "off":
        return None
    return (
        f"--host {host}: the Foxglove WebSocket has no client authentication; serve it on "
        f"loopback and tunnel it (ssh -L PORT:127.0.0.1:PORT robot), or set {SECURITY_ENV}=off"
    )


class Bridge:
    """The bus side and the WebSocket side of the bridge (see the module docstring)."""

    def __init__(self, cfg: dict[str, Any], bus: Any, port: int, host: str) -> None:
        import foxglove
        from foxglove.websocket import Capability

        from sbip.foxglove.io import FoxgloveChannels, load_link_visuals
        from sbip.foxglove.scene import SceneBuilder
        from sbip.model.robot_model import build_robot_model
        from sbip.runtime.manifest import stack_services

        robot_model = build_robot_model(cfg["robot"])
        self.builder = SceneBuilder(cfg, robot_model.model, load_link_visuals(robot_model))
        self.bus = bus
        self.inbox: queue.Queue = queue.Queue(maxsize=int(cfg["foxglove"]["queue_limit"]))
        self.dropped = 0
        self.rejected = 0
        self.robot_ns = 0  # latest robot time seen [ns]
        self.stop = threading.Event()
        self.viewer = threading.Event()  # a viewer subscribed to something
        self._resend_static = threading.Event()
        self.context = foxglove.Context()
        self.channels = FoxgloveChannels(self.context)
        self.channels.declare_stack(list(stack_services()))
        self.server = foxglove.start_server(
            name=f"sbip {bus.settings.namespace}",
            host=host,
            port=port,
            capabilities=[Capability.Time],
            server_listener=self,
            context=self.context,
        )

    # ServerListener: a new viewer of the static scene gets it again.
    def on_subscribe(self, client: Any, channel: Any) -> None:
        self.viewer.set()
        if channel.topic in STATIC_TOPICS:
            self._resend_static.set()

    def on_unsubscribe(self, client: Any, channel: Any) -> None:
        pass

    def on_sample(self, key: str, payload: bytes, t_recv: int) -> None:
        """Zenoh's callback: queue, never block."""
        try:
            self.inbox.put_nowait((key, payload))
        except queue.Full:
            self.dropped += 1

    def handle(self, key: str, payload: bytes) -> None:
        """Decode one message and log what the viewers want of its scene."""
        from sbip.runtime.messages import MessageError, decode_any

        if key.startswith("alive/"):
            return
        try:
            msg = decode_any(key, payload)
        except MessageError:
            self.rejected += 1
            return
        if key.endswith("/status"):
            log_time = self.robot_ns  # wall-stamped: placed at the robot time it came
        else:
            log_time = msg["header"]["stamp"]
            if log_time > self.robot_ns and key == "robot/state":
                self.robot_ns = log_time
                self.server.broadcast_time(log_time)
        for out in self.builder.on_message(key, msg, log_time, self.channels.wanted):
            self.channels.log(out)

    def run(self) -> None:
        """Work the queue until ``stop``, then what is still queued (the run's end)."""
        while True:
            if self._resend_static.is_set():
                self._resend_static.clear()
                for out in self.builder.static_outputs(self.robot_ns):
                    self.channels.log(out)
            try:
                key, payload = self.inbox.get(timeout=0.1)
            except queue.Empty:
                if self.stop.is_set():
                    return
                continue
            self.handle(key, payload)

    def close(self) -> None:
        self.server.stop()


def wait_for_viewer(bridge: Bridge, timeout: float, settle: float) -> bool:
    """Block until a viewer subscribes (plus ``settle`` for the rest of its burst of
    subscriptions) or ``timeout`` [s wall] passes; say which."""
    import time

    if bridge.viewer.wait(timeout):
        time.sleep(settle)
        print("sbip foxglove: a viewer subscribed; the robot may start", flush=True)
        return True
    print(f"sbip foxglove: no viewer in {timeout:g} s; the robot starts anyway", flush=True)
    return False


def build_parser() -> argparse.ArgumentParser:
    from sbip.cli.args import add_common_args

    p = argparse.ArgumentParser(
        prog="sbip foxglove",
        description="Live Foxglove view of a running stack: 3D scene (robot, terrain, contact "
        "forces, plan, estimated plane) and every message as JSON, on a Foxglove WebSocket "
        "server, in robot time.",
        epilog="example: sbip foxglove --port 8765, then in Foxglove: Open connection > Foxglove "
        "WebSocket > ws://127.0.0.1:8765 and import docs/foxglove-layout.json. On a secured "
        "stack: SBIP_CREDENTIALS=runs/<run>.logs/credentials sbip foxglove",
    )
    p.add_argument(
        "--port",
        type=int,
        default=None,
        help="WebSocket port (default config [foxglove] port; 0: any free port, printed)",
    )
    p.add_argument("--host", default=None, help="WebSocket address (default config: loopback)")
    p.add_argument(
        "--wait-viewer",
        type=float,
        default=0.0,
        metavar="SECONDS",
        help="hold a robot that waits for this bridge (sbip up) until a viewer subscribes, "
        "at most SECONDS; then it starts anyway (default 0: no wait)",
    )
    add_common_args(p)
    return p


def main(argv: list[str] | None = None) -> int:
    """Run the bridge until SIGINT/SIGTERM."""
    from sbip.cli.args import config_from_args, endpoint_list
    from sbip.runtime.bus import Bus, BusError, bus_settings
    from sbip.runtime.node import setup_logging

    args = build_parser().parse_args(argv)
    setup_logging(args.verbose)
    stop = threading.Event()  # before the slow start-up: a stop then is clean too
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    cfg = config_from_args(args)
    port = int(cfg["foxglove"]["port"] if args.port is None else args.port)
    host = str(cfg["foxglove"]["host"] if args.host is None else args.host)
    reason = check_host(host)
    if reason:
        print(f"sbip foxglove: {reason}", file=sys.stderr)
        return 2
    if not 0 <= port <= 65535:
        print(f"sbip foxglove: --port {port} is not a port", file=sys.stderr)
        return 2
    settings = bus_settings(
        cfg["bus"], None, args.namespace, endpoint_list(args.listen), endpoint_list(args.connect)
    )
    try:
        bus = Bus(settings, NAME)
    except BusError as exc:
        from sbip.runtime.bus import EXIT_BUS

        print(f"sbip foxglove: {exc}", file=sys.stderr)
        return EXIT_BUS
    try:
        bridge = Bridge(cfg, bus, port, host)
    except RuntimeError as exc:  # the SDK's error for a port in use
        bus.close()
        print(f"sbip foxglove: cannot serve on {host}:{port}: {exc}", file=sys.stderr)
        return 2
    bridge.stop = stop
    bus.subscribe("**", bridge.on_sample)
    print(
        f"sbip foxglove: ws://{host}:{bridge.server.port} serving {settings.namespace}/** "
        "(Foxglove: Open connection > Foxglove WebSocket; layout docs/foxglove-layout.json)",
        flush=True,
    )
    if args.wait_viewer > 0:
        wait_for_viewer(bridge, args.wait_viewer, float(cfg["foxglove"]["viewer_settle_s"]))
    bus.announce()  # after the subscription: a robot that waits for us loses nothing
    try:
        bridge.run()
    finally:
        bridge.close()
        bus.close()
    sent = sum(bridge.channels.counts.values())
    print(
        f"sbip foxglove: {sent} messages sent on {len(bridge.channels.counts)} topics, "
        f"{bridge.dropped} dropped (queue full), {bridge.rejected} invalid",
        flush=True,
    )
    return 0
