"""The demo's ``monitor`` stage: the deployment side on the synthetic world's stream.

The stream is the world's clear test frames, then a shift (fog: the quick sizes' ``test_fog``,
the bench size's middle fog severity), then clear frames again; ``dsdtool monitor`` runs the
fitted I2I of the tables' layer over it with the threshold of its ID validation scores (95 %
TPR) and the default k-of-n 3/5 alarm, and the stage records the detection delay, the clearing
delay and the false alarms per 1,000 ID frames (``OUT/monitor/summary.json``). The stream's
scores are then replayed through other alarm rules (:data:`SWEEP`): their delays and false
alarms go to ``OUT/monitor/rules.csv`` and ``rules.png`` (docs/deployment.md shows one).
"""

from __future__ import annotations

from pathlib import Path

from dsdtool.core.outputs import atomic_path, atomic_write_bytes, atomic_write_csv

SWEEP = ("k-of-n:1/1", "k-of-n:2/3", "k-of-n:3/5", "k-of-n:4/5", "k-of-n:5/8",
         "cusum:1,0.5", "cusum:2,0.5", "cusum:5,0.5", "cusum:10,0.5", "cusum:5,0.5,10")


def _fog_split(names: list[str]) -> str | None:
    fog = sorted(n for n in names if n.startswith("test_fog"))
    if "test_fog" in fog:
        return "test_fog"
    return fog[len(fog) // 2] if fog else None


def write_stream(refs: dict, folder: Path) -> tuple[int, int, int]:
    """Clear[:k] + fog[:k] + clear[k:2k] as numbered PNGs in ``folder``; returns (k, onset, end)."""
    import cv2

    from dsdtool.data import open_dataset

    fog_name = _fog_split(list(refs))
    clear, fog = (open_dataset(r.name, r.root, split=r.split, **dict(r.options)) for r in (refs["test_clear"], refs[fog_name]))
    k = min(len(clear) // 2, len(fog))
    order = [(clear, i) for i in range(k)] + [(fog, i) for i in range(k)] + [(clear, k + i) for i in range(k)]
    folder.mkdir(parents=True, exist_ok=True)
    for j, (ds, i) in enumerate(order):
        ok, png = cv2.imencode(".png", cv2.cvtColor(ds[i].image, cv2.COLOR_RGB2BGR))
        if ok:
            atomic_write_bytes(folder / f"{j:06d}.png", png.tobytes())
    return k, k, 2 * k


def monitor_stage(d, done: dict, split_refs) -> dict:
    """Write the stream and run the monitor on it; the figures the demo prints."""
    from dsdtool.monitor.run import MonitorConfig, run_monitor

    out = d.out / "monitor"
    refs = split_refs(d, done)
    if _fog_split(list(refs)) is None or "i2i" not in d.cfg.detectors:
        return {"skipped": "needs the i2i detector and a fog split"}
    k, onset, end = write_stream(refs, out / "stream")
    mde = d.arch_world / "mde"
    layer = f"X{d.cfg.table_layer}"
    s = run_monitor(MonitorConfig(source=str(out / "stream"), out=out, model=d.out / "models" / "i2i", mde=mde,
                                  detector="i2i", layer=layer, onsets=f"{onset}:{end}", device=d.cfg.device,
                                  seed=d.cfg.seed, overwrite=True), quiet=d.quiet)
    shift = s["stream"]["shifts"][0]
    sweep = write_sweep(out, s, onset, end)
    return {"rules": sweep, "frames": s["frames"], "onset": onset, "end": end, "layer": layer, "variant": s["variant"],
            "threshold": s["threshold"], "detection_delay": shift.get("detection_delay"),
            "clearing_delay": shift.get("clearing_delay"), "false_alarms": s["stream"]["false_alarms"],
            "false_alarms_per_1000_id_frames": s["stream"]["false_alarms_per_1000_id_frames"],
            "id_fraction_above": s["stream"]["id_fraction_above"], "latency_ms_p50": s["latency_ms"]["p50"],
            "summary": str(out / "summary.json")}


def write_sweep(out: Path, summary: dict, onset: int, end: int) -> str:
    """rules.csv and rules.png of the monitored stream (the scores of ``out/frames.csv``)."""
    import numpy as np
    import pandas as pd
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from dsdtool.monitor.records import read_rows, to_float
    from dsdtool.monitor.safety import rule_sweep

    rows = read_rows(out / "frames.csv")
    scores = [to_float(r.get("score")) for r in rows]
    op = summary["operating_point"]
    table = pd.DataFrame(rule_sweep(scores, SWEEP, threshold=summary["threshold"], mean=op.get("val_mean"),
                                    std=op.get("val_std"), onsets=[(onset, end)], tpr=op.get("tpr")))
    atomic_write_csv(out / "rules.csv", table, float_format="%.6g")
    fig = Figure(figsize=(9, 3.2), dpi=100)
    FigureCanvasAgg(fig)
    ax, bx = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    s = [v if v is not None else float("nan") for v in scores]
    ax.plot(range(len(s)), s, lw=1, color="0.2", label="score")
    ax.axhline(summary["threshold"], color="tab:red", lw=1, ls="--", label="threshold (95 % ID TPR)")
    ax.axvspan(onset, end, color="tab:blue", alpha=0.12, label="shift")
    alarm = [r["alarm"] == "1" for r in rows]
    finite = [v for v in s if v == v] or [0.0]
    lo, hi = min(finite + [summary["threshold"]]), max(finite + [summary["threshold"]])
    ax.fill_between(range(len(s)), lo, lo + 0.06 * (hi - lo or 1.0), where=alarm, color="tab:orange", step="mid",
                    label=f"alarm on ({summary['alarm']})")
    ax.set_xlabel("frame")
    ax.set_title(f"{summary['detector']} {summary['variant']} on clear -> shift -> clear", fontsize=9)
    ax.legend(fontsize=7, loc="best")
    # right: per rule, frames to raise after the onset and to clear after the end (hatched: never
    # within the stream), with the false alarms on the stream's ID frames written above
    x = np.arange(len(table))
    span = float(len(rows) - end)
    for off, col, name in ((-0.2, "detection_delay", "to raise"), (0.2, "clearing_delay", "to clear")):
        v = table[col].astype(float).to_numpy()
        never = v != v
        bars = bx.bar(x + off, np.where(never, span, v), width=0.4, label=f"frames {name}",
                      color="tab:blue" if off < 0 else "tab:green")
        for bar_, n in zip(bars, never, strict=True):
            if n:
                bar_.set_hatch("//")
                bar_.set_alpha(0.35)
    for xi, fa in zip(x, table["false_alarms_per_1000_id_frames"], strict=True):
        bx.annotate(f"{fa:g}" if fa == fa else "-", (xi, 0), textcoords="offset points", xytext=(0, -22),
                    ha="center", fontsize=6, color="tab:red")
    bx.set_xticks(x, [r.replace("k-of-n:", "").replace("cusum:", "c") for r in table["rule"]], fontsize=6, rotation=45)
    bx.set_ylabel("frames")
    bx.set_title("alarm rules on this stream\n(red: false alarms per 1,000 ID frames; hatched: never in the stream)", fontsize=8)
    bx.legend(fontsize=7)
    fig.tight_layout()
    with atomic_path(out / "rules.png") as tmp:
        fig.savefig(tmp, format="png")
    return str(out / "rules.csv")
