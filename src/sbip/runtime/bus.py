"""The Zenoh bus: one session per process, explicit endpoints, stack namespace.

Multicast scouting is off (it fails in containers and CI). In ``peer`` mode (the default)
every service listens on its own endpoint and connects to the others'; in ``client`` mode
a service listens nowhere and connects to the routers of ``[bus] router`` (``sbip
router``, ``sbip.runtime.router``), which forward between hosts (docs/deployment.md). All keys
live under one namespace, so two stacks on one Zenoh network never see each other's
traffic.

Mode, endpoints, namespace and ports come from config ``[bus]``, overridable by the
environment (``SBIP_BUS_MODE``, ``SBIP_NAMESPACE``, ``SBIP_LISTEN``, ``SBIP_CONNECT``,
comma-separated endpoints) and by CLI flags of the same names.
"""

from __future__ import annotations

import json
import os
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import zenoh

from sbip.runtime.manifest import stack_services
from sbip.runtime.security import Identity, SecurityError, secure_endpoints, session_identity

# Session modes a service may run in ("router" is sbip router's own).
MODES = ("peer", "client")


@dataclass(frozen=True)
class QoS:
    """Zenoh publication settings of one key."""

    priority: zenoh.Priority
    express: bool
    congestion: zenoh.CongestionControl


# One table for every key's QoS. Control traffic is real-time priority and express (no
# batching delay); everything blocks rather than drops, because lockstep runs and
# recordings must lose nothing. Status is droppable background traffic.
QOS_TABLE: dict[str, QoS] = {
    "robot/command": QoS(zenoh.Priority.REAL_TIME, True, zenoh.CongestionControl.BLOCK),
    "robot/state": QoS(zenoh.Priority.REAL_TIME, True, zenoh.CongestionControl.BLOCK),
    "clock": QoS(zenoh.Priority.REAL_TIME, True, zenoh.CongestionControl.BLOCK),
    "planner/plan": QoS(zenoh.Priority.INTERACTIVE_HIGH, True, zenoh.CongestionControl.BLOCK),
    "estimator/terrain": QoS(zenoh.Priority.INTERACTIVE_HIGH, True, zenoh.CongestionControl.BLOCK),
    "state/estimate": QoS(zenoh.Priority.REAL_TIME, True, zenoh.CongestionControl.BLOCK),
    "operator/cmd_vel": QoS(zenoh.Priority.INTERACTIVE_HIGH, True, zenoh.CongestionControl.BLOCK),
    "sim/truth": QoS(zenoh.Priority.DATA, False, zenoh.CongestionControl.BLOCK),
}
STATUS_QOS = QoS(zenoh.Priority.BACKGROUND, False, zenoh.CongestionControl.DROP)


def qos_for(key: str) -> QoS:
    """QoS of a key relative to the namespace (status keys share one entry)."""
    if key.endswith("/status"):
        return STATUS_QOS
    return QOS_TABLE.get(key, QoS(zenoh.Priority.DATA, False, zenoh.CongestionControl.BLOCK))


def service_endpoint(bus_cfg: dict[str, Any], service: str) -> str:
    """The loopback endpoint ``service`` listens on by default."""
    from sbip.runtime.manifest import service_manifest

    offset = service_manifest(service).port
    if offset is None:
        raise ValueError(f"{service!r} is not a stack service (its manifest has no port)")
    return f"tcp/{bus_cfg['host']}:{int(bus_cfg['base_port']) + offset}"


def _split(value: str | None) -> list[str] | None:
    if value is None:
        return None
    return [v.strip() for v in value.split(",") if v.strip()]


@dataclass(frozen=True)
class BusSettings:
    """Where one process listens and connects, and its namespace."""

    namespace: str
    listen: tuple[str, ...]
    connect: tuple[str, ...]
    mode: str = "peer"
    shared_memory: bool = True  # Zenoh's shared-memory transport ([bus] shared_memory)


