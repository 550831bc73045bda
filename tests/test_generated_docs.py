"""The generated docs are what the generator makes from results/ now, and its figures are
the files' (tools/make_results.py: docs/RESULTS.md, the README status, the discussion's
references and claims, the template blocks of docs/ and the services' READMEs, see
sbip.docs.template). Cost: about a second (reads JSON, no runs)."""

from __future__ import annotations

import importlib.util
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from sbip.docs.results_figures import figure
from sbip.docs.results_files import ROBOTS
from sbip.docs.results_status import readme_status
from sbip.docs.results_tables import table3

ROOT = Path(__file__).resolve().parent.parent
_spec = importlib.util.spec_from_file_location("make_results", ROOT / "tools" / "make_results.py")
make_results = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(make_results)


# Listed without expanding them (a missing source then fails a test, not the collection).
GENERATED = sorted(
    {"docs/RESULTS.md", "README.md", "services/planner/README.md"}
    | {
        str(p.relative_to(ROOT))
        for p in make_results.template_docs()
        if make_results.doc_template.has_blocks(p.read_text())
    }
)


@pytest.fixture(scope="module")
def docs():
    """What the generator makes now, once for the tests of this module."""
    return make_results.generated()


def test_every_document_with_figures_is_generated(docs):
    assert set(GENERATED) == {str(p.relative_to(ROOT)) for p in docs}
    assert {"docs/RESULTS.md", "README.md", "services/planner/README.md"} <= set(GENERATED)
    for doc in ("docs/perf/sim.md", "docs/perf/wbc.md", "docs/perf/planner.md"):
        assert doc in GENERATED, doc
    assert {"docs/perf/estimator.md", "docs/security.md"} <= set(GENERATED)


@pytest.mark.parametrize("doc", GENERATED)
def test_generated_doc_is_what_the_generator_makes_now(doc, docs):
    wanted = docs[ROOT / doc]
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
    status = readme_status().replace("\n  ", " ")  # list items unwrapped
    walks = next(line for line in status.splitlines() if line.startswith("- **Walks**"))
    falls = next(line for line in status.splitlines() if line.startswith("- **Falls**"))
    for e in json.loads((ROOT / "results" / "table3" / "summary.json").read_text()):
        who = f"{ROBOTS[e['robot']]} {e['combo']}"
        if e["fell_mean"] == 0:
            assert who in walks, who
        else:
            n = round(e["fell_mean"] * e["runs"])
            assert f"{who} on {e['terrain']}" in falls and f"{n} of {e['runs']} runs" in falls


def test_status_quotes_every_realtime_tries_file():
    """Each tools/rt_tries.py file is a line of the status with its walks and misses."""
    status = " ".join(readme_status().split())  # wrapping undone
    files = sorted((ROOT / "results" / "bench").glob("rt_tries_*.json"))
    assert files
    for path in files:
        t = json.loads(path.read_text())["summary"]
        line = status.split(f"`{path.stem}`:", 1)[1].split(" - ", 1)[0]
        assert f"walked {t['walked']} of {t['tries']}" in line, line
        n = t["all_services_within_0_5_pct"]
        assert f"in {n} of {t['tries']} (worst {t['worst_missed_pct']:.2f} %)" in line, line
        assert f"p99 {t['p99_ms_min']:.2f}-{t['p99_ms_max']:.2f} ms" in line, line


