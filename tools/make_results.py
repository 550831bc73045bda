"""Write docs/RESULTS.md and the README's status from the outputs in results/.

.venv/bin/python tools/make_results.py            # after experiments or benchmarks
.venv/bin/python tools/make_results.py --check    # exit 1 if a generated doc is out of date

Every figure the generated text quotes comes from a file the code wrote: the experiments'
``results/<name>/summary.json`` (with ``context.json``: date, commit, machine) and the
benchmarks' ``results/bench/*.json`` (``sbip bench ... --out``, with machine and load).
``docs/results_discussion.md`` writes its figures as references, ``{{EXPERIMENT SELECTOR
KEY FORMAT}}``, and its claims about every run as ``{{check EXPERIMENTS SELECTOR
walks|falls}}``, expanded here (see ``sbip.docs.results_figures``). Any other document
(README.md, docs/*.md, docs/perf/*.md, services/*/README.md) quotes figures of one JSON
file through a template block, ``<!-- figures from results/bench/x.json ... -->``
(:mod:`sbip.docs.template`), expanded here too: a new benchmark table needs its file and a
block, no code.

The texts come from ``sbip.docs``: ``results_sections`` (docs/RESULTS.md: the paper's
tables, ``results_tables``; the envelopes, ``results_envelopes``), ``results_status``
(the README's status) and ``results_planner`` (the planner README's tables).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from sbip.docs import template as doc_template
from sbip.docs.blocks import markers, with_block
from sbip.docs.generated import write_or_check
from sbip.docs.results_files import ROOT
from sbip.docs.results_planner import PLANNER_README, compare_vertical_block, mpc_bench_block
from sbip.docs.results_sections import results_md
from sbip.docs.results_status import STATUS_BEGIN, STATUS_END, readme_status

# Documents with template blocks (sbip.docs.template): figures from a named JSON file.
TEMPLATE_DOCS = ("README.md", "docs/*.md", "docs/perf/*.md", "services/*/README.md")


def template_docs() -> list[Path]:
    """The Markdown files that may hold template blocks."""
    return sorted({p for pattern in TEMPLATE_DOCS for p in ROOT.glob(pattern)})


def generated() -> dict[Path, str]:
    """Each generated document and the text it should have now."""
    readme = ROOT / "README.md"
    planner = PLANNER_README.read_text()
    for name, block in (
        ("mpc-bench", mpc_bench_block),
        ("compare-vertical", compare_vertical_block),
    ):
        begin, end = markers(name)
        planner = with_block(planner, block(), begin, end)
    docs = {
        ROOT / "docs" / "RESULTS.md": results_md(),
        readme: with_block(readme.read_text(), readme_status(), STATUS_BEGIN, STATUS_END),
        PLANNER_README: planner,
    }
    for path in template_docs():
        text = docs.get(path) or path.read_text()
        if doc_template.has_blocks(text):
            docs[path] = doc_template.expand(text, ROOT, str(path.relative_to(ROOT)))
    return docs


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--check", action="store_true", help="write nothing; exit 1 if a generated doc differs"
    )
    args = p.parse_args(argv)
    try:
        docs = generated()
    except ValueError as exc:
        print(f"make_results: {exc}", file=sys.stderr)
        return 2
    return write_or_check(docs, ".venv/bin/python tools/make_results.py", args.check)


if __name__ == "__main__":
    sys.exit(main())