def bus_settings(
    bus_cfg: dict[str, Any],
    service: str | None,
    namespace: str | None = None,
    listen: list[str] | None = None,
    connect: list[str] | None = None,
    mode: str | None = None,
) -> BusSettings:
    """Resolve mode and endpoints: explicit arguments, then environment, then config.

    Peer mode: a service listens on its own endpoint and connects to every other
    service's; a tool (``service=None``: echo, hz, replay) listens nowhere and connects to
    all. Client mode: everyone listens nowhere and connects to ``[bus] router``.
    """
    ns = namespace or os.environ.get("SBIP_NAMESPACE") or bus_cfg["namespace"]
    mode = mode or os.environ.get("SBIP_BUS_MODE") or bus_cfg["mode"]
    if mode not in MODES:
        raise ValueError(f"bad bus mode {mode!r}: use one of {', '.join(MODES)}")
    if listen is None:
        listen = _split(os.environ.get("SBIP_LISTEN"))
    if listen is None:
        own = service in stack_services() and mode == "peer"
        listen = [service_endpoint(bus_cfg, service)] if own else []
    if connect is None:
        connect = _split(os.environ.get("SBIP_CONNECT"))
    if connect is None:
        if mode == "client":
            connect = list(bus_cfg["router"])
        else:
            connect = [service_endpoint(bus_cfg, s) for s in stack_services() if s != service]
    if mode == "client" and not connect:
        raise ValueError("bus mode 'client' needs a router: set [bus] router or SBIP_CONNECT")
    if not ns or ns.startswith("/") or ns.endswith("/") or any(c in ns for c in "*$?#"):
        raise ValueError(f"bad namespace {ns!r}: use a plain key prefix such as 'sbip/robot1'")
    return BusSettings(ns, tuple(listen), tuple(connect), mode, bool(bus_cfg["shared_memory"]))


def max_message_bytes() -> int:
    """The largest payload any message type allows (schemas' ``x-max-bytes``), plus 64 KiB
    for Zenoh's framing and the key."""
    from sbip.runtime.messages import KEY_TYPES, load_schema

    types = {*KEY_TYPES.values(), "status"}
    return max(load_schema(t).max_bytes for t in types) + 64 * 1024


def zenoh_config(settings: BusSettings, identity: Identity | None = None) -> zenoh.Config:
    """Zenoh config of ``settings.mode`` with explicit endpoints, no multicast scouting.

    With an ``identity`` (a secured stack, ``sbip.runtime.security``): TLS endpoints with mutual
    authentication by the stack's CA, and the stack's access rules, deny by default.
    """
    listen, connect = list(settings.listen), list(settings.connect)
    if identity is not None:
        listen, connect = secure_endpoints(listen), secure_endpoints(connect)
    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps(settings.mode))
    cfg.insert_json5("listen/endpoints", json.dumps(listen))
    cfg.insert_json5("connect/endpoints", json.dumps(connect))
    # Peers (or a router) not up yet are retried in the background instead of failing.
    cfg.insert_json5("connect/exit_on_failure", "false")
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("scouting/gossip/enabled", "true")
    # open() returns at once instead of waiting scouting/delay (500 ms) for the peers it
    # connects to: every service waits for its peers by liveliness or by its inputs anyway.
    cfg.insert_json5("scouting/delay", "0")
    # Zenoh drops, before reassembly, any message larger than the largest one a schema
    # allows (plus framing): a 50 MB payload never reaches a callback or the recorder.
    cfg.insert_json5("transport/link/rx/max_message_size", str(max_message_bytes()))
    # On, Zenoh hands every payload over 3 kB (the plan) to local peers through a 16 MiB
    # pool in /dev/shm, outside the TLS link, mapped on the first such put (a 10 ms stall)
    # and left in /dev/shm by every run; off, a router's queue to a dead link fills with
    # plans and stalls everyone's traffic (docs/decisions.md, "Zenoh shared memory").
    cfg.insert_json5("transport/shared_memory/enabled", json.dumps(settings.shared_memory))
    if identity is not None:
        cfg.insert_json5("transport/link/tls", json.dumps(identity.tls()))
        cfg.insert_json5("access_control", json.dumps(identity.access))
    return cfg


class BusError(RuntimeError):
    """The Zenoh session cannot be opened (e.g. its listening port is taken)."""


EXIT_BUS = 6  # exit code of a service whose session could not be opened


# Every Zenoh runtime of a process on one worker thread (Zenoh reads ZENOH_RUNTIME when the
# process opens its first session).
ONE_IO_THREAD = (
    "(app: (worker_threads: 1), rx: (handover: app), tx: (handover: app), "
    "net: (handover: app), acc: (handover: app))"
)


def zenoh_io_environment(
    realtime_cfg: dict[str, Any], run_mode: str, env: Mapping[str, str]
) -> dict[str, str]:
    """``env`` for a stack's processes with Zenoh's I/O threads as ``[realtime]
    zenoh_io_<mode>`` says ("one": ZENOH_RUNTIME of one worker; "default": Zenoh's own
    pools); a ZENOH_RUNTIME already in ``env`` wins."""
    out = dict(env)
    if "ZENOH_RUNTIME" not in out and realtime_cfg[f"zenoh_io_{run_mode}"] == "one":
        out["ZENOH_RUNTIME"] = ONE_IO_THREAD
    return out


