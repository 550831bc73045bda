"""``sbip``: the one command line tool of the stack.

Examples:
    sbip up --robot anymal_c --kp 2000 --kd 100 --vx 0.15 --duration 10 --record run.mcap
    sbip service wbc --robot solo12          # one service (what a container runs)
    sbip topics                              # who is up, which keys carry traffic
    sbip echo robot/state -n 1               # decoded messages of one key
    sbip hz planner/plan                     # message rate of one key
    sbip pub operator/cmd_vel --vx 0.2 --once   # a velocity command to the planner
    sbip teleop                              # drive from the keyboard
    sbip info run.mcap                       # what a recording holds
    sbip kpi run.mcap --json                 # KPIs from a recording alone
    sbip up ... --foxglove 8765              # live view in Foxglove (docs/foxglove.md)
    sbip export --foxglove run.mcap out.mcap # a recording Foxglove opens
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import time
from datetime import datetime
from importlib.metadata import entry_points
from pathlib import Path

from sbip.cli.args import add_common_args, config_from_args
from sbip.config.layers import ConfigError

# "robot" runs the backend that config [backend] selects (sbip.runtime.launcher.run_backend).
BUILTIN_SERVICES = {
    "recorder": "sbip.recording.recorder:main",
    "robot": "sbip.runtime.launcher:run_backend",
}


def _load(target: str):
    module, _, func = target.partition(":")
    return getattr(importlib.import_module(module), func)


def service_targets() -> dict[str, str]:
    """Service name -> ``module:function``: the ``sbip.services`` entry points, robot
    backends by their ``sbip.backends`` name (e.g. ``mujoco``), and the built-ins."""
    backends = {ep.name: ep.value for ep in entry_points(group="sbip.backends")}
    found = {ep.name: ep.value for ep in entry_points(group="sbip.services")}
    return {**backends, **found, **BUILTIN_SERVICES}


def cmd_service(argv: list[str]) -> int:
    targets = service_targets()
    if not argv or argv[0] in ("-h", "--help"):
        print(
            "usage: sbip service NAME [flags]\n\nServices: "
            + ", ".join(sorted(targets))
            + "\nRun 'sbip service NAME --help' for a service's flags."
        )
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in targets:
        print(
            f"sbip service: unknown service {name!r}; installed: {', '.join(sorted(targets))}",
            file=sys.stderr,
        )
        return 2
    from sbip.runtime.bus import EXIT_BUS, BusError

    try:
        return int(_load(targets[name])(rest) or 0)
    except ConfigError as exc:
        print(f"sbip service {name}: {exc}", file=sys.stderr)
        return 2
    except BusError as exc:
        print(f"sbip service {name}: {exc}", file=sys.stderr)
        return EXIT_BUS
    except KeyboardInterrupt:  # stopped while starting up, before its handlers existed
        return 130


def _up_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="sbip up",
        description="Start the whole stack (sim, estimator, planner, wbc, recorder) as "
        "separate processes; stop at --duration (sim seconds) or Ctrl-C.",
        epilog="example: sbip up --robot anymal_c --kp 2000 --kd 100 --planner soft "
        "--wbc soft --vx 0.15 --duration 10 --record run.mcap",
    )
    add_common_args(p)
    p.add_argument("--record", default=None, help="MCAP output (default runs/<time>-<robot>.mcap)")
    p.add_argument("--log-dir", default=None, help="write each service's log here")
    p.add_argument("--no-kpi", action="store_true", help="do not print KPIs at the end")
    p.add_argument(
        "--quiet", action="store_true", help="no progress bar (it shows on a terminal only)"
    )
    v = p.add_argument_group("seeing the run (the sim's flags)")
    v.add_argument("--render", default=None, metavar="FILE", help="offscreen video, .gif or .mp4")
    v.add_argument(
        "--viewer", action="store_true", help="MuJoCo's interactive viewer (needs a display)"
    )
    v.add_argument(
        "--foxglove",
        nargs="?",
        type=int,
        const=-1,
        default=None,
        metavar="PORT",
        help="live view: also run the Foxglove bridge on this WebSocket port (default config "
        "[foxglove] port, 8765); docs/foxglove.md",
    )
    v.add_argument(
        "--wait-viewer",
        type=float,
        default=0.0,
        metavar="SECONDS",
        help="with --foxglove: the robot waits (at most SECONDS) until a viewer subscribes, "
        "so a lockstep run faster than real time is seen from its first state",
    )
    return p


def cmd_up(argv: list[str]) -> int:
    from sbip.runtime.launcher import forwarded_flags, run_stack

    parser = _up_parser()
    args = parser.parse_args(argv)
    try:
        cfg = config_from_args(args)
    except (ConfigError, FileNotFoundError) as exc:
        print(f"sbip up: {exc}", file=sys.stderr)
        return 2
    record = args.record or f"runs/{datetime.now():%Y%m%d-%H%M%S}-{cfg['robot']['name']}.mcap"
    Path(record).parent.mkdir(parents=True, exist_ok=True)
    sim_only = {"render", "viewer"}
    skip = {"record", "log_dir", "no_kpi", "quiet", "foxglove", "wait_viewer", *sim_only}
    flags = forwarded_flags(parser, args, skip=skip)
    sim_flags = forwarded_flags(parser, args, skip=set(vars(args)) - sim_only)
    if args.viewer and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        print(
            "sbip up: --viewer needs a display (DISPLAY and WAYLAND_DISPLAY are unset); "
            "use --render FILE.gif for a video",
            file=sys.stderr,
        )
        return 2
    if args.wait_viewer and args.foxglove is None:
        print("sbip up: --wait-viewer needs --foxglove (the viewer it waits for)", file=sys.stderr)
        return 2
    if not 0 <= args.wait_viewer < 3600:
        print(f"sbip up: --wait-viewer {args.wait_viewer:g} is not in [0, 3600) s", file=sys.stderr)
        return 2
    foxglove_port = None
    if args.foxglove is not None:
        foxglove_port = int(cfg["foxglove"]["port"]) if args.foxglove < 0 else args.foxglove
        print(
            f"sbip up: Foxglove live view on ws://{cfg['foxglove']['host']}:{foxglove_port} "
            "(layout docs/foxglove-layout.json)",
            flush=True,
        )
    log_dir = Path(args.log_dir) if args.log_dir else Path(record).with_suffix(".logs")
    print(
        f"sbip up: {cfg['robot']['name']} on {cfg['terrain']['name']} "
        f"(kp {cfg['terrain']['kp']:g}, kd {cfg['terrain']['kd']:g}), planner "
        f"{cfg['planner']['kind']}, wbc {cfg['wbc']['kind']}, {cfg['mode']}, "
        f"{cfg['duration']:g} s; recording to {record}",
        flush=True,
    )
    t0 = time.monotonic()
    code = run_stack(
        cfg,
        flags,
        record,
        log_dir=log_dir,
        sim_flags=sim_flags,
        progress=False if args.quiet else None,
        foxglove_port=foxglove_port,
        wait_viewer=args.wait_viewer,
    )
    print(
        f"sbip up: finished in {time.monotonic() - t0:.1f} s wall, exit {code}; "
        f"recording: {record}",
        flush=True,
    )
    if code == 0 and not args.no_kpi:
        try:
            from sbip.analysis.kpi_mcap import format_kpis, kpis_from_mcap

            print(format_kpis(kpis_from_mcap(record)))
        except ImportError:
            pass
    return code


def _delegate(target: str):
    def run(argv: list[str]) -> int:
        from sbip.runtime.bus import EXIT_BUS, BusError

        try:
            return int(_load(target)(argv) or 0)
        except (ConfigError, FileNotFoundError) as exc:
            print(f"sbip: {exc}", file=sys.stderr)
            return 2
        except BusError as exc:  # e.g. credentials of another stack
            print(f"sbip: {exc}", file=sys.stderr)
            return EXIT_BUS

    return run


def cmd_bench(argv: list[str]) -> int:
    benches = {
        "wbc": "sbip_wbc.bench:main",
        "mpc": "sbip_planner.bench:main",
        "bus": "sbip.bench.bus:main",
        "sim": "sbip_sim.bench:main",
        "stack": "sbip.bench.stack:main",
        "estimator": "sbip_estimator.bench:main",
        "state": "sbip_state.bench:main",
    }
    if not argv or argv[0] not in benches:
        print(
            "usage: sbip bench {" + ",".join(benches) + "} [--json] [--out FILE]", file=sys.stderr
        )
        return 2
    return _delegate(benches[argv[0]])(argv[1:])


COMMANDS = {
    "up": (cmd_up, "start the whole stack"),
    "service": (cmd_service, "run one service"),
    "topics": (
        _delegate("sbip.cli.bus_tools:cmd_topics"),
        "live services, keys with type and rate",
    ),
    "echo": (_delegate("sbip.cli.bus_tools:cmd_echo"), "print decoded messages of a key"),
    "hz": (_delegate("sbip.cli.bus_tools:cmd_hz"), "rate of a key (min/max/std of intervals)"),
    "pub": (_delegate("sbip.cli.bus_tools:cmd_pub"), "send a velocity command (operator/cmd_vel)"),
    "teleop": (_delegate("sbip.cli.teleop:run"), "drive the robot from the keyboard"),
    "info": (_delegate("sbip.recording.info:main"), "what a recording holds (like ros2 bag info)"),
    "kpi": (_delegate("sbip.analysis.kpi_mcap:main"), "KPIs of a recording"),
    "bench": (cmd_bench, "benchmarks: wbc, mpc, bus, sim, stack, estimator, state"),
    "experiment": (_delegate("sbip.experiments.paper:main"), "run a paper experiment"),
    "replay": (_delegate("sbip.recording.replay:main"), "publish a recording back onto Zenoh"),
    "regress": (_delegate("sbip.regress.offline:main"), "check a service against a recording"),
    "compare": (_delegate("sbip.analysis.compare:main"), "compare two recordings"),
    "recover": (_delegate("sbip.recording.mcap_recover:main"), "make a cut recording readable"),
    "warmup": (_delegate("sbip.runtime.warmup:main"), "compile the services' numba kernels once"),
    "certs": (
        _delegate("sbip.runtime.certs_command:main"),
        "make a stack's credentials (docs/security.md)",
    ),
    "router": (
        _delegate("sbip.runtime.router:main"),
        "a Zenoh router across hosts (docs/deployment.md)",
    ),
    "foxglove": (_delegate("sbip.foxglove.bridge:main"), "live Foxglove view of a stack"),
    "export": (_delegate("sbip.foxglove.export:main"), "a recording for Foxglove (--foxglove)"),
}


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in ("-V", "--version"):
        from sbip import __version__

        print(f"sbip {__version__} (Python {sys.version.split()[0]})")
        return 0
    if not argv or argv[0] in ("-h", "--help"):
        print(__doc__)
        print("commands:")
        for name, (_, text) in COMMANDS.items():
            print(f"  {name:<11} {text}")
        print("\n'sbip COMMAND --help' for a command's flags.")
        return 0 if argv else 2
    name = argv[0]
    if name not in COMMANDS:
        print(f"sbip: unknown command {name!r}; commands: {', '.join(COMMANDS)}", file=sys.stderr)
        return 2
    return COMMANDS[name][0](argv[1:])


if __name__ == "__main__":
    sys.exit(main())
