"""The stack's sections, set by ``config/stack.toml``: time mode's rates, latencies and
timeouts, process discipline, supervision, the robot backend, the bus, security, the
operator's command and the limits of a fall detected from the state."""

from __future__ import annotations

from typing import Annotated, Literal

from msgspec import Meta

from sbip.config.schema_types import Fraction, NonNeg, NonNegInt, Pos, Section, doc


class Rates(Section, kw_only=True):
    """Tick rates; physics_hz is a multiple of control_hz, control_hz of mpc_hz."""

    physics_hz: Annotated[Pos, doc("[Hz] MuJoCo step")]
    control_hz: Annotated[Pos, doc("[Hz] f_WBC: state publication, WBC, estimator")]
    mpc_hz: Annotated[Pos, doc("[Hz] f_MPC: planner")]


class Latency(Section, kw_only=True):
    """Lockstep: a consumer uses the latest producer output whose stamp is at least this old."""

    plan: Annotated[NonNeg, doc("[s] planner/plan as read by the WBC and the estimator")]
    terrain: Annotated[NonNeg, doc("[s] estimator/terrain as read by the WBC and the planner")]
    state: Annotated[
        NonNeg, doc("[s] state/estimate as read by the controllers with state.source = estimate")
    ]


class Timeouts(Section, kw_only=True):
    command: Annotated[Pos, doc("[s] a command older than this sends the sim to joint damping")]
    lockstep_wait: Annotated[Pos, doc("[s wall] longest wait for an input in lockstep")]
    startup: Annotated[
        Pos, doc("[s wall] longest wait of the robot for the services' liveliness (--wait-for)")
    ]
    startup_lockstep: Annotated[
        Pos, doc("[s wall] the same in lockstep, where nothing moves meanwhile")
    ]


ZenohIo = Literal["one", "default"]


class Realtime(Section, kw_only=True):
    """Process discipline (src/sbip/runtime/realtime.py)."""

    rt: Annotated[bool, doc("--rt: pin CPUs and ask for SCHED_FIFO")]
    gc_every_ticks: Annotated[
        NonNegInt, doc("collect the youngest GC generation every this many ticks (0: never)")
    ]
    gc_idle_budget: Annotated[
        NonNeg, doc("[s] least idle time before the next deadline a collection may use")
    ]
    priority: Annotated[dict[str, int], doc("SCHED_FIFO priority per service with --rt")]
    cpus: Annotated[dict[str, list[int]], doc("CPU set per service with --rt")]
    zenoh_io_lockstep: Annotated[
        ZenohIo, doc("Zenoh's I/O threads in lockstep: one (one worker) | default (its pools)")
    ]
    zenoh_io_realtime: Annotated[
        ZenohIo, doc("Zenoh's I/O threads in realtime: one (one worker) | default (its pools)")
    ]


StartMethod = Literal["forkserver", "spawn"]


class Supervision(Section, kw_only=True):
    recorder_restarts: Annotated[
        NonNegInt, doc("a dead recorder is restarted into the next segment this many times")
    ]
    start: Annotated[
        StartMethod,
        doc(
            "how sbip up starts its services: forkserver (forks of one interpreter that "
            "loaded every service's imports and kernels once) | spawn (a fresh interpreter each)"
        ),
    ]


class Backend(Section, kw_only=True):
    """The robot behind robot/state, robot/command (docs/hardware.md)."""

    entry: Annotated[str, doc("an 'sbip.backends' entry point: mujoco = the emulator")]
    service: Annotated[str, doc("the name it announces: alive/<service>, <service>/status")]
    base_measured: Annotated[
        bool,
        doc(
            "it measures the base pose and twist (robot/state q[0:7], v[0:6]: motion capture);"
            " false: those fields are placeholders and state.source must be estimate"
        ),
    ] = True


class Bus(Section, kw_only=True):
    namespace: Annotated[str, doc("key prefix of every message of the stack")]
    mode: Annotated[
        Literal["peer", "client"],
        doc("peer: the services' own mesh | client: through the routers (sbip router)"),
    ]
    router: Annotated[
        list[str], doc('client mode: router endpoints, e.g. ["tcp/192.168.1.10:7447"]')
    ]
    host: Annotated[str, doc("address the services listen on")]
    base_port: Annotated[
        Annotated[int, Meta(ge=1, le=65535)],
        doc("each service listens on base_port + its index (services/*/manifest.toml order)"),
    ]
    shared_memory: Annotated[
        bool, doc("Zenoh's shared-memory transport (large payloads between local peers)")
    ]


class Security(Section, kw_only=True):
    """docs/security.md."""

    enabled: Annotated[bool, doc("sbip up: per-run credentials, mutual TLS, access rules")]
    cert_days: Annotated[Pos, doc("validity of the certificates sbip up and sbip certs make")]


class Command(Section, kw_only=True):
    """Operator velocity reference (heading frame)."""

    vx: Annotated[float, doc("[m/s]")]
    vy: Annotated[float, doc("[m/s]")]
    yaw_rate: Annotated[float, doc("[rad/s]")]
    start_time: Annotated[float, doc("[s] stand still before walking")]
    ramp_step: Annotated[float, doc("[m/s] Table IV: add ramp_step every ramp_period")]
    ramp_period: Annotated[Pos, doc("[s]")]


class Falls(Section):
    """Falls from robot/state alone (src/sbip/analysis/falls.py): sbip kpi without sim/truth."""

    height_fraction: Annotated[
        Fraction, doc("fallen: base height below this x (h - m g / (2 kp)) above the ground")
    ]
    leg_fraction: Annotated[Fraction, doc("fallen: base below this x h above its lowest feet")]
    roll_max_deg: Annotated[Pos, doc("[deg] tip-over roll of the standing pose (robot file)")]
    pitch_max_deg: Annotated[Pos, doc("[deg] tip-over pitch of the standing pose (robot file)")]