def test_figure_references_resolve_to_the_summary_values():
    t3 = {
        (e["robot"], e["terrain"], e["combo"]): e
        for e in json.loads((ROOT / "results" / "table3" / "summary.json").read_text())
    }
    sc = t3[("anymal_c", "soft_anymal", "SC+SP")]
    assert figure("table3 anymal_c/soft_anymal/SC+SP h_rmse_mean .3f") == (
        f"{sc['h_rmse_mean']:.3f}"
    )
    # Against RC+RP*, the stronger baseline on that KPI, named.
    for terrain in ("soft_anymal", "rigid"):
        e = t3[("anymal_c", terrain, "SC+SP")]
        assert figure(f"table3 anymal_c/{terrain}/SC+SP h_rmse_rel pct") == (
            f"{e['h_rmse_rel'] * 100:+.0f} % vs {e['h_rmse_base']}"
        )
    # Both baselines fell in every Table IV run: no percentage of a walk KPI.
    assert figure("table4 anymal_c/soft_anymal/SC+SP h_rmse_rel pct") == (
        "n/a (RC+RP fell 3/3; RC+RPcp fell 3/3)"
    )
    rigid = sorted(e["h_rmse_mean"] for k, e in t3.items() if k[1] == "rigid")
    assert figure("table3 */rigid/* h_rmse_mean .3f") == f"{rigid[0]:.3f}-{rigid[-1]:.3f}"
    for bad in (
        "table3 anymal_c/soft_anymal/XX+YY h_rmse_mean .3f",  # nothing matches
        "table9 */*/* h_rmse_mean .3f",  # no such experiment
        "table3 */*/* fell falls",  # several entries for a single figure
        "table3 anymal_c h_rmse_mean",  # malformed
    ):
        with pytest.raises(ValueError):
            figure(bad)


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


def test_discussion_claims_about_every_run_are_checked():
    """A sentence of the discussion that says every run walks (or falls) carries a
    ``{{check ...}}`` reference, which fails the generator when the results disagree."""
    text = (ROOT / "docs" / "results_discussion.md").read_text()
    text = re.sub(r"<!--.*?-->", "", text, flags=re.S)
    claim = re.compile(
        r"\b(walks?|falls?)\*?( in)? every( [\w+-]+)? run"
        r"|\b[Ee]very ([\w+-]+ )*?run\w*\*?( with \w+)? walks"
    )
    found = 0
    for part in re.split(r"\n(?=- )|\n\n", text):
        part = " ".join(part.split())
        for m in claim.finditer(part):
            found += 1
            after = part[m.end() : m.end() + 40]
            assert "{{check " in after, f"unchecked claim: {part[m.start() : m.end() + 40]!r}"
    assert found >= 6


def test_a_false_claim_fails_the_generator():
    assert figure("check table3,fig8 anymal_c/*/SC+SP walks") == ""
    summary = json.loads((ROOT / "results" / "table3" / "summary.json").read_text())
    fell = next(e for e in summary if e["fell_mean"] > 0)
    where = f"{fell['robot']}/{fell['terrain']}/{fell['combo']}"
    with pytest.raises(ValueError, match="is false"):
        figure(f"check table3 {where} walks")
    walked = next(e for e in summary if e["fell_mean"] == 0)
    where = f"{walked['robot']}/{walked['terrain']}/{walked['combo']}"
    with pytest.raises(ValueError, match="is false"):
        figure(f"check table3 {where} falls")
    with pytest.raises(ValueError):
        figure("check table3 */*/* walk")  # malformed


@pytest.mark.parametrize("doc", ["docs/perf/*.md", "docs/security.md"])
def test_figure_tables_are_generated(doc):
    """Every table cell that is a figure (``631``, ``5018 -> 1444 (3.5x)``, ``161 us``)
    stands in a template block: no pasted timings."""
    for path in ROOT.glob(doc):
        text = path.read_text()
        outside = re.sub(r"<!-- figures from .*?<!-- figures: end -->", "", text, flags=re.S)
        cells = [c.strip() for r in outside.splitlines() if r.startswith("|") for c in r.split("|")]
        figures = [
            c for c in cells if re.fullmatch(r"[\d.+\-x%()<>=/ usm]*\d[\d.+\-x%()<>=/ usm]*", c)
        ]
        rows = figures
        assert not rows, f"{path.relative_to(ROOT)}: hand-written figures: {rows[:3]}"


