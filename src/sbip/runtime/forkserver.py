"""``sbip up`` starting its services by forking one preloaded interpreter.

Each service is a Python process that imports numpy, numba, Zenoh, MuJoCo or Pinocchio and
loads its numba kernels before it can announce itself: about a second of CPU each, five
processes on two cores, most of it the same work done five times (numba's own registries
alone are ~0.5 s per process). ``[supervision] start = "forkserver"`` has Python's
``multiprocessing`` fork server (a fresh interpreter started by ``sbip up``, not a fork of
it) import the run's service modules and :mod:`sbip.runtime.preload` (their kernels)
once; each service is then a fork of that server, with the imports and kernels in memory. The server holds no Zenoh session and no thread of ours, so what a child inherits
is plain memory; everything a service opens (its session, its files, its affinity) it opens
itself, in the child, exactly as a fresh process does.

A forked service runs the same ``sbip`` command line a spawned one runs (``sbip service
NAME FLAGS``), in its own session (Ctrl-C at the terminal reaches ``sbip up`` only, which
stops the services in order), with the stack's environment, its log on stdout and stderr,
its command line as ``ps`` and ``pgrep -f`` show it, and ``sbip-NAME`` as its process
name (``ps -o comm``, ``top``). multiprocessing gives each fork the caller's working
folder and ``sys.path``, and imports the caller's main script in it as ``__mp_main__``
(``sbip`` and ``python -m sbip`` are safe): a script of yours that calls ``run_stack`` keeps
its work under ``if __name__ == "__main__":``, multiprocessing's rule.
"""

from __future__ import annotations

import atexit
import multiprocessing
import multiprocessing.connection
import os
import subprocess
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import setproctitle

PRELOAD = "sbip.runtime.preload"


def _run_service(
    argv: list[str],
    env: dict[str, str],
    log_path: str | None,
    stdin: multiprocessing.connection.Connection | None,
) -> None:
    """The forked child: become the service that ``sbip ARGV`` runs (exits with its code)."""
    # ps, pgrep -f and top see what a spawned service shows: its command line, and as its
    # name (comm) sbip-NAME. First: setproctitle finds the space for the title by the
    # environment's original block, which the next lines replace.
    setproctitle.setproctitle(" ".join([sys.executable, "-m", "sbip", *argv]))
    name = argv[1] if argv[:1] == ["service"] and len(argv) > 1 else argv[0]
    setproctitle.setthreadtitle(f"sbip-{name}")
    os.setsid()
    os.environ.clear()
    os.environ.update(env)
    if stdin is not None:  # the read end of the launcher's pipe becomes fd 0
        os.dup2(stdin.fileno(), 0)
        stdin.close()
        sys.stdin = open(0, encoding="utf-8", closefd=False)  # noqa: SIM115 (lives as fd 0)
    if log_path is not None:
        fd = os.open(log_path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        os.dup2(fd, 1)
        os.dup2(fd, 2)
        os.close(fd)
    # Line-buffered like the spawned services' PYTHONUNBUFFERED: a log ends with the last line.
    sys.stdout.reconfigure(line_buffering=True)
    sys.stderr.reconfigure(line_buffering=True)
    sys.argv = ["sbip", *argv]
    from sbip.cli.main import main

    try:
        code = main(argv)
    finally:
        # multiprocessing ends a child with os._exit: the exit handlers an interpreter runs
        # at its end (a backend's safe stop, a log's flush) run here instead.
        atexit._run_exitfuncs()
    sys.exit(code)


class ForkedProcess:
    """The part of :class:`subprocess.Popen` that ``sbip up`` uses, for a forked service.

    ``returncode`` follows Popen's rule: the exit code, or -N when signal N ended it.
    """

    def __init__(self, process: multiprocessing.process.BaseProcess, stdin: Any = None) -> None:
        self._process = process
        self.pid = process.pid
        self.stdin = stdin  # like Popen(stdin=PIPE).stdin: bytes to the service's fd 0

    @property
    def returncode(self) -> int | None:
        return self._process.exitcode

    def poll(self) -> int | None:
        return self._process.exitcode

    def wait(self, timeout: float | None = None) -> int:
        self._process.join(timeout)
        code = self._process.exitcode
        if code is None:
            raise subprocess.TimeoutExpired(f"sbip-{self.pid}", timeout or 0.0)
        return code

    def send_signal(self, sig: int) -> None:
        if self._process.exitcode is None:
            try:
                os.kill(self.pid, sig)
            except ProcessLookupError:  # it ended between the look and the signal
                pass

    def kill(self) -> None:
        self._process.kill()


def start_server(modules: list[str]) -> None:
    """Start the fork server now, preloading ``modules`` (the run's services' modules) and
    then :mod:`sbip.runtime.preload`; it loads while the caller goes on. Once started, a
    server keeps its preload for the life of this process (a later run's children load
    what it lacks themselves)."""
    from multiprocessing import forkserver

    multiprocessing.get_context("forkserver").set_forkserver_preload([*modules, PRELOAD])
    forkserver.ensure_running()


def fork_service(
    argv: list[str],
    env: Mapping[str, str],
    log_path: Path | None,
    name: str,
    stdin_pipe: bool = False,
) -> ForkedProcess:
    """Start ``sbip ARGV`` as a fork of the preloaded server (started on first use);
    ``stdin_pipe``: its stdin is a pipe that the returned process's ``stdin`` writes.

    Raises OSError (or EOFError) when the server cannot start or fork; the caller spawns
    the service instead. Without :func:`start_server` first, the server preloads nothing
    but :mod:`sbip.runtime.preload`.
    """
    read = write = None
    if stdin_pipe:  # the read end travels to the child over the server's socket
        r, w = os.pipe()
        read, write = multiprocessing.connection.Connection(r, writable=False), w
    process = multiprocessing.get_context("forkserver").Process(
        target=_run_service,
        args=(list(argv), dict(env), None if log_path is None else str(log_path), read),
        name=name,
        daemon=True,  # a child left behind by a crashed sbip up is ended with it
    )
    try:
        process.start()
    except BaseException:
        if write is not None:
            os.close(write)
        raise
    finally:
        if read is not None:
            read.close()
    return ForkedProcess(process, None if write is None else os.fdopen(write, "wb", buffering=0))


def sbip_argv(cmd: list[str]) -> list[str] | None:
    """The ``sbip`` arguments of a command line this interpreter would run
    (``python -m sbip ARGS``), or None for any other command."""
    prefix = [sys.executable, "-m", "sbip"]
    return cmd[len(prefix) :] if cmd[: len(prefix)] == prefix else None


def fork_available() -> bool:
    """Whether this platform has the fork server (Linux and other POSIX systems)."""
    return "forkserver" in multiprocessing.get_all_start_methods()
