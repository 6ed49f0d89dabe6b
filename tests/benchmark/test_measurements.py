"""docs/measurements.md: one section replaced, the others kept, the page written in one rename."""

from __future__ import annotations

import datetime
import importlib.util
import os
from pathlib import Path

import pytest

from dsdtool.benchmark.measurements import HEADER, reference_phrase, section_names, write_section
from dsdtool.core.errors import DsdError

DAY = datetime.date(2026, 1, 2)
REPO = Path(__file__).resolve().parents[2]


def _write(page, name, body, **kw):
    kw.setdefault("reference", reference_phrase(40.0))
    kw.setdefault("cpu", "Test CPU")
    return write_section(page, name, body, date=DAY, **kw)


def test_creates_the_page_with_its_header_and_a_headed_section(tmp_path):
    page = tmp_path / "docs" / "measurements.md"
    assert _write(page, "bench", "figure: 1.0 vs 2.0 -> ratio 0.50x", source="`make bench`") == page
    text = page.read_text()
    assert text.startswith(HEADER)
    assert section_names(text) == ["bench"]
    assert ("Measured 2026-01-02 by `make bench` on Test CPU; machine reference: bare ResNet-18 "
            "forward at 320x96, batch 8: 40.0 images/s.") in text
    assert "figure: 1.0 vs 2.0 -> ratio 0.50x" in text
    assert text.endswith("<!-- /measurements: bench -->\n")


def test_replacing_one_section_keeps_the_others_and_their_order(tmp_path):
    page = tmp_path / "measurements.md"
    page.write_text(HEADER + "\nhand-written prose before\n")
    _write(page, "previous", "old figures, by hand")
    _write(page, "bench", "bench run 1")
    _write(page, "reproduction", "stage table 1")
    before = page.read_text()
    _write(page, "bench", "bench run 2\n\nwith two paragraphs", cpu="Other CPU")
    text = page.read_text()
    assert section_names(text) == ["previous", "bench", "reproduction"]
    assert "bench run 1" not in text and "bench run 2\n\nwith two paragraphs" in text
    assert "on Other CPU" in text
    # everything outside the bench section is byte for byte what it was
    def outside(t):
        return t.split("<!-- measurements: bench -->")[0], t.split("<!-- /measurements: bench -->")[1]

    assert outside(text) == outside(before)
    assert "hand-written prose before" in text and "old figures, by hand" in text and "stage table 1" in text


def test_the_page_is_replaced_in_one_rename(tmp_path, monkeypatch):
    page = tmp_path / "measurements.md"
    _write(page, "bench", "first")
    old = page.read_text()
    # a hard link to the old page keeps the old text: the page's entry was swapped, not rewritten
    os.link(page, tmp_path / "old.md")
    _write(page, "bench", "second")
    assert (tmp_path / "old.md").read_text() == old and "second" in page.read_text()
    # a write that fails before its rename leaves the page as it was
    import dsdtool.core.outputs as outputs

    def fail(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(outputs.os, "replace", fail)
    with pytest.raises(OSError):
        _write(page, "bench", "third")
    assert "second" in page.read_text() and "third" not in page.read_text()


def test_a_section_without_its_end_line_is_refused_with_the_fix(tmp_path):
    page = tmp_path / "measurements.md"
    page.write_text(HEADER + "\n<!-- measurements: bench -->\n## bench\n\ncut short\n")
    with pytest.raises(DsdError, match=r"measurements\.md: section 'bench' has no end line; add"):
        _write(page, "bench", "new")
    assert page.read_text().endswith("cut short\n")
    with pytest.raises(ValueError, match="lowercase"):
        _write(page, "Bench run", "new")


def test_run_all_writes_what_the_scripts_printed_into_the_bench_section(tmp_path, monkeypatch, capsys):
    import dsdtool.benchmark.reference as reference

    spec = importlib.util.spec_from_file_location("run_all_under_test", REPO / "bench" / "run_all.py")
    run_all = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(run_all)
    bench = tmp_path / "bench"
    bench.mkdir()
    (bench / "bench_toy.py").write_text('print("toy: 2.0 items/s vs 1.0 items/s -> ratio 2.00x (goal >= 1x)")\n')
    monkeypatch.setattr(run_all, "HERE", bench)
    monkeypatch.setattr(run_all, "PAGE", tmp_path / "docs" / "measurements.md")
    monkeypatch.setattr(reference, "reference_speed", lambda: 40.0)
    monkeypatch.setattr("sys.argv", ["run_all.py"])
    assert run_all.main() == 0
    printed = capsys.readouterr().out
    assert "toy: 2.0 items/s vs 1.0 items/s -> ratio 2.00x" in printed  # still printed as it runs
    text = (tmp_path / "docs" / "measurements.md").read_text()
    assert section_names(text) == ["bench"]
    assert "### bench_toy" in text and "toy: 2.0 items/s vs 1.0 items/s -> ratio 2.00x (goal >= 1x)" in text
    assert "machine reference: bare ResNet-18 forward at 320x96, batch 8: 40.0 images/s" in text
    # a run of some scripts only leaves the page alone
    monkeypatch.setattr("sys.argv", ["run_all.py", "toy"])
    (bench / "bench_toy.py").write_text('print("toy: changed")\n')
    assert run_all.main() == 0
    assert (tmp_path / "docs" / "measurements.md").read_text() == text


def test_interleaved_alternates_the_two_and_keeps_the_faster_run_of_each(monkeypatch):
    import dsdtool.benchmark.reference as reference

    clock = iter(range(100))
    monkeypatch.setattr("time.perf_counter", lambda: next(clock))
    calls = []
    durations = {"base": iter([5, 2, 7]), "ours": iter([3, 9, 4])}

    def run(name):
        def fn():
            calls.append(name)
            for _ in range(next(durations[name]) - 1):  # each tick of the fake clock is one call
                next(clock)
        return fn

    synced = []
    base, ours = reference.interleaved(run("base"), run("ours"), 2, warmup=True, sync=lambda: synced.append(1))
    # warm-up once each (untimed: 5 and 3), then base, ours, base, ours
    assert calls == ["base", "ours", "base", "ours", "base", "ours"]
    assert (base, ours) == (2, 4)
    assert len(synced) == 6


def test_best_of_keeps_the_shortest_run_by_the_given_clock():
    import dsdtool.benchmark.reference as reference

    ticks = iter([0, 5, 10, 12, 20, 27])  # runs of 5, 2 and 7
    calls = []
    assert reference.best_of(lambda: calls.append(1), 3, clock=lambda: next(ticks)) == 2
    assert len(calls) == 3
