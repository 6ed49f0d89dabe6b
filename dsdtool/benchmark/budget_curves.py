"""The budget curves' reading: the verdict rule, the figure, the Markdown block and the cost estimate.

:mod:`dsdtool.benchmark.budgets` fits each detector at several training budgets and writes one
row per (detector, variant, knob, value) to ``curves.csv``; this module reads those rows.

The verdict of one curve (:func:`curve_verdict`): the **plateau** is the AUROC at the largest
budget, with that budget's 95 % bootstrap interval over the validation images; the **justified
budget** is the smallest budget whose AUROC lies inside that interval (the largest always
counts; the interval is closed). The bench preset is then *at* the justified budget, *below* it
(the preset stops short of the plateau) or *above* it (it trains longer than the curve asks
for). A curve whose smaller budgets all lie below the interval has not shown a plateau within
the budgets run (``rising``); one on which a smaller budget lies above the interval falls with
more training (``falls``).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from dsdtool.core.outputs import atomic_path

BEGIN = "<!-- BEGIN GENERATED: python -m dsdtool.benchmark.budgets -->"
END = "<!-- END GENERATED budgets -->"
CSV_COLUMNS = ("detector", "variant", "knob", "value", "seed", "auroc", "lo", "hi", "fit_s", "score_s", "steps")
FIGURE_NAME = "budget_curves.png"
# Each detector's variants of the tables (docs/reproduction.md): the I2I's mean aggregate per
# layer; lr's regret (nll is its ablation), ssd's contrastive score (pooled is its ablation).
ABLATIONS = {"lr": ("nll",), "ssd": ("pooled",)}
I2I_AGGREGATE = "mean"

# The cost model's reference, from docs/reproduction.md ("Stage seconds per seed", seeds 0-2 of
# the bench on a 2-core machine, the median of the three seeds): each detector's fit at its bench
# preset (length x1), in seconds, and its scoring in seconds per image (the stage scored 64
# validation + 19 x 300 test images = 5,764). Used when the world's own seed runs are not there
# (:func:`reference_costs` reads their stage markers first).
REFERENCE_FIT_S = {"i2i": 206.0, "vae": 81.0, "lr": 25.0, "ssd": 137.0, "ts": 249.0}
REFERENCE_SCORE_S = {"i2i": 223.0, "vae": 41.0, "lr": 384.0, "ssd": 7.0, "ts": 344.0}
REFERENCE_SCORED_IMAGES = 5764
# The world's extract stage: 276 s for about 6,400 images (train, val and the test splits); the
# rendering of the test splits: 46 s for about 3,900 frames.
EXTRACT_S_PER_IMAGE = 276.0 / 6400
RENDER_S_PER_FRAME = 46.0 / 3900


def shown(detector: str, variant: str) -> bool:
    """Whether ``variant`` of ``detector`` is one of the tables' rows (the curves of the verdict and figure)."""
    if detector == "i2i":
        return variant.endswith(f"-{I2I_AGGREGATE}")
    return variant not in ABLATIONS.get(detector, ())


@dataclass(frozen=True)
class Verdict:
    """The reading of one curve (:func:`curve_verdict`); values are the knob's (multipliers or ngf)."""

    plateau: float
    lo: float
    hi: float
    largest: float
    justified: float
    preset: float  # NaN when the curve does not pass through the preset
    status: str  # "at", "below", "above" the justified budget; "off" when the preset is not on the curve
    rising: bool  # every smaller budget lies below the plateau's interval
    falls: bool  # a smaller budget lies above the interval
    budgets: int = 0  # how many budgets the curve has


