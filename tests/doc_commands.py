"""The shell commands of the docs, and how ``tests/test_doc_commands.py`` checks each one.

Every ``bash``/``sh`` fenced block of the files in ``tests/doc_commands.toml``
``[settings] files`` is split into commands (continuation lines joined, comments dropped).
Each command gets the table's global ``[[substitute]]`` rules (short durations, the
virtualenv's binaries) and then the first ``[[command]]`` rule whose ``match`` it
contains, which says how it is checked:

- ``run`` (also when no rule matches): run with bash in a scratch folder that links the
  repository's inputs (config, tests, tools, ...), so outputs land there; must exit with
  one of ``exit`` (default 0) within ``timeout`` seconds.
- ``parse``: not run (the rule's ``why`` says why); its argument list is parsed by the
  command's real argparse parser (``sbip ...``, ``python FILE``, ``python -m MODULE``) and
  the program stops right after, so a renamed or removed flag fails.
- ``script``: ``bash -n`` of the script, and every ``sbip`` command in it parsed as above.
- ``collect``: a pytest command run with ``--collect-only`` (paths and options checked).
- ``none``: only listed, with its reason (docker, a hardware adapter).

``python tests/doc_commands.py --parse JSON`` is the parse runner (one process for all).
"""

from __future__ import annotations

import argparse
import json
import re
import runpy
import shlex
import sys
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
TABLE = Path(__file__).resolve().parent / "doc_commands.toml"
FENCE = re.compile(r"^```(\w*)\s*$")
ENV_ASSIGNMENT = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*=")
CHECKS = ("run", "parse", "script", "collect", "none")


@dataclass
class DocCommand:
    """One command as written in a doc, and what the table makes of it."""

    doc: str  # path relative to the repository
    line: int  # 1-based line of the command's first line
    text: str  # as written (continuations joined, comment removed)
    command: str = ""  # after the substitutions: what is run or parsed
    check: str = "run"
    why: str = ""
    exit: list[int] = field(default_factory=lambda: [0])
    timeout: float = 120.0
    setup: str = ""

    @property
    def where(self) -> str:
        return f"{self.doc}:{self.line}"


def load_table(path: Path = TABLE) -> dict:
    table = tomllib.loads(path.read_text())
    for rule in table.get("command", []):
        check = rule.get("check", "run")
        if check not in CHECKS:
            raise ValueError(f"{path}: rule {rule['match']!r}: check {check!r} not in {CHECKS}")
        if check != "run" and not rule.get("why"):
            raise ValueError(f"{path}: rule {rule['match']!r} is not run: say why")
    return table


def doc_files(table: dict, root: Path = ROOT) -> list[Path]:
    found: set[Path] = set()
    for pattern in table["settings"]["files"]:
        found.update(p for p in root.glob(pattern) if p.is_file())
    return sorted(found)


def _strip_comment(line: str) -> str:
    """The line without a trailing shell comment (a ``#`` outside quotes, after a space)."""
    quote = None
    for i, ch in enumerate(line):
        if quote:
            if ch == quote:
                quote = None
        elif ch in "'\"":
            quote = ch
        elif ch == "#" and (i == 0 or line[i - 1].isspace()):
            return line[:i].rstrip()
    return line.rstrip()


def commands_in(text: str, langs: tuple[str, ...]) -> list[tuple[int, str]]:
    """(line, command) of every command in the fenced blocks of the given languages."""
    out: list[tuple[int, str]] = []
    lang = None  # None: outside a block; "" or a name: inside
    pending, start = "", 0
    for number, raw in enumerate(text.splitlines(), 1):
        fence = FENCE.match(raw.strip())
        if fence and lang is None:
            lang = fence.group(1)
            continue
        if fence and raw.strip() == "```":
            lang = None
            continue
        if lang is None or lang not in langs:
            continue
        line = _strip_comment(raw)
        if not pending:
            start = number
        if line.endswith("\\"):
            pending += line[:-1].rstrip() + " "
            continue
        command = (pending + line.strip()).strip()
        pending = ""
        if command:
            out.append((start, " ".join(command.split())))
    return out


