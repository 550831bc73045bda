"""``sbip up``: start the whole stack as separate OS processes and stop it cleanly.

Order: recorder, estimator, planner, wbc, then the robot backend, which in
lockstep waits for every other service's liveliness before its first state. The run ends
when the backend reaches ``--duration`` (or on Ctrl-C); then the controllers get SIGINT
(each publishes a last status), and the recorder stops last, after a drain delay. If any
service dies first, everything is stopped and the exit code is non-zero, naming it.

Each service is a fork of one server that loaded the run's imports and kernels once
(``sbip.runtime.forkserver``), or with ``[supervision] start = "spawn"`` (and always under
a ``wrap``) a fresh interpreter; both run the same ``sbip service`` command line.

The backend is ``sbip service robot``: config ``backend.entry`` names an entry point of
the ``sbip.backends`` group (``mujoco`` is the emulator, a hardware adapter is another),
and ``backend.service`` is the name it announces (see docs/hardware.md).
"""

from __future__ import annotations

import argparse
import importlib
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any

from sbip.config.layers import ConfigError, startup_timeout
from sbip.recording.segments import missed_messages, recording_gaps, segment_path
from sbip.runtime.forkserver import (
    ForkedProcess,
    fork_available,
    fork_service,
    sbip_argv,
    start_server,
)
from sbip.runtime.manifest import services_with_role

FOXGLOVE = "foxglove"  # the optional live-view bridge: not on the control path


def controllers(cfg: dict[str, Any]) -> tuple[str, ...]:
    """The controller-side services of a run (their manifests' role), in port order:
    started after the recorder, before the backend. The state estimator (role ``state``)
    comes first when the controllers take their base state from it
    (``state.source = "estimate"``) or it is asked for (``state.run``, ``--with-state``)."""
    wanted = cfg["state"]["source"] == "estimate" or bool(cfg["state"]["run"])
    state = services_with_role("state") if wanted else ()
    return (*state, *services_with_role("controller"))


def backend_targets() -> dict[str, str]:
    """Installed robot backends: name -> ``module:function`` (``sbip.backends`` group)."""
    return {ep.name: ep.value for ep in entry_points(group="sbip.backends")}


def backend_target(cfg: dict[str, Any]) -> str:
    """The ``module:function`` of the backend that ``backend.entry`` selects."""
    name = cfg["backend"]["entry"]
    targets = backend_targets()
    if name not in targets:
        raise ConfigError(
            f"backend.entry = {name!r} is not installed; installed backends: "
            f"{', '.join(sorted(targets)) or 'none'} (a backend package declares an "
            "entry point in the 'sbip.backends' group)"
        )
    return targets[name]


def backend_service(cfg: dict[str, Any]) -> str:
    """The service name the configured backend announces (liveliness, status key)."""
    return str(cfg["backend"]["service"])


def run_backend(argv: list[str]) -> int:
    """``sbip service robot``: run the configured backend's ``main`` with ``argv``."""
    from sbip.cli.args import add_common_args, config_from_args

    # Only the flags that select the config are read here; the backend parses them all
    # (and its own, such as --wait-for and --help).
    parser = argparse.ArgumentParser(add_help=False)
    add_common_args(parser)
    args, _ = parser.parse_known_args(argv)
    module, _, func = backend_target(config_from_args(args)).partition(":")
    return int(getattr(importlib.import_module(module), func)(argv) or 0)


@dataclass
class Proc:
    name: str
    popen: subprocess.Popen | ForkedProcess


def forwarded_flags(
    parser: argparse.ArgumentParser, args: argparse.Namespace, skip: set[str]
) -> list[str]:
    """Re-create the command-line flags that were set, for the child processes."""
    out: list[str] = []
    for action in parser._actions:  # argparse keeps no public list of actions
        if not action.option_strings or action.dest in skip or action.dest == "help":
            continue
        value = getattr(args, action.dest, None)
        if value is None or value is False:
            continue
        flag = (
            action.option_strings[-1]
            if action.option_strings[-1].startswith("--")
            else action.option_strings[0]
        )
        if value is True:
            out.append(flag)
        else:
            out += [flag, str(value)]
    return out