def curve_verdict(values, aurocs, los, his, preset: float | None) -> Verdict:
    """The verdict of one curve: AUROC ``aurocs`` with intervals [``los``, ``his``] at budgets ``values``;
    ``preset`` is where the preset lies on it (None: the curve does not pass through the preset).

    ValueError for an empty curve, a NaN, or a budget given twice.
    """
    v = np.asarray(values, float)
    a, lo, hi = (np.asarray(x, float) for x in (aurocs, los, his))
    if v.size == 0 or not (v.size == a.size == lo.size == hi.size):
        raise ValueError(f"a curve needs one AUROC and interval per budget, got {v.size} budgets, {a.size} AUROCs")
    if not np.isfinite(np.concatenate([v, a, lo, hi])).all():
        raise ValueError("a curve holds NaN or inf; score every budget before reading it")
    if np.unique(v).size != v.size:
        raise ValueError(f"a budget is given twice: {sorted(v.tolist())}")
    order = np.argsort(v)
    v, a, lo, hi = v[order], a[order], lo[order], hi[order]
    p_lo, p_hi = float(lo[-1]), float(hi[-1])
    inside = (a >= p_lo) & (a <= p_hi)
    inside[-1] = True
    justified = float(v[np.argmax(inside)])
    if preset is None or not np.isclose(v, preset).any():
        status = "off"
    else:
        status = "at" if math.isclose(preset, justified) else ("below" if preset < justified else "above")
    return Verdict(plateau=float(a[-1]), lo=p_lo, hi=p_hi, largest=float(v[-1]), justified=justified,
                   preset=float("nan") if preset is None else float(preset), status=status, rising=bool(v.size > 1 and (a[:-1] < p_lo).all()),
                   falls=bool((a[:-1] > p_hi).any()), budgets=int(v.size))


def budget_label(knob: str, value: float) -> str:
    """``x3`` for a length multiplier, ``ngf 16`` for a capacity."""
    return f"x{value:g}" if knob == "length" else f"{knob} {value:g}"


def duration(seconds: float) -> str:
    """Seconds as hours (from one hour on) or minutes, one decimal."""
    return f"{seconds / 3600:.1f} h" if seconds >= 3600 else f"{seconds / 60:.1f} min"


def verdict_sentence(detector: str, variant: str, knob: str, v: Verdict, size: str = "bench") -> str:
    """One line of the verdict, in the page's words."""
    lab = lambda x: budget_label(knob, x)  # noqa: E731 - a local shorthand
    name = f"{detector} {variant}" if detector != "i2i" else f"i2i {variant.split('-')[0]}"
    head = (f"**{name}** ({knob}): plateau {100 * v.plateau:.1f} [{100 * v.lo:.1f}, {100 * v.hi:.1f}] at "
            f"{lab(v.largest)}; justified budget {lab(v.justified)}")
    where = {"at": f"the {size} preset ({lab(v.preset)}) sits at it",
             "below": f"the {size} preset ({lab(v.preset)}) stops short of the plateau",
             "above": f"the {size} preset ({lab(v.preset)}) trains longer than the curve asks for",
             "off": f"the {size} preset is not on this curve" if math.isnan(v.preset)
                    else f"the {size} preset ({lab(v.preset)}) is not on this curve"}[v.status]
    notes = []
    if v.budgets == 1:
        notes.append("one budget only, so no curve: run more --lengths")
    if v.rising:
        notes.append(f"no plateau within {lab(v.largest)}: the curve still rises, so the plateau costs more "
                     "than the budgets run here; the largest is a lower bound")
    if v.falls:
        notes.append("a smaller budget scores above the largest's interval: the AUROC falls with more training")
    return f"- {head}; {where}" + "".join(f"; {n}" for n in notes) + "."


def mean_over_seeds(df):
    """The curves averaged over seeds: AUROC, lo, hi, fit_s, score_s, steps as means per budget."""
    keys = ["detector", "variant", "knob", "value"]
    cols = ["auroc", "lo", "hi", "fit_s", "score_s", "steps"]
    return df.groupby(keys, sort=False, as_index=False)[cols].mean()


def verdicts(df, presets: dict[tuple[str, str], float], size: str = "bench") -> list[dict]:
    """One record per shown (detector, variant, knob) curve: its points and :class:`Verdict`.

    ``presets``: (detector, knob) -> the bench preset's value on that knob (length: 1), None
    where the curve does not pass through the preset (a record's ``preset`` is then None).
    """
    out = []
    m = mean_over_seeds(df)
    for (det, var, knob), g in m.groupby(["detector", "variant", "knob"], sort=False):
        if not shown(det, var) or len(g) < 1:
            continue
        g = g.sort_values("value")
        v = curve_verdict(g["value"], g["auroc"], g["lo"], g["hi"], presets[(det, knob)])
        rec = {**asdict(v), "preset": None if math.isnan(v.preset) else v.preset}  # JSON has no NaN
        out.append({"detector": det, "variant": var, "knob": knob, "values": g["value"].tolist(),
                    "auroc": g["auroc"].tolist(), **rec, "sentence": verdict_sentence(det, var, knob, v, size)})
    first = {d: i for i, d in enumerate(dict.fromkeys(m["detector"]))}
    return sorted(out, key=lambda r: (first[r["detector"]], r["knob"] != "length", r["variant"]))


