"""Write or check generated documents: the one body behind every doc generator's ``--check``.

``python -m sbip.docs.configuration``, ``python -m sbip.docs.services`` and ``tools/make_results.py``
each compute the text a file should have and hand it here: without ``check`` the stale
files are written; with it nothing is written and the stale ones are named, with the
command that regenerates them.
"""

from __future__ import annotations

import sys
from collections.abc import Mapping
from pathlib import Path

_ROOT = Path(__file__).resolve().parents[3]


def _shown(path: Path) -> str:
    return str(path.relative_to(_ROOT)) if path.is_relative_to(_ROOT) else str(path)


def stale(docs: Mapping[Path, str]) -> list[Path]:
    """The files of ``docs`` whose text differs from the wanted one (or that are missing)."""
    return [p for p, text in docs.items() if not p.is_file() or p.read_text() != text]


def write_or_check(docs: Mapping[Path, str], command: str, check: bool) -> int:
    """Exit status of a generator: write the stale files (0), or with ``check`` write
    nothing and return 1 if any is stale, naming it and ``command`` on stderr."""
    out = stale(docs)
    if check:
        for path in out:
            print(f"{_shown(path)} is out of date: run {command}", file=sys.stderr)
        return 1 if out else 0
    for path in out:
        path.write_text(docs[path])
        print(f"wrote {_shown(path)}", file=sys.stderr)
    return 0