def service_command(name: str, flags: list[str]) -> list[str]:
    """The command that runs one service (what a container runs too)."""
    return [sys.executable, "-m", "sbip", "service", name, *flags]


def recorder_command(
    flags: list[str], record: str, cfg: dict[str, Any], standby: bool = False
) -> list[str]:
    """The recorder's command line; ``standby``: the warm spare that takes over the next
    segment (told which on its stdin) when the recorder dies."""
    expect = ",".join((*controllers(cfg), backend_service(cfg)))
    extra = ["--standby"] if standby else []
    return service_command("recorder", [*flags, "--record", record, "--expect", expect, *extra])


def stack_commands(
    cfg: dict[str, Any],
    flags: list[str],
    record: str,
    sim_flags: list[str] | None = None,
    foxglove_port: int | None = None,
    wait_viewer: float = 0.0,
) -> dict[str, list[str]]:
    """Every service of the stack and its command line, in start order; ``sim_flags`` go
    to the backend only (``--render FILE``, ``--viewer``); with ``foxglove_port`` also the
    Foxglove bridge (``sbip foxglove``), which the robot waits for like the others so a
    viewer sees the run from its first state; ``wait_viewer`` [s] holds the robot until a
    viewer subscribes to it (the bridge announces itself only then)."""
    cmds = {"recorder": recorder_command(flags, record, cfg)}
    for name in controllers(cfg):
        cmds[name] = service_command(name, flags)
    wait = ["recorder", *controllers(cfg)]
    if foxglove_port is not None:
        cmds[FOXGLOVE] = [
            sys.executable,
            "-m",
            "sbip",
            "foxglove",
            "--port",
            str(foxglove_port),
            *(["--wait-viewer", f"{wait_viewer:g}"] if wait_viewer > 0 else []),
            *flags,
        ]
        wait.append(FOXGLOVE)
    # The "sim" slot runs whichever backend the config selects; the bridge's wait for a
    # viewer adds to its wait for the services' liveliness.
    wait_flags = ["--wait-for", ",".join(wait)]
    if wait_viewer > 0:
        wait_flags += ["--wait-timeout", f"{startup_timeout(cfg) + wait_viewer:g}"]
    cmds["sim"] = service_command("robot", [*flags, *(sim_flags or []), *wait_flags])
    return cmds


def uses_forkserver(cfg: dict[str, Any]) -> bool:
    """Whether this run's services start as forks of the preloaded server."""
    return cfg["supervision"]["start"] == "forkserver" and fork_available()


def preload_modules(cfg: dict[str, Any], cmds: dict[str, list[str]]) -> list[str]:
    """The modules of the run's ``sbip service`` commands (the backend's for ``robot``):
    what the fork server imports before :mod:`sbip.runtime.preload`."""
    from sbip.cli.main import service_targets

    targets = service_targets()
    modules = []
    for cmd in cmds.values():
        argv = sbip_argv(cmd) or []
        if argv[:1] == ["service"] and len(argv) > 1:
            target = backend_target(cfg) if argv[1] == "robot" else targets.get(argv[1], "")
            if target:
                modules.append(target.partition(":")[0])
    return modules


def _stop(procs: list[Proc], sig: int, timeout: float) -> None:
    for p in procs:
        if p.popen.poll() is None:
            p.popen.send_signal(sig)
    deadline = time.monotonic() + timeout
    for p in procs:
        left = max(0.0, deadline - time.monotonic())
        try:
            p.popen.wait(timeout=left)
        except subprocess.TimeoutExpired:
            p.popen.kill()
            p.popen.wait()