def test_template_blocks_expand_paths_ranges_changes_and_rows(tmp_path):
    from sbip.docs import template as doc_template

    data = {
        "context": {"cpu_model": "cpu", "cores": 2, "load_start": [1.0], "load_end": [2.0]},
        "cases": {"a ref": {"t": 200.0}, "a new": {"t": 50.0}, "b ref": {"t": 10.0},
                  "b new": {"t": 20.0}},
        "list": [{"x": 1.25}, {"x": 3.5}],
        "bad": None,
    }  # fmt: skip
    (tmp_path / "r.json").write_text(json.dumps(data))
    template = (
        "@each c in cases ~ (.*) ref: | $c | {cases[$c ref].t:.0f} -> {cases[$c new].t:.0f} "
        "({cases[$c ref].t % cases[$c new].t:+.0f} %, {cases[$c ref].t / cases[$c new].t:.1f}x) |\n"
        "range {list[*].x:.1f}, one {list[1].x:g}, none {bad:.1f}, {{braces}}\n"
        "@require list[*].x <= 3.5\n"
        "@require cases[a new].t <= 50\n"
        "on {@context}"
    )
    doc = f"head\n<!-- figures from r.json\n{template}\n-->\nstale text\n<!-- figures: end -->\ntail\n"
    out = doc_template.expand(doc, tmp_path, "doc.md")
    body = out.split("-->\n", 1)[1].split("<!-- figures: end -->")[0]
    assert body.splitlines() == [
        "| a | 200 -> 50 (-75 %, 4.0x) |",
        "| b | 10 -> 20 (+100 %, 0.5x) |",
        "range 1.2-3.5, one 3.5, none n/a, {braces}",
        "on cpu, 2 cores, load 1.0 -> 2.0 (1 min), ?, commit unknown",
    ]
    assert out.startswith("head\n") and out.endswith("<!-- figures: end -->\ntail\n")
    assert doc_template.expand(out, tmp_path, "doc.md") == out  # stable
    for bad in (
        "{cases[c ref].t}",
        "@require list[*].x < 3.5",
        "@require cases[a new].t < 50",
        "{list[*].x % bad}",
    ):
        broken = doc.replace(template, bad)
        with pytest.raises(ValueError, match="doc.md: block from r.json"):
            doc_template.expand(broken, tmp_path, "doc.md")
    with pytest.raises(ValueError, match="no missing.json"):
        doc_template.expand(doc.replace("r.json", "missing.json"), tmp_path, "doc.md")


def test_table3_text_names_the_baseline_of_each_cell():
    """Synthetic table3 summary: RC+RPcp wins h_RMSE, RC+RP wins l_RMSE; the soft-ground
    RC+RP fell, so there RC+RPcp is the baseline of every cell."""

    def entry(terrain, combo, h, l, falls=0):
        e = {"robot": "anymal_c", "terrain": terrain, "incline_deg": 0.0, "combo": combo}
        e.update(runs=3, falls=falls, falls_unknown=0)
        for k, v in (("h_rmse", h), ("l_rmse", l), ("slip", 1.0), ("cot_tau2", 2.0)):
            e[f"{k}_mean"] = v
        return e

    summary = [
        entry("rigid", "RC+RP", 0.05, 0.02),
        entry("rigid", "RC+RPcp", 0.04, 0.03),
        entry("rigid", "SC+SP", 0.044, 0.025),
        entry("soft_anymal", "RC+RP", 0.7, 0.7, falls=3),
        entry("soft_anymal", "RC+RPcp", 0.03, 0.04),
        entry("soft_anymal", "SC+SP", 0.036, 0.03),
    ]
    lines = table3(summary).splitlines()
    assert "fell (RC+RP / RC+RPcp / SC+SP)" in lines[0]
    rigid = next(line for line in lines if line.startswith("| rigid"))
    assert "| 0/3 / 0/3 / 0/3 | +10 % vs RC+RPcp (paper +3 %) | +25 % vs RC+RP (paper +4 %) |" in (
        rigid
    )
    soft = next(line for line in lines if line.startswith("| soft_anymal"))
    assert "| 3/3 / 0/3 / 0/3 | +20 % vs RC+RPcp (paper -12 %) | -25 % vs RC+RPcp" in soft
