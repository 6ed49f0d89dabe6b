"""The reproduction report's second depth-network family: Tables S1/S2 on a ViT.

``python -m dsdtool.benchmark.reproduction --out repro_vit --seeds 0 --size bench --mde-arch vit-dpt``
runs the bench demo with the small ViT + DPT of ``train-mde --arch vit-dpt`` as the depth network
(its own MDE, calibration and caches; the world's data as for the ResNet) and rewrites a block of
its own in ``docs/reproduction.md``, between the markers :func:`markers` names, leaving the
ResNet block as it is. Beside the ViT's measured per-layer and per-method tables (mean, and the
95 % interval of the runs, which for one seed is its bootstrap interval), it answers the two
questions the issue asks from the tables alone: which tap carries the shift on a ViT (the best
layer by AUROC, per shift family, beside the ResNet's from the ResNet block's facts), and do the
detectors rank the same (the paper's detectors ordered by AUROC on each network, with Kendall's
tau). Shifts are matched by family: each network's calibration grades its own severities.
Under the ViT's depth table come its risk-coverage tables and leaderboard, folded over the seeds
as in the ResNet block (:mod:`dsdtool.benchmark.repro_field`).
"""

from __future__ import annotations

import json
import re
from itertools import combinations
from pathlib import Path

from dsdtool.benchmark.run_checks import family, folder_label
from dsdtool.core.errors import DsdError
from dsdtool.core.outputs import atomic_write_text
from dsdtool.report.columns import METHOD_ORDER

METHOD_HEAD = re.compile(r"^\*\*Per method: ID (?P<id>\S+), OOD (?P<ood>\S+)\*\*")
NUMBER = re.compile(r"-?\d+(?:\.\d+)?")


def markers(arch: str) -> tuple[str, str]:
    """The BEGIN / END lines of the block of ``arch`` in the reproduction page."""
    return (f"<!-- BEGIN GENERATED: python -m dsdtool.benchmark.reproduction --mde-arch {arch} -->",
            f"<!-- END GENERATED {arch} -->")


def _cell_value(cell: str) -> float | None:
    m = NUMBER.search(cell.replace("**", "").replace("<ins>", ""))
    return float(m.group()) if m else None


def method_aurocs(markdown: str, labels: dict[str, str]) -> dict[str, dict[str, float]]:
    """{OOD family: {detector: mean AUROC}} from the per-method tables of a generated block.

    ``labels``: row label -> detector key (the tables' METHOD_LABEL inverted); other rows are skipped.
    """
    out: dict[str, dict[str, float]] = {}
    lines = markdown.splitlines()
    for i, line in enumerate(lines):
        head = METHOD_HEAD.match(line.strip())
        if not head:
            continue
        header = None
        rows: dict[str, float] = {}
        for row in lines[i + 1:]:
            if row.startswith("**"):
                break
            if not row.startswith("|"):
                continue
            cells = [c.strip() for c in row.strip().strip("|").split("|")]
            if header is None:
                header = [c.rstrip("↑↓") for c in cells]
                continue
            if set(cells[0]) <= {"-", " ", ":"}:
                continue
            key = labels.get(cells[0].replace(" †", ""))
            if key and "AUROC" in header:
                value = _cell_value(cells[header.index("AUROC")])
                if value is not None:
                    rows[key] = value
        out[family(head.group("ood"))] = rows
    return out


def facts_of(doc_text: str, begin: str, end: str) -> dict:
    """The facts JSON at the end of a generated block ({} when the block holds none)."""
    if begin not in doc_text or end not in doc_text:
        return {}
    block = doc_text.split(begin, 1)[1].split(end, 1)[0]
    m = re.search(r"```json\n(.*?)\n```", block, re.S)
    try:
        return json.loads(m.group(1)) if m else {}
    except ValueError:
        return {}


def kendall_tau(a: dict[str, float], b: dict[str, float]) -> float | None:
    """Kendall's tau-a of two scorings of the same keys (ties count 0); None for < 2 common keys."""
    keys = sorted(set(a) & set(b))
    pairs = list(combinations(keys, 2))
    if not pairs:
        return None
    def sign(v: float) -> int:
        return (v > 0) - (v < 0)

    return sum(sign(a[x] - a[y]) * sign(b[x] - b[y]) for x, y in pairs) / len(pairs)


def _order(scores: dict[str, float]) -> str:
    return " > ".join(f"{k} {v:.1f}" for k, v in sorted(scores.items(), key=lambda kv: -kv[1]))