def plan(table: dict, root: Path = ROOT, bin_dir: str | None = None) -> list[DocCommand]:
    """Every doc command with its check, substitutions applied."""
    bin_dir = bin_dir or str(Path(sys.executable).parent)
    settings = table["settings"]
    langs = tuple(settings["languages"])
    result = []
    for path in doc_files(table, root):
        for line, text in commands_in(path.read_text(), langs):
            cmd = DocCommand(
                doc=str(path.relative_to(root)),
                line=line,
                text=text,
                timeout=float(settings["timeout_s"]),
            )
            command = text
            for sub in table.get("substitute", []):
                command = re.sub(sub["pattern"], sub["replace"].replace("{bin}", bin_dir), command)
            for rule in table.get("command", []):
                if rule["match"] in text:
                    for pattern, replace in rule.get("sub", []):
                        command = re.sub(pattern, replace.replace("{bin}", bin_dir), command)
                    if rule.get("append"):
                        command = f"{command} {rule['append']}"
                    cmd.check = rule.get("check", "run")
                    cmd.why = rule.get("why", "")
                    cmd.exit = list(rule.get("exit", [0]))
                    cmd.timeout = float(rule.get("timeout", cmd.timeout))
                    cmd.setup = rule.get("setup", "")
                    break
            cmd.command = command
            result.append(cmd)
    return result


def argv_segments(command: str) -> list[list[str]]:
    """The simple commands of a command line (split at ``|``, ``&&``, ``||``, ``;``), each
    without its leading ``VAR=value`` assignments."""
    lexer = shlex.shlex(command, posix=True, punctuation_chars=";&|")
    lexer.whitespace_split = True
    segments: list[list[str]] = [[]]
    for token in lexer:
        if token in ("|", "||", "&&", ";", "&"):
            segments.append([])
        else:
            segments[-1].append(token)
    out = []
    for seg in segments:
        while seg and ENV_ASSIGNMENT.match(seg[0]):
            seg = seg[1:]
        if seg:
            out.append(seg)
    return out


def sbip_commands_in_script(script: Path) -> list[str]:
    """The ``sbip`` command lines of a shell script (continuations joined)."""
    lines = commands_in("```bash\n" + script.read_text() + "\n```\n", ("bash",))
    return [text for _, text in lines if re.search(r"(^|/)sbip\s", text)]


# ---- the parse runner: the real parsers, stopped right after parsing ----------------------


class _ArgsParsedError(Exception):
    """Raised by the patched parser once the arguments parsed."""


def _patch_argparse() -> None:
    original_parse_args = argparse.ArgumentParser.parse_args
    original_known = argparse.ArgumentParser.parse_known_args
    inside = [0]

    def parse_args(self, args=None, namespace=None):
        inside[0] += 1
        try:
            original_parse_args(self, args, namespace)  # errors exit 2 with argparse's message
        finally:
            inside[0] -= 1
        raise _ArgsParsedError

    def parse_known_args(self, args=None, namespace=None):
        result = original_known(self, args, namespace)
        if inside[0]:
            return result
        raise _ArgsParsedError  # a parser that passes the rest on: what it knows parsed

    argparse.ArgumentParser.parse_args = parse_args
    argparse.ArgumentParser.parse_known_args = parse_known_args


def parse_one(argv: list[str]) -> str | None:
    """None when ``argv`` parses with its program's parser, else the reason it does not."""
    program = Path(argv[0]).name
    old_argv = sys.argv
    try:
        if program == "sbip":
            from sbip.cli.main import main

            code = main(argv[1:])
        elif program.startswith("python"):
            if argv[1:2] == ["-m"]:
                sys.argv = [argv[2], *argv[3:]]
                runpy.run_module(argv[2], run_name="__main__", alter_sys=True)
            else:
                sys.argv = argv[1:]
                runpy.run_path(argv[1], run_name="__main__")
            code = 0
        else:
            return f"no parser known for {program!r}"
    except _ArgsParsedError:
        return None
    except SystemExit as exc:
        return f"exit {exc.code} while parsing {shlex.join(argv)}"
    finally:
        sys.argv = old_argv
    return f"{shlex.join(argv)} returned {code} without reaching an argument parser"


def main(argv: list[str]) -> int:
    if argv[:1] != ["--parse"]:
        print("usage: doc_commands.py --parse JSON-LIST-OF-ARGV", file=sys.stderr)
        return 2
    _patch_argparse()
    failures = {}
    for index, one in enumerate(json.loads(argv[1])):
        reason = parse_one(one)
        if reason:
            failures[index] = reason
    print(json.dumps(failures))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
