"""Every command of the docs' bash/sh blocks works as written (tests/doc_commands.toml).

As Pinocchio registers its examples as tests: a renamed flag, a moved file or a removed
command fails here. Commands run in a scratch folder per document, in document order (so
``sbip kpi run.mcap`` scores the ``sbip up`` above it), after the table's substitutions
(1 s runs, 20 benchmark ticks, free ports); the ones that cannot run in CI are parsed by
their real argument parser, collected (pytest) or only listed, each with its reason.

Cost: ~1.5-2.5 min on 2 idle cores (one 1 s lockstep stack, its replay, a regress of one
golden, a 20-tick WBC benchmark, one parse process, pytest collections).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import pytest

from sbip.testing import free_port_block

sys.path.insert(0, str(Path(__file__).resolve().parent))  # --import-mode=importlib
from doc_commands import ROOT, argv_segments, load_table, plan, sbip_commands_in_script  # noqa: E402

TABLE = load_table()
COMMANDS = plan(TABLE)
BY_DOC: dict[str, list] = defaultdict(list)
for _c in COMMANDS:
    BY_DOC[_c.doc].append(_c)


def test_the_docs_have_commands_and_every_skip_says_why():
    docs = set(BY_DOC)
    assert "README.md" in docs and len(docs) >= 4, docs
    assert len(COMMANDS) >= 25
    for cmd in COMMANDS:
        assert cmd.check == "run" or cmd.why, cmd.where
        assert "..." not in cmd.command.split() or cmd.check == "none", (
            f"{cmd.where}: placeholder '...' in a command that is checked: {cmd.text}"
        )
    # every rule is used: a rule for a command that left the docs is stale
    used = {
        rule["match"] for rule in TABLE["command"] if any(rule["match"] in c.text for c in COMMANDS)
    }
    assert used == {rule["match"] for rule in TABLE["command"]}


def _sandbox(tmp: Path) -> Path:
    for name in TABLE["settings"]["link"]:
        (tmp / name).symlink_to(ROOT / name)
    return tmp


@pytest.mark.parametrize(
    "doc", sorted(d for d, cs in BY_DOC.items() if any(c.check == "run" for c in cs))
)
def test_doc_commands_run(doc, tmp_path):
    box = _sandbox(tmp_path)
    for cmd in BY_DOC[doc]:
        if cmd.check != "run":
            continue
        line = cmd.command.replace("{port}", str(free_port_block()))
        if cmd.setup:
            subprocess.run(["bash", "-c", cmd.setup], cwd=box, check=True)
        proc = subprocess.Popen(
            ["bash", "-c", line],
            cwd=box,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=dict(os.environ, PYTHONUNBUFFERED="1"),
            start_new_session=True,  # its own process group: a timeout ends all of it
        )
        try:
            out, err = proc.communicate(timeout=cmd.timeout)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()
            pytest.fail(
                f"{cmd.where}: `{cmd.text}` ran longer than {cmd.timeout:g} s as `{line}`: "
                "shorten it through tests/doc_commands.toml or list it there with its reason"
            )
        done = subprocess.CompletedProcess(line, proc.returncode, out, err)
        assert done.returncode in cmd.exit, (
            f"{cmd.where}: `{cmd.text}` (run as `{line}`) exited {done.returncode}:\n"
            f"{done.stdout[-1500:]}\n{done.stderr[-1500:]}"
        )


def _parse_targets() -> list[tuple[str, list[str]]]:
    out = []
    for cmd in COMMANDS:
        if cmd.check == "parse":  # any port number parses
            out += [
                (cmd.where, argv) for argv in argv_segments(cmd.command.replace("{port}", "7447"))
            ]
        elif cmd.check == "script":
            script = ROOT / argv_segments(cmd.command)[0][1]
            for text in sbip_commands_in_script(script):
                text = text.replace(".venv/bin/", str(Path(sys.executable).parent) + "/")
                out += [(f"{cmd.where} ({script.name})", argv) for argv in argv_segments(text)]
    return out


def test_commands_not_run_parse_with_their_real_parsers():
    targets = _parse_targets()
    assert len(targets) >= 10
    done = subprocess.run(
        [
            sys.executable,
            str(ROOT / "tests" / "doc_commands.py"),
            "--parse",
            json.dumps([argv for _, argv in targets]),
        ],
        capture_output=True,
        text=True,
        timeout=180,
        cwd=ROOT,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    failures = json.loads(done.stdout.strip().splitlines()[-1])
    assert not failures, (
        "\n".join(f"{targets[int(i)][0]}: {reason}" for i, reason in failures.items())
        + "\n"
        + done.stderr[-2000:]
    )


def test_scripts_in_the_docs_are_valid_bash():
    for cmd in (c for c in COMMANDS if c.check == "script"):
        script = ROOT / argv_segments(cmd.command)[0][1]
        res = subprocess.run(["bash", "-n", str(script)], capture_output=True, text=True)
        assert res.returncode == 0, f"{cmd.where}: {res.stderr}"


def test_pytest_commands_in_the_docs_collect():
    """One collection of every documented pytest command's paths and options together."""
    args: list[str] = []
    for cmd in (c for c in COMMANDS if c.check == "collect"):
        for argv in argv_segments(cmd.command):
            args += [a for a in argv[1:] if a not in args]
    assert len(args) >= 4
    res = subprocess.run(
        [sys.executable, "-m", "pytest", *args, "--collect-only", "-q", "-p", "no:cacheprovider"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=180,
    )
    assert res.returncode == 0, (
        f"documented pytest commands {args} do not collect:\n{res.stdout[-1500:]}\n"
        f"{res.stderr[-800:]}"
    )
    for path in (a for a in args if not a.startswith("-")):
        assert f"{path}/" in res.stdout or path in res.stdout, f"nothing collected in {path}"
