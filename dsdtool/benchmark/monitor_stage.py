"""The demo's ``monitor`` stage: the deployment side on the synthetic world's stream.

The stream is the world's clear test frames, then a shift (fog: the quick sizes' ``test_fog``,
the bench size's middle fog severity), then clear frames again; ``dsdtool monitor`` runs the
fitted I2I of the tables' layer over it with the threshold of its ID validation scores (95 %
TPR) and the default k-of-n 3/5 alarm, and the stage records the detection delay, the clearing
delay and the false alarms per 1,000 ID frames (``OUT/monitor/summary.json``).
"""

from __future__ import annotations

from pathlib import Path

from dsdtool.core.outputs import atomic_write_bytes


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
    return {"frames": s["frames"], "onset": onset, "end": end, "layer": layer, "variant": s["variant"],
            "threshold": s["threshold"], "detection_delay": shift.get("detection_delay"),
            "clearing_delay": shift.get("clearing_delay"), "false_alarms": s["stream"]["false_alarms"],
            "false_alarms_per_1000_id_frames": s["stream"]["false_alarms_per_1000_id_frames"],
            "id_fraction_above": s["stream"]["id_fraction_above"], "latency_ms_p50": s["latency_ms"]["p50"],
            "summary": str(out / "summary.json")}
