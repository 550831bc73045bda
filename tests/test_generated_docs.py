"""The generated docs are what the generator makes from results/ now, and its figures are
the files' (tools/make_results.py: docs/RESULTS.md, the README status, the discussion's
references). Cost: under a second (reads JSON, no runs)."""

from __future__ import annotations

import importlib.util
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
_spec = importlib.util.spec_from_file_location("make_results", ROOT / "tools" / "make_results.py")
make_results = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(make_results)


@pytest.mark.parametrize("doc", ["docs/RESULTS.md", "README.md", "services/planner/README.md"])
def test_generated_doc_is_what_the_generator_makes_now(doc):
    wanted = make_results.generated()[ROOT / doc]
    have = (ROOT / doc).read_text()
    if have != wanted:
        diff = [
            f"- {a}\n+ {b}"
            for a, b in zip(have.splitlines(), wanted.splitlines(), strict=False)
            if a != b
        ][:5]
        pytest.fail(
            f"{doc} differs from what tools/make_results.py makes from results/ now; run "
            ".venv/bin/python tools/make_results.py and commit the result. First "
            "differences:\n" + "\n".join(diff)
        )


def test_check_mode_fails_on_a_stale_doc_and_writes_nothing(tmp_path, monkeypatch):
    """--check exits 1 on a README whose status someone edited by hand, 0 once fixed."""
    readme = tmp_path / "README.md"
    text = (ROOT / "README.md").read_text()
    readme.write_text(text.replace("**Walks**", "**Walks always**"))
    results = tmp_path / "docs" / "RESULTS.md"
    results.parent.mkdir()
    results.write_text((ROOT / "docs" / "RESULTS.md").read_text())
    real = make_results.generated

    def generated_here():
        docs = real()
        return {
            readme: docs[ROOT / "README.md"],
            results: docs[ROOT / "docs" / "RESULTS.md"],
        }

    monkeypatch.setattr(make_results, "generated", generated_here)
    before = readme.read_text()
    assert make_results.main(["--check"]) == 1
    assert readme.read_text() == before  # --check writes nothing
    assert make_results.main([]) == 0  # regenerates
    assert make_results.main(["--check"]) == 0
    assert "**Walks always**" not in readme.read_text()


def test_status_states_every_fall_and_walk_of_table3():
    """Each table3 configuration is in the status, under Walks or Falls as its runs did."""
    status = make_results.readme_status().replace("\n  ", " ")  # list items unwrapped
    walks = next(line for line in status.splitlines() if line.startswith("- **Walks**"))
    falls = next(line for line in status.splitlines() if line.startswith("- **Falls**"))
    for e in json.loads((ROOT / "results" / "table3" / "summary.json").read_text()):
        who = f"{make_results.ROBOTS[e['robot']]} {e['combo']}"
        if e["fell_mean"] == 0:
            assert who in walks, who
        else:
            n = round(e["fell_mean"] * e["runs"])
            assert f"{who} on {e['terrain']}" in falls and f"{n} of {e['runs']} runs" in falls


def test_figure_references_resolve_to_the_summary_values():
    t3 = {
        (e["robot"], e["terrain"], e["combo"]): e
        for e in json.loads((ROOT / "results" / "table3" / "summary.json").read_text())
    }
    sc = t3[("anymal_c", "soft_anymal", "SC+SP")]
    assert make_results.figure("table3 anymal_c/soft_anymal/SC+SP h_rmse_mean .3f") == (
        f"{sc['h_rmse_mean']:.3f}"
    )
    # RC+RP fell in every soft ANYmal C run: no percentage; on rigid ground it walked.
    assert make_results.figure("table3 anymal_c/soft_anymal/SC+SP h_rmse_rel pct") == (
        "n/a (baseline fell 3/3)"
    )
    rigid_sc = t3[("anymal_c", "rigid", "SC+SP")]
    assert make_results.figure("table3 anymal_c/rigid/SC+SP h_rmse_rel pct") == (
        f"{rigid_sc['h_rmse_rel'] * 100:+.0f} %"
    )
    rigid = sorted(e["h_rmse_mean"] for k, e in t3.items() if k[1] == "rigid")
    assert make_results.figure("table3 */rigid/* h_rmse_mean .3f") == (
        f"{rigid[0]:.3f}-{rigid[-1]:.3f}"
    )
    for bad in (
        "table3 anymal_c/soft_anymal/XX+YY h_rmse_mean .3f",  # nothing matches
        "table9 */*/* h_rmse_mean .3f",  # no such experiment
        "table3 */*/* fell falls",  # several entries for a single figure
        "table3 anymal_c h_rmse_mean",  # malformed
    ):
        with pytest.raises(ValueError):
            make_results.figure(bad)


def test_discussion_writes_no_result_figure_by_hand():
    """Every three-decimal figure (our RMSEs, 0.039) and every signed percentage in the
    discussion's prose is a reference, except the paper's figures (after "paper")."""
    text = (ROOT / "docs" / "results_discussion.md").read_text()
    prose = re.sub(r"\{\{[^{}]+\}\}", "REF", re.sub(r"<!--.*?-->", "", text, flags=re.S))
    decimals = re.findall(r"(?<![\w.])\d\.\d{3}", prose)
    assert not decimals, f"hand-written figures in the discussion: {decimals}"
    for m in re.finditer(r"[+-]\d+ %", prose):
        context = prose[max(0, m.start() - 40) : m.end()]
        assert "paper" in context, f"hand-written percentage: {context!r}"


def test_the_cli_check_passes_on_this_revision():
    res = subprocess.run(
        [sys.executable, str(ROOT / "tools" / "make_results.py"), "--check"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert res.returncode == 0, res.stderr