def plot_curves(path: Path, df, presets: dict[tuple[str, str], float] | None = None, *, dpi: int = 120) -> Path:
    """AUROC (%) against budget, one panel per (detector, knob), one line per shown variant, 95 % intervals as bars.

    ``presets``: (detector, knob) -> the preset's value, drawn as a dotted vertical line.
    """
    from dsdtool.report.figures import colour, new_figure, save_png

    m = mean_over_seeds(df)
    m = m[[shown(d, v) for d, v in zip(m["detector"], m["variant"], strict=True)]]
    panels = list(dict.fromkeys(zip(m["detector"], m["knob"], strict=True)))
    cols = min(4, max(1, len(panels)))
    rows = -(-len(panels) // cols)
    fig = new_figure(3.0 * cols, 2.8 * rows, dpi)
    axes = np.atleast_1d(fig.subplots(rows, cols)).ravel()
    for ax, (det, knob) in zip(axes, panels, strict=False):
        sub = m[(m["detector"] == det) & (m["knob"] == knob)]
        for i, (var, g) in enumerate(sub.groupby("variant", sort=True)):
            g = g.sort_values("value")
            y = 100 * g["auroc"].to_numpy()
            err = np.vstack([y - 100 * g["lo"].to_numpy(), 100 * g["hi"].to_numpy() - y]).clip(min=0)
            ax.errorbar(g["value"], y, yerr=err, marker="o", ms=3.5, lw=1.4, capsize=2.5, color=colour(i),
                        label=var.removesuffix(f"-{I2I_AGGREGATE}") if det == "i2i" else var)
        if (presets or {}).get((det, knob)) is not None:
            ax.axvline(presets[(det, knob)], color="0.5", ls=":", lw=1.0)
        ax.set_xscale("log", base=2 if knob == "ngf" else 10)
        ax.set_ylim(-3, 103)
        vals = sorted(sub["value"].unique())
        ax.set_xticks(vals, [budget_label(knob, x) for x in vals])
        ax.minorticks_off()
        ax.set(title=f"{det}: {knob} (dotted: the preset)", xlabel="length multiplier" if knob == "length" else knob, ylabel="AUROC (%)")
        ax.title.set_fontsize(9)
        ax.grid(alpha=0.25)
        ax.legend(fontsize=6, frameon=False)
    for ax in axes[len(panels):]:
        ax.set_axis_off()
    fig.suptitle("AUROC on the validation shift against training budget (95 % bootstrap intervals)", fontsize=9)
    with atomic_path(path) as tmp:
        save_png(fig, tmp)
    return path


def _cell_text(rec: dict, value: float) -> str:
    i = rec["values"].index(value) if value in rec["values"] else -1
    return "–" if i < 0 else f"{100 * rec['auroc'][i]:.1f}"


def curves_table(records: list[dict]) -> str:
    """Markdown: per shown curve its AUROC at every budget, the plateau's interval, the justified budget."""
    lines = []
    for knob in dict.fromkeys(r["knob"] for r in records):
        recs = [r for r in records if r["knob"] == knob]
        values = sorted({x for r in recs for x in r["values"]})
        head = ["detector", "variant", *(budget_label(knob, x) for x in values), "plateau [95 %]", "justified", "preset"]
        lines += ["| " + " | ".join(head) + " |", "| --- | --- |" + " ---: |" * len(values) + " ---: | --- | --- |"]
        for r in recs:
            lines.append("| " + " | ".join([r["detector"], r["variant"], *(_cell_text(r, x) for x in values),
                                            f"{100 * r['plateau']:.1f} [{100 * r['lo']:.1f}, {100 * r['hi']:.1f}]",
                                            budget_label(knob, r["justified"]),
                                            "not on it" if r["preset"] is None
                                            else f"{budget_label(knob, r['preset'])} ({r['status']})"]) + " |")
        lines.append("")
    return "\n".join(lines).strip()


def stage_table(cells: list[dict], data_seconds: float) -> str:
    """Markdown: the seconds of the validation data and of each fit (wall) and its scoring, means over seeds, and the total.

    ``cells``: the cell records of :func:`dsdtool.benchmark.budgets.run_cell` (detector, tag, fit_s, score_s, steps).
    """
    groups: dict[tuple[str, str], list[dict]] = {}
    for c in cells:
        groups.setdefault((c["detector"], c["tag"]), []).append(c)
    lines = ["| stage | fit s | score s | steps |", "| --- | ---: | ---: | ---: |",
             f"| validation data (render, corrupt, extract) | {data_seconds:.0f} | – | – |"]
    total = data_seconds
    for (det, tag), recs in groups.items():
        fit = float(np.mean([r["fit_s"] for r in recs]))
        score = float(np.mean([r["score_s"] for r in recs]))
        steps = recs[0].get("steps")
        total += fit + score
        lines.append(f"| {det} {tag.replace('length', 'x')} | {fit:.0f} | {score:.0f} | "
                     f"{'–' if steps is None else f'{float(steps):.0f}'} |")
    lines.append(f"| **total** | **{total:.0f}** ({total / 60:.1f} min) | | |")
    return "\n".join(lines)


def render_block(cfg, summary: dict, cells: list[dict], *, figure_link: str) -> str:
    """The Markdown block (markers included) of a finished run: what was run, the figure, the table, the verdict, the seconds."""
    sh = summary["shift"]
    rise = "" if sh["calibrated_rise"] is None else f", Abs Rel {100 * sh['calibrated_rise']:+.0f} % at calibration"
    cmd = (f"python -m dsdtool.benchmark.budgets --world-dir {cfg.world_dir} --size {cfg.size} --out {cfg.out} "
           f"--seeds {','.join(map(str, cfg.seeds))} --detectors {','.join(cfg.detectors)} "
           f"--lengths {','.join(f'{x:g}' for x in cfg.lengths)} --ngf {','.join(map(str, cfg.ngf))} "
           f"--val-images {summary['val_images']}")
    est = summary["estimate"]
    cost = f"Estimated before the run: {duration(est['total'])} ({est['source']})."
    if getattr(cfg, "report_only", False):
        cmd = f"python -m dsdtool.benchmark.budgets --world-dir {cfg.world_dir} --size {cfg.size} --out {cfg.out} --report-only"
        cost = (f"The fits left of the plan would cost about {duration(est['total'])} ({est['cells_left']} fits; "
                f"{est['source']}).") if est["cells_left"] else "Every fit of the plan's seeds is done."
    parts = [
        BEGIN,
        f"Generated from every done cell in `{cfg.out}` (last run: `{cmd}`). Validation shift: ID {summary['val_images']} clear frames of the "
        f"calibration world (seed {summary.get('val_seed', '?')}), OOD the same frames under `{sh['family']}` level "
        f"{sh['level']} ({sh['how']}{rise}); the tables show "
        f"{', '.join(f'`{f}`' for f in sh['table_families']) or 'no corrupt family'} and the synthetic families. "
        f"AUROC in %, seed mean; [lo, hi] the 95 % bootstrap interval over the validation images (the seeds' "
        f"mean bounds). {cost}",
        f"![AUROC against training budget on the validation shift]({figure_link})",
        curves_table(summary["verdicts"]),
        "**Verdict** (plateau = the largest budget's AUROC; justified = the smallest budget inside the plateau's "
        "interval):",
        "\n".join(v["sentence"] for v in summary["verdicts"]),
        *([f"**Not run yet** ({len(summary['not_run'])} of the full plan's fits): "
           f"{', '.join(summary['not_run'])}. `make budgets` runs them (done cells are kept), or a part at a time "
           "with `BUDGETS_ARGS=\"--detectors ...\"`; until then those detectors' presets are not justified by a "
           "curve."] if summary.get("not_run") else []),
        "### Stage seconds of the budget curves",
        stage_table(cells, summary["data_seconds"]),
        END,
    ]
    return "\n\n".join(parts)


def write_measurements(path: Path, cfg, cells: list[dict], data_seconds: float) -> None:
    """The budget curves' section of the measurements page (their stage seconds)."""
    from dsdtool.benchmark.measurements import write_section
    from dsdtool.benchmark.reference import reference_speed

    write_section(path, "reproduction-budgets", stage_table(cells, data_seconds),
                  reference=f"bare ResNet-18 at 320x96 after the run: {reference_speed():.1f} images/s",
                  source=f"`python -m dsdtool.benchmark.budgets --out {cfg.out}`",
                  title="Stage seconds of the budget curves in reproduction.md")


def check_doc(doc: Path) -> str:
    """The text of ``doc``; DsdError when it lacks the budgets markers."""
    from dsdtool.core.errors import DsdError

    text = doc.read_text() if doc.is_file() else ""
    if BEGIN not in text or END not in text:
        raise DsdError(f"{doc}: no budgets markers; add the lines {BEGIN!r} and {END!r} where the curves go "
                       "(or pass --no-doc)")
    return text


def write_doc_block(doc: Path, block: str) -> None:
    """Put ``block`` (markers included) between the budgets markers of ``doc``; DsdError without them."""
    from dsdtool.core.outputs import atomic_write_text

    head, rest = check_doc(doc).split(BEGIN, 1)
    atomic_write_text(doc, head + block + rest.split(END, 1)[1])


# --- the cost estimate ---------------------------------------------------------------------------


def reference_costs(world_dir: Path | None) -> tuple[dict[str, float], dict[str, float], str]:
    """(fit seconds at x1, score seconds per image) per detector and where they come from.

    From the stage markers of the world's own seed runs (``<world>/../seed<S>/stages``, the
    median over the seeds found) where there are any, else docs/reproduction.md's figures
    (:data:`REFERENCE_FIT_S`).
    """
    fit = dict(REFERENCE_FIT_S)
    score = {k: v / REFERENCE_SCORED_IMAGES for k, v in REFERENCE_SCORE_S.items()}
    source = "docs/reproduction.md's stage seconds (median of seeds 0-2, 2 cores)"
    if world_dir is None:
        return fit, score, source
    # the seed runs beside a bench world; a tiny or small world is itself a demo run
    homes = [Path(world_dir), *sorted(Path(world_dir).parent.glob("seed*"))]
    runs = [p / "stages" for p in homes if (p / "stages" / "report.json").is_file()]
    scored = _scored_images(Path(world_dir))
    found = False
    for det in fit:
        stage = "i2i" if det == "i2i" else f"baseline_{det}"
        fits = [_marker_seconds(r / f"{stage}.json") for r in runs]
        scores = [_marker_seconds(r / f"score_{det}.json") for r in runs]
        fits, scores = [x for x in fits if x is not None], [x for x in scores if x is not None]
        if fits:
            fit[det], found = float(np.median(fits)), True
        if scores and scored:
            score[det] = float(np.median(scores)) / scored
    if found:
        source = f"the stage markers of {len(runs)} demo run(s) of {world_dir}"
    return fit, score, source


def _marker_seconds(path: Path) -> float | None:
    try:
        return float(json.loads(path.read_text())["seconds"])
    except (OSError, ValueError, KeyError):
        return None


def _scored_images(world_dir: Path) -> int:
    """How many images one seed's scoring stages scored: val and the test splits of the world's caches."""
    try:
        caches = json.loads((world_dir / "stages" / "extract.json").read_text())["result"]
    except (OSError, ValueError, KeyError):
        return 0
    from dsdtool.cache.reader import FeatureCache

    n = 0
    for split, path in caches.items():
        if split == "val" or split.startswith("test_"):
            with FeatureCache.open(path) as c:
                n += len(c)
    return n


def estimate_seconds(cells: list[dict], *, val_images: int, seeds: int, fit_x1: dict[str, float],
                     score_per_image: dict[str, float], data_done: bool = False) -> dict:
    """The run's cost in seconds: per cell ``fit_x1 x length x ngf / preset ngf`` (the I2I's
    wider fits at the width ratio: its generator's convolutions grow with the square of the
    width, but on CPU at these sizes the time does not, as the fixed-width adapter and
    discriminator and the data do not grow; docs/reproduction.md gives the measured ratios), plus
    the scoring of the 2 x ``val_images`` validation images at the same width factor, times
    ``seeds``, plus the validation data (render, corrupt and extract) unless ``data_done``.

    ``cells``: dicts with ``detector``, ``length`` (multiplier) and ``width`` (ngf / preset ngf).
    """
    per = {}
    for c in cells:
        det, factor = c["detector"], c["width"]
        cost = fit_x1.get(det, 0.0) * c["length"] * factor + score_per_image.get(det, 0.0) * 2 * val_images * factor
        per[det] = per.get(det, 0.0) + cost * seeds
    data = 0.0 if data_done else val_images * (RENDER_S_PER_FRAME + 2 * EXTRACT_S_PER_IMAGE)
    return {"per_detector": per, "data": data, "total": data + sum(per.values())}
