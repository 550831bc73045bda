"""``sbip up``: start the whole stack as separate OS processes and stop it cleanly.

Order: recorder, estimator, planner, wbc, then the robot backend, which in
lockstep waits for every other service's liveliness before its first state. The run ends
when the backend reaches ``--duration`` (or on Ctrl-C); then the controllers get SIGINT
(each publishes a last status), and the recorder stops last, after a drain delay. If any
service dies first, everything is stopped and the exit code is non-zero, naming it.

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
from dataclasses import dataclass
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any

from sbip.config import ConfigError

CONTROLLERS = ("estimator", "planner", "wbc")


def backend_targets() -> dict[str, str]:
    """Installed robot backends: name -> ``module:function`` (``sbip.backends`` group)."""
    return {ep.name: ep.value for ep in entry_points(group="sbip.backends")}


def backend_target(cfg: dict[str, Any]) -> str:
    """The ``module:function`` of the backend that ``backend.entry`` selects."""
    name = cfg.get("backend", {}).get("entry", "mujoco")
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
    return str(cfg.get("backend", {}).get("service", "sim"))


def run_backend(argv: list[str]) -> int:
    """``sbip service robot``: run the configured backend's ``main`` with ``argv``."""
    from sbip.args import add_common_args, config_from_args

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
    popen: subprocess.Popen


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


def stack_commands(cfg: dict[str, Any], flags: list[str], record: str) -> dict[str, list[str]]:
    """Every service of the stack and its command line, in start order."""
    expect = ",".join((*CONTROLLERS, backend_service(cfg)))
    cmds = {
        "recorder": service_command("recorder", [*flags, "--record", record, "--expect", expect])
    }
    for name in CONTROLLERS:
        cmds[name] = service_command(name, flags)
    # The "sim" slot runs whichever backend the config selects.
    cmds["sim"] = service_command(
        "robot", [*flags, "--wait-for", "recorder," + ",".join(CONTROLLERS)]
    )
    return cmds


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


def run_stack(
    cfg: dict[str, Any],
    flags: list[str],
    record: str,
    log_dir: Path | None = None,
    quiet: bool = False,
) -> int:
    """Run the stack until the backend exits; return 0 if every service ended cleanly."""
    cmds = stack_commands(cfg, flags, record)
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    procs: list[Proc] = []
    logs = []
    interrupted = False

    def _on_sigint(signum: int, frame: Any) -> None:
        nonlocal interrupted
        interrupted = True

    old = signal.signal(signal.SIGINT, _on_sigint)
    try:
        for name, cmd in cmds.items():
            out = None
            if log_dir is not None:
                log_dir.mkdir(parents=True, exist_ok=True)
                out = (log_dir / f"{name}.log").open("w")
                logs.append(out)
            procs.append(
                Proc(
                    name,
                    subprocess.Popen(
                        cmd,
                        env=env,
                        stdout=out,
                        stderr=subprocess.STDOUT if out else None,
                        start_new_session=True,
                    ),
                )
            )
        by_name = {p.name: p for p in procs}
        failed: list[str] = []
        while not interrupted:
            time.sleep(0.05)
            sim_code = by_name["sim"].popen.poll()
            dead = [p.name for p in procs if p.name != "sim" and p.popen.poll() is not None]
            if dead:
                failed += [f"{n} (exit {by_name[n].popen.returncode})" for n in dead]
                break
            if sim_code is not None:
                if sim_code != 0:
                    failed.append(f"sim (exit {sim_code})")
                break
        _stop([by_name[n] for n in CONTROLLERS] + [by_name["sim"]], signal.SIGINT, 10.0)
        for name in CONTROLLERS:
            code = by_name[name].popen.returncode
            if code not in (0, -signal.SIGINT) and not any(f.startswith(name) for f in failed):
                failed.append(f"{name} (exit {code})")
        time.sleep(0.5)  # let the last messages reach the recorder
        _stop([by_name["recorder"]], signal.SIGINT, 20.0)
        rec_code = by_name["recorder"].popen.returncode
        if rec_code != 0:
            failed.append(f"recorder (exit {rec_code}{': lockstep gap' if rec_code == 4 else ''})")
        if failed:
            print("sbip up: failed: " + ", ".join(failed), file=sys.stderr)
            if log_dir is not None:
                print(f"sbip up: service logs in {log_dir}", file=sys.stderr)
            return 1
        if interrupted and not quiet:
            print("sbip up: stopped by Ctrl-C", file=sys.stderr)
        return 130 if interrupted else 0
    finally:
        signal.signal(signal.SIGINT, old)
        for p in procs:
            if p.popen.poll() is None:
                p.popen.kill()
        for f in logs:
            f.close()