def _last_line(log_dir: Path | None, name: str) -> str:
    """The last line a service wrote to its log (its one-line reason, if it gave one)."""
    if log_dir is None or not (log_dir / f"{name}.log").is_file():
        return ""
    lines = [ln for ln in (log_dir / f"{name}.log").read_text().splitlines() if ln.strip()]
    return lines[-1].strip()[:300] if lines else ""


@dataclass
class _StackRun:
    """One supervised run of the stack: its processes and what ``run_stack``'s steps
    found (deaths, recording segments, Ctrl-C)."""

    cfg: dict[str, Any]
    flags: list[str]
    record: str
    log_dir: Path | None
    wrap: Callable[[str, list[str]], list[str]] | None
    env: dict[str, str]
    procs: list[Proc] = field(default_factory=list)
    logs: list[Any] = field(default_factory=list)
    by_name: dict[str, Proc] = field(default_factory=dict)
    failed: list[str] = field(default_factory=list)
    reported: set[str] = field(default_factory=set)
    segments: list[Path] = field(default_factory=list)
    spare: Proc | None = None  # the warm recorder that takes the next segment
    bar: Any = None
    interrupted: bool = False
    run_controllers: tuple[str, ...] = field(init=False)
    realtime: bool = field(init=False)
    max_restarts: int = field(init=False)
    forks: bool = False  # services start as forks of the preloaded server

    def __post_init__(self) -> None:
        self.run_controllers = controllers(self.cfg)
        self.realtime = self.cfg["mode"] == "realtime"
        self.max_restarts = int(self.cfg["supervision"]["recorder_restarts"])

    def on_sigint(self, signum: int, frame: Any) -> None:
        """Ctrl-C: end the supervision at its next look; the stop steps still run."""
        self.interrupted = True

    def spawn(self, name: str, cmd: list[str], log_name: str, stdin: Any = None) -> Proc:
        out = log_path = None
        if self.log_dir is not None:
            self.log_dir.mkdir(parents=True, exist_ok=True)
            log_path = self.log_dir / f"{log_name}.log"
            out = log_path.open("w")
            self.logs.append(out)
        argv = sbip_argv(cmd)
        if self.forks and argv is not None:
            try:
                piped = stdin == subprocess.PIPE
                return Proc(name, fork_service(argv, self.env, log_path, name, piped))
            except (OSError, EOFError) as exc:  # no fork server here: spawn from now on
                self.forks = False
                print(
                    f"sbip up: the fork server did not start ({exc}); spawning the services",
                    file=sys.stderr,
                    flush=True,
                )
        return Proc(
            name,
            subprocess.Popen(
                self.wrap(name, cmd) if self.wrap is not None else cmd,
                env=self.env,
                stdin=stdin,
                stdout=out,
                stderr=subprocess.STDOUT if out else None,
                start_new_session=True,
            ),
        )

    def start_spare(self, index: int) -> Proc:
        cmd = recorder_command(self.flags, self.record, self.cfg, standby=True)
        return self.spawn("recorder", cmd, f"recorder.{index}", stdin=subprocess.PIPE)

    def start(self, cmds: dict[str, list[str]], progress: bool | None) -> None:
        """Every service in start order, the progress bar, the recorder's warm spare."""
        for name, cmd in cmds.items():
            self.procs.append(self.spawn(name, cmd, name))
        if progress is not False:
            from sbip.runtime.progress import open_progress

            self.bar = open_progress(self.cfg, self.env, progress)
        self.by_name = {p.name: p for p in self.procs}
        self.segments = [Path(self.record)]
        self.spare = self.start_spare(1)

    def supervise(self) -> None:
        """Watch the services until the backend exits, a death ends the run or Ctrl-C."""
        while not self.interrupted:
            time.sleep(0.05)
            if self.bar is not None:
                self.bar.update()
            sim_code = self.by_name["sim"].popen.poll()
            rec = self.by_name["recorder"]
            if rec.popen.poll() is not None and sim_code is None:
                if not self._next_segment(rec):
                    break
            if self._controllers_died() and not self.realtime:
                break
            self._check_viewer()
            if sim_code is not None:
                if sim_code != 0:
                    reason = _last_line(self.log_dir, "sim")
                    self.failed.append(f"sim (exit {sim_code}{': ' + reason if reason else ''})")
                break

    def _next_segment(self, rec: Proc) -> bool:
        """The recorder died: its spare records the next segment (False: no restarts left)."""
        segments = self.segments
        if len(segments) > self.max_restarts:
            self.failed.append(
                f"recorder (exit {rec.popen.returncode}, {self.max_restarts} restarts)"
            )
            return False
        segment = segment_path(self.record, len(segments))
        print(
            f"sbip up: recorder died (exit {rec.popen.returncode}); recording goes on in {segment}",
            file=sys.stderr,
            flush=True,
        )
        spare = self.spare
        try:
            spare.popen.stdin.write(f"{len(segments)} {segment}\n".encode())
            spare.popen.stdin.close()
        except BrokenPipeError:  # the spare itself is gone: start a cold one
            spare = self.spare = self.start_spare(len(segments))
            spare.popen.stdin.write(f"{len(segments)} {segment}\n".encode())
            spare.popen.stdin.close()
        self.by_name["recorder"] = spare
        self.procs.append(spare)
        segments.append(segment)
        self.spare = self.start_spare(len(segments))
        return True

    def _controllers_died(self) -> bool:
        """Name each controller that died since the last look; whether any did."""
        by_name = self.by_name
        # Exit 0 is a controller ending with its run (it saw the backend leave);
        # anything else is a death.
        dead = [
            n
            for n in self.run_controllers
            if by_name[n].popen.poll() not in (None, 0) and n not in self.reported
        ]
        for name in dead:
            self.reported.add(name)
            reason = _last_line(self.log_dir, name)
            self.failed.append(f"{name} (exit {by_name[name].popen.returncode})")
            print(
                f"sbip up: {name} died (exit {by_name[name].popen.returncode})"
                + (f": {reason}" if reason else "")
                + (
                    "; the robot stays in its safe mode until the run ends" if self.realtime else ""
                ),
                file=sys.stderr,
                flush=True,
            )
        return bool(dead)

    def _check_viewer(self) -> None:
        """Name the Foxglove bridge once if it died; the run goes on without it."""
        viewer = self.by_name.get(FOXGLOVE)
        if viewer is not None and viewer.popen.poll() not in (None, 0):
            if FOXGLOVE not in self.reported:  # a viewer that dies ends nothing
                self.reported.add(FOXGLOVE)
                reason = _last_line(self.log_dir, FOXGLOVE)
                print(
                    f"sbip up: the Foxglove bridge died (exit {viewer.popen.returncode})"
                    + (f": {reason}" if reason else "")
                    + "; the run goes on",
                    file=sys.stderr,
                    flush=True,
                )

    def stop(self) -> None:
        """Controllers, backend and viewer first (SIGINT: each publishes a last status),
        the recorder after a drain delay, then the spare."""
        by_name = self.by_name
        if self.bar is not None:
            self.bar.close()
            self.bar = None
        viewers = [by_name[FOXGLOVE]] if FOXGLOVE in by_name else []
        stopped = [by_name[n] for n in self.run_controllers] + [by_name["sim"], *viewers]
        _stop(stopped, signal.SIGINT, 10.0)
        for name in self.run_controllers:
            code = by_name[name].popen.returncode
            if code not in (0, -signal.SIGINT) and name not in self.reported:
                self.failed.append(f"{name} (exit {code})")
        time.sleep(0.5)  # let the last messages reach the recorder
        _stop([by_name["recorder"]], signal.SIGINT, 20.0)
        try:
            self.spare.popen.stdin.close()  # end of input: the spare exits without recording
        except BrokenPipeError:
            pass
        _stop([self.spare], signal.SIGINT, 10.0)

    def verdict(self, quiet: bool) -> int:
        """Report the recording's gaps and every failure; the exit code of ``sbip up``."""
        failed, segments = self.failed, self.segments
        rec_code = self.by_name["recorder"].popen.returncode
        if rec_code != 0:
            failed.append(f"recorder (exit {rec_code}{': lockstep gap' if rec_code == 4 else ''})")
        if len(segments) > 1:
            gaps = recording_gaps(segments)
            print("sbip up: recording gaps: " + "; ".join(gaps), file=sys.stderr)
            failed.append(f"recorder (restarted {len(segments) - 1}x: {'; '.join(gaps)})")
        missed = missed_messages(segments[-1])
        if missed:
            # (lockstep fails the recorder on a gap above; in realtime the run stands
            # but the user is told what the file lacks)
            print("sbip up: the recording misses messages: " + "; ".join(missed), file=sys.stderr)
        if failed:
            print("sbip up: failed: " + ", ".join(failed), file=sys.stderr)
            if self.log_dir is not None:
                print(f"sbip up: service logs in {self.log_dir}", file=sys.stderr)
            return 1
        if self.interrupted and not quiet:
            print("sbip up: stopped by Ctrl-C", file=sys.stderr)
        return 130 if self.interrupted else 0

    def cleanup(self) -> None:
        """Whatever happened: no process left running, every log closed."""
        if self.bar is not None:
            self.bar.close()
        if self.spare is not None:
            self.procs.append(self.spare)
        for p in self.procs:
            if p.popen.poll() is None:
                p.popen.kill()
        for f in self.logs:
            f.close()