def comparison(resnet_facts: dict, resnet_aurocs: dict, vit_facts: dict, vit_aurocs: dict) -> tuple[str, dict]:
    """The markdown table of taps and rankings per shift family, and its facts."""
    res_by_family = {family(k): v for k, v in resnet_facts.items() if isinstance(v, dict)}
    vit_by_family = {family(k): v for k, v in vit_facts.items() if isinstance(v, dict)}
    rows, facts = [], {}
    for fam in vit_by_family:
        r, v = res_by_family.get(fam, {}), vit_by_family[fam]
        ra = {k: x for k, x in resnet_aurocs.get(fam, {}).items() if k in METHOD_ORDER}
        va = {k: x for k, x in vit_aurocs.get(fam, {}).items() if k in METHOD_ORDER}
        tau = kendall_tau(ra, va)
        same_best = (max(ra, key=ra.get) == max(va, key=va.get)) if ra and va else None
        facts[fam] = {"resnet_best_layer_auroc": r.get("best_layer_auroc"), "vit_best_layer_auroc": v.get("best_layer_auroc"),
                      "resnet_order": sorted(ra, key=lambda k: -ra[k]), "vit_order": sorted(va, key=lambda k: -va[k]),
                      "kendall_tau": tau, "same_best_detector": same_best}
        rows.append(f"| {fam} | {r.get('best_layer_auroc', 'n/a')} | {v.get('best_layer_auroc', 'n/a')} | "
                    f"{_order(ra) if ra else 'n/a'} | {_order(va) if va else 'n/a'} | "
                    f"{'n/a' if tau is None else f'{tau:+.2f}'} |")
    head = ("| shift family | best tap, ResNet | best tap, ViT | detectors by AUROC, ResNet (mean over its seeds) | "
            "detectors by AUROC, ViT | Kendall tau |\n| --- | --- | --- | --- | --- | ---: |")
    return head + "\n" + "\n".join(rows), facts


def write_block(doc: Path, arch: str, *, out: Path, runs: list[Path], seeds_txt: str, size: str, measured: str,
                vit_facts: dict, depth: str, risk: str, leaderboard: str, stages: str, machine: str,
                main_markers: tuple[str, str], labels: dict[str, str]) -> dict:
    """Rewrite the ``arch`` block of ``doc`` (appended before the page's end when absent); returns its facts.

    ``risk`` and ``leaderboard``: the runs' risk-coverage and leaderboard blocks
    (:mod:`dsdtool.benchmark.repro_field`), shown under the depth table as in the ResNet block.
    """
    text = doc.read_text() if doc.is_file() else "# Reproduction report\n"
    resnet_facts = facts_of(text, *main_markers)
    main = text.split(main_markers[0], 1)[1].split(main_markers[1], 1)[0] if main_markers[0] in text else ""
    table, cmp_facts = comparison(resnet_facts, method_aurocs(main, labels), vit_facts, method_aurocs(measured, labels))
    begin, end = markers(arch)
    block = "\n\n".join([
        begin,
        f"Generated from `{folder_label(out)}` by `python -m dsdtool.benchmark.reproduction --out {folder_label(out)} "
        f"--seeds {seeds_txt} --size {size} --mde-arch {arch}`: the bench demo with `train-mde --arch {arch}` as "
        "the depth network (its own training, calibration of the severities and caches), the ResNet block above "
        "left as it is.",
        machine,
        "### Which tap carries the shift on the ViT, and do the detectors rank the same?",
        "Per shift family (each network graded its own severities, so the splits are matched by family). The "
        "ResNet column reads the ResNet block's facts and tables above; a tau of +1 is the same order, -1 the "
        "reverse.",
        table,
        f"### Measured on the ViT ({arch}, seeds {seeds_txt})",
        measured,
        "### The ViT's depth per split (no scaling; mean ± std over seeds)",
        depth,
        "### Do the ViT's scores flag bad depth? Risk-coverage against each image's Abs Rel",
        risk,
        "### The ViT's leaderboard in OpenOOD's shape (near / covariate groups)",
        leaderboard,
        "### Stage seconds",
        stages,
        "### Facts (computed from the tables above)",
        "```json\n" + json.dumps({"comparison": cmp_facts, "vit": vit_facts}, indent=1) + "\n```",
        end,
    ])
    if begin in text and end in text:
        head, rest = text.split(begin, 1)
        text = head + block + rest.split(end, 1)[1]
    else:
        text = text.rstrip("\n") + "\n\n## A second network family: the small ViT + DPT\n\n" + block + "\n"
    atomic_write_text(doc, text)
    return cmp_facts


def check_runs(runs: list[Path], arch: str) -> None:
    """DsdError unless every run was made with ``arch`` (its config.json says)."""
    for r in runs:
        cfg = json.loads((r / "config.json").read_text()) if (r / "config.json").is_file() else {}
        if cfg.get("mde_arch", "resnet") != arch:
            raise DsdError(f"{r}: a demo run with --mde-arch {cfg.get('mde_arch', 'resnet')}, not {arch}; give "
                           "--out a folder of its own for each architecture")