def open_session(settings: BusSettings, identity: Identity | None = None) -> zenoh.Session:
    """Open the session; BusError with a one-line reason (and the fix) if it fails."""
    try:
        return zenoh.open(zenoh_config(settings, identity))
    except zenoh.ZError as exc:
        text = str(exc)
        if "Address already in use" in text:
            busy = [ep for ep in settings.listen if ep in text] or list(settings.listen)
            port = busy[0].rsplit(":", 1)[-1] if busy else "?"
            raise BusError(
                f"port {port} ({', '.join(busy)}) is already in use, probably by another "
                "stack: start this one with --base-port N (a free block of 5 ports) or "
                "stop the other"
            ) from None
        raise BusError(f"cannot open the Zenoh session: {text.splitlines()[0][:300]}") from None


class Bus:
    """One Zenoh session of one process, with keys relative to the stack namespace.

    Example:
        >>> bus = Bus(BusSettings("test", (), ()), "tool")
        >>> bus.publish("operator/cmd_vel", payload)       # doctest: +SKIP
        >>> bus.subscribe("robot/state", lambda key, payload, t_ns: ...)  # doctest: +SKIP
    """

    def __init__(
        self, settings: BusSettings, name: str, environ: Mapping[str, str] | None = None
    ) -> None:
        self.settings = settings
        self.name = name
        # SBIP_CREDENTIALS (a secured stack) gives the session its identity; ``environ``
        # (default the process's) is where to look, e.g. the environment of a stack that
        # the launcher started.
        try:
            self.identity = session_identity(
                settings.namespace, name, (*settings.listen, *settings.connect), environ
            )
        except SecurityError as exc:
            raise BusError(str(exc)) from None
        self.session = open_session(settings, self.identity)
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._subscribers: list[zenoh.Subscriber] = []
        self._token = None
        self._lock = threading.Lock()
        self.published: dict[str, int] = {}
        self.subscribed: dict[str, int] = {}  # samples received per subscribed key

    def announce(self) -> None:
        """Declare this process's liveliness token (call after its subscriptions exist:
        peers that see the token can then rely on being heard)."""
        if self._token is None:
            self._token = self.session.liveliness().declare_token(self.key(f"alive/{self.name}"))

    def key(self, rel: str) -> str:
        """Absolute key of ``rel`` in this stack's namespace."""
        return f"{self.settings.namespace}/{rel}"

    def rel(self, key: str) -> str:
        """Key relative to the namespace."""
        prefix = self.settings.namespace + "/"
        return key[len(prefix) :] if key.startswith(prefix) else key

    def publish(self, rel: str, payload: bytes) -> None:
        """Publish ``payload`` on ``rel`` with the key's QoS from QOS_TABLE."""
        pub = self._publishers.get(rel)
        if pub is None:
            qos = qos_for(rel)
            pub = self.session.declare_publisher(
                self.key(rel),
                priority=qos.priority,
                express=qos.express,
                congestion_control=qos.congestion,
            )
            self._publishers[rel] = pub
        pub.put(payload)
        with self._lock:
            self.published[rel] = self.published.get(rel, 0) + 1

    def subscribe(self, rel: str, callback: Callable[[str, bytes, int], None]) -> None:
        """Call ``callback(rel_key, payload, receive_time_ns)`` for each sample on ``rel``.

        ``rel`` may hold wildcards (``**``). Callbacks run on Zenoh threads: keep them short.
        """

        self.subscribed.setdefault(rel, 0)

        def _on_sample(sample: zenoh.Sample) -> None:
            self.subscribed[rel] += 1
            callback(self.rel(str(sample.key_expr)), sample.payload.to_bytes(), time.time_ns())

        self._subscribers.append(self.session.declare_subscriber(self.key(rel), _on_sample))

    def alive_services(self) -> list[str]:
        """Names of the processes whose liveliness token is up in this namespace."""
        names = []
        for reply in self.session.liveliness().get(self.key("alive/*"), timeout=1.0):
            if reply.ok is not None:
                names.append(str(reply.ok.key_expr).rsplit("/", 1)[-1])
        return sorted(names)

    def wait_for_peers(self, names: list[str], timeout: float) -> bool:
        """Block until the liveliness tokens of ``names`` are visible, or ``timeout`` [s].

        A liveliness subscriber (with the tokens already up) wakes the wait on the token
        that completes the set, instead of polling with queries."""
        wanted, alive = set(names), set()
        changed = threading.Condition()

        def on_token(sample: zenoh.Sample) -> None:
            name = str(sample.key_expr).rsplit("/", 1)[-1]
            with changed:
                if sample.kind == zenoh.SampleKind.PUT:
                    alive.add(name)
                else:
                    alive.discard(name)
                changed.notify_all()

        sub = self.session.liveliness().declare_subscriber(
            self.key("alive/*"), on_token, history=True
        )
        try:
            with changed:
                return changed.wait_for(lambda: wanted <= alive, timeout)
        finally:
            sub.undeclare()

    def close(self) -> None:
        """Undeclare everything and close the session (idempotent)."""
        if self.session.is_closed():
            return
        try:
            if self._token is not None:
                self._token.undeclare()
        finally:
            self.session.close()