def run_stack(
    cfg: dict[str, Any],
    flags: list[str],
    record: str,
    log_dir: Path | None = None,
    quiet: bool = False,
    wrap: Callable[[str, list[str]], list[str]] | None = None,
    sim_flags: list[str] | None = None,
    progress: bool | None = False,
    foxglove_port: int | None = None,
    wait_viewer: float = 0.0,
) -> int:
    """Run the stack until the backend exits; return 0 if every service ended cleanly.

    ``wrap(name, command)`` gives the command line a service actually runs (e.g. under
    ``ip netns exec NS``, one network namespace per service: tests/test_multihost.py).

    Supervision: a recorder that dies is restarted into the next segment
    (``segment_path``) and the robot goes on; the gap is reported at the end and makes the
    exit code non-zero. A controller that dies is named once; in lockstep the run ends
    (the clock cannot advance without it), in realtime the backend stays up in its safe
    mode (its command watchdog) until ``--duration`` or Ctrl-C, as a robot must.

    ``progress``: a bar of robot time, real-time factor, distance and a fall
    (``sbip.runtime.progress``); None shows it on a terminal only.
    """
    cmds = stack_commands(cfg, flags, record, sim_flags, foxglove_port, wait_viewer)
    forks = uses_forkserver(cfg) and wrap is None  # a wrapped command is always spawned
    if forks:
        # First: the server preloads on its own core while this run makes its credentials.
        try:
            start_server(preload_modules(cfg, cmds))
        except OSError:
            pass  # the first fork fails the same way and spawns instead, saying why
    from sbip.runtime.bus import zenoh_io_environment
    from sbip.runtime.security import stack_environment

    # [security] enabled: this run's credentials (SBIP_CREDENTIALS) for every process.
    env = stack_environment(cfg, dict(os.environ, PYTHONUNBUFFERED="1"), log_dir, quiet)
    env = zenoh_io_environment(cfg["realtime"], cfg["mode"], env)
    run = _StackRun(cfg, flags, record, log_dir, wrap, env, forks=forks)
    old = signal.signal(signal.SIGINT, run.on_sigint)
    try:
        run.start(cmds, progress)
        run.supervise()
        run.stop()
        return run.verdict(quiet)
    finally:
        signal.signal(signal.SIGINT, old)
        run.cleanup()
