"""Figures quoted in prose, ``{{EXPERIMENT SELECTOR KEY FORMAT}}``, and claims about
every run, ``{{check EXPERIMENTS SELECTOR walks|falls}}``, expanded from the summaries
(``docs/results_discussion.md``)."""

from __future__ import annotations

import fnmatch
import re

from sbip.docs.results_files import load_summary
from sbip.experiments.summary import baselines, relative_change, strongest
from sbip.experiments.tables import relative_text

FIGURE = re.compile(r"\{\{([^{}]+)\}\}")


def _select(summary: list[dict], selector: str) -> list[dict]:
    """Entries matching ``robot/terrain/combo[@incline]`` (fnmatch patterns)."""
    where, _, incline = selector.partition("@")
    parts = where.split("/")
    if len(parts) != 3:
        raise ValueError(f"selector {selector!r} is not robot/terrain/combo[@incline]")
    out = []
    for e in summary:
        values = (e["robot"], e["terrain"], e["combo"])
        if all(fnmatch.fnmatchcase(v, pat) for v, pat in zip(values, parts, strict=True)) and (
            not incline or float(incline) == float(e["incline_deg"])
        ):
            out.append(e)
    return out


def _one(e: dict, key: str, fmt: str, summary: list[dict]) -> tuple[float, str]:
    if fmt == "pct":  # a relative change, as the tables print it (n/a against a fall)
        kpi = key.removesuffix("_rel")
        bases = baselines(summary).get((e["robot"], e["terrain"], e["incline_deg"]), [])
        rel = relative_change(e, strongest(bases, kpi), kpi)
        return rel, relative_text(e, bases, kpi)
    if fmt.startswith("±"):  # mean ± std of the KPI
        spec = fmt[1:]
        return e[f"{key}_mean"], f"{e[f'{key}_mean']:{spec}} ± {e[f'{key}_std']:{spec}}"
    if fmt == "falls":  # runs that fell, of the runs
        n = round(e["fell_mean"] * e["runs"])
        return n, f"{n} of {e['runs']}"
    v = e[key]
    return v, f"{v:{fmt}}"


def figure(ref: str) -> str:
    """The text of one reference ``EXPERIMENT SELECTOR KEY FORMAT``.

    EXPERIMENT is a folder of results/ (``table3``, ``ablation_rp_stance_feet_fig8``);
    SELECTOR ``robot/terrain/combo[@incline]`` with fnmatch patterns; KEY a summary key
    (``h_rmse_mean``, ``h_rmse_rel``, ``fall_time_mean``; the KPI name for ``±`` and
    ``falls``); FORMAT a format spec (``.3f``), ``pct`` (relative change, ``-95 %``),
    ``±.2f`` (mean ± std) or ``falls`` (``3 of 3``). Several matching entries give the
    range: ``0.046-0.060``, ``+11 % to +53 %``.
    """
    words = ref.split()
    if words[:1] == ["check"]:
        return claim(ref)
    if len(words) != 4:
        raise ValueError(f"{{{{{ref}}}}}: want EXPERIMENT SELECTOR KEY FORMAT")
    name, selector, key, fmt = words
    summary = load_summary(name)
    if summary is None:
        raise ValueError(f"{{{{{ref}}}}}: no results/{name}/summary.json")
    entries = _select(summary, selector)
    if not entries:
        raise ValueError(f"{{{{{ref}}}}}: no entry of results/{name} matches {selector}")
    values = sorted((_one(e, key, fmt, summary) for e in entries), key=lambda vt: vt[0])
    texts = list(dict.fromkeys(t for _, t in values))
    if len(texts) == 1:
        return texts[0]
    if fmt.startswith("±") or fmt == "falls":
        raise ValueError(f"{{{{{ref}}}}}: {len(entries)} entries match; {fmt} needs one")
    return f"{texts[0]} to {texts[-1]}" if fmt == "pct" else f"{texts[0]}-{texts[-1]}"


def claim(ref: str) -> str:
    """``check EXPERIMENTS SELECTOR walks|falls``: a claim of the prose about every run.

    EXPERIMENTS is a comma-separated list of results/ folders. ``walks``: no run of any
    matching entry fell; ``falls``: every run of every matching entry fell. Expands to
    nothing when the claim holds; ValueError (the generator fails) when it does not."""
    words = ref.split()
    if len(words) != 4 or words[3] not in ("walks", "falls"):
        raise ValueError(f"{{{{{ref}}}}}: want check EXPERIMENTS SELECTOR walks|falls")
    _, names, selector, what = words
    entries = []
    for name in names.split(","):
        summary = load_summary(name)
        if summary is None:
            raise ValueError(f"{{{{{ref}}}}}: no results/{name}/summary.json")
        entries += [(name, e) for e in _select(summary, selector)]
    if not entries:
        raise ValueError(f"{{{{{ref}}}}}: no entry matches {selector}")
    for name, e in entries:
        n = round(e["fell_mean"] * e["runs"])
        if (what == "walks" and n != 0) or (what == "falls" and n != e["runs"]):
            raise ValueError(
                f"{{{{{ref}}}}} is false: {name} {e['robot']}/{e['terrain']}/{e['combo']} "
                f"@{e['incline_deg']:g} fell in {n} of {e['runs']} runs"
            )
    return ""


def expand_figures(text: str) -> str:
    """``text`` with every ``{{...}}`` reference replaced by its figure."""
    return FIGURE.sub(lambda m: figure(m.group(1).strip()), text)
