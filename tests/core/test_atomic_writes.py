"""Every published file goes through dsdtool.core.outputs' atomic helpers.

The scan reads the library with ``ast``: a rename (``os.replace``, ``os.rename``,
``shutil.move``, ``Path.replace`` / ``Path.rename``) outside ``core/outputs.py`` is a hand-rolled
temporary-file write, unless the line or the one above it says why the writer is crash-safe by
design (the cache writer's partial file, the report's staging folder). A second scan reads the
rooms of WRITE_ROOMS: every file they write (``np.save``, ``savefig``, ``open(..., "w")``,
``write_text``, ``cv2.imwrite``, ``tofile``, ``to_csv``, ...) is a temporary name of
``atomic_path`` or a file opened on one, unless the line says why not.
"""

from __future__ import annotations

import ast
import multiprocessing
import os
import zipfile
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from dsdtool.core.outputs import (
    atomic_path,
    atomic_write_bytes,
    atomic_write_csv,
    atomic_write_npy,
    atomic_write_text,
    temp_path,
)

PKG = Path(__file__).resolve().parents[2] / "dsdtool"
HELPER = PKG / "core" / "outputs.py"
EXEMPT = "crash-safe by design"


def _renames(src: str) -> list[int]:
    """Line numbers of the calls in ``src`` that move a file onto another name."""
    lines = []
    for node in ast.walk(ast.parse(src)):
        if not (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)):
            continue
        recv, attr = node.func.value, node.func.attr
        if isinstance(recv, ast.Name) and recv.id in ("os", "shutil"):
            if attr in ("replace", "rename", "renames", "move"):
                lines.append(node.lineno)
        # Path.replace(target) / Path.rename(target): one positional argument, no keywords
        # (str.replace takes two; dataclasses.replace and Signature.replace take keywords)
        elif (attr in ("replace", "rename") and len(node.args) == 1 and not node.keywords
              and not isinstance(recv, ast.Constant)):
            lines.append(node.lineno)
    return sorted(lines)


def _hand_rolled(path: Path) -> list[str]:
    src = path.read_text()
    text = src.splitlines()
    out = []
    for ln in _renames(src):
        if not any(EXEMPT in text[i] for i in (ln - 1, ln - 2) if i >= 0):
            out.append(f"{path.relative_to(PKG.parent)}:{ln}: {text[ln - 1].strip()}")
    return out


def test_the_scan_sees_a_hand_rolled_write(tmp_path):
    src = tmp_path / "m.py"
    src.write_text('import os\n\ndef w(p, df):\n    tmp = p.with_name(p.name + ".tmp")\n'
                   '    df.to_csv(tmp)\n    tmp.replace(p)\n    os.replace(tmp, p)\n'
                   '    "a".replace("b", "c")\n')
    assert _renames(src.read_text()) == [6, 7]


def test_no_hand_rolled_temporary_file_writes():
    sites = [s for p in sorted(PKG.rglob("*.py")) if p != HELPER for s in _hand_rolled(p)]
    assert not sites, ("write these through dsdtool.core.outputs (atomic_write_text / _bytes / _csv, "
                       "or atomic_path for a writer that needs a file name):\n" + "\n".join(sites))


# The rooms whose every write goes through core.outputs (an exempt line, or the line above it,
# says "written in place:" and why, or "crash-safe by design").
WRITE_ROOMS = ("scoring", "stereo", "data/synth")
IN_PLACE = "written in place:"
_NP_WRITERS = ("save", "savez", "savez_compressed", "savetxt")


def _written(call: ast.Call) -> ast.expr | None:
    """The file (name or object) that ``call`` creates or writes, or None if it writes no file."""
    f, args = call.func, call.args
    if isinstance(f, ast.Name) and f.id == "open" and args:
        mode = args[1] if len(args) > 1 else next((k.value for k in call.keywords if k.arg == "mode"), None)
        writes = isinstance(mode, ast.Constant) and isinstance(mode.value, str) and set(mode.value) & set("wax+")
        return args[0] if writes else None
    if not isinstance(f, ast.Attribute):
        return None
    recv, attr = f.value, f.attr
    module = recv.id if isinstance(recv, ast.Name) else None
    if attr in ("write_text", "write_bytes"):
        return recv
    if module in ("np", "numpy") and attr in _NP_WRITERS and args:
        return args[0]
    if module == "torch" and attr == "save" and len(args) > 1:
        return args[1]
    if attr in ("imwrite", "savefig", "tofile", "to_csv", "File") and args:
        if attr == "File" and not (len(args) > 1 and isinstance(args[1], ast.Constant) and args[1].value != "r"):
            return None
        return args[0]
    return None


def _temporary_names(tree: ast.AST) -> set[str]:
    """Names bound by ``with atomic_path(...) as tmp`` and by the files opened on them."""
    names: set[str] = set()
    withs = [n for n in ast.walk(tree) if isinstance(n, (ast.With, ast.AsyncWith))]
    while True:
        before = len(names)
        for w in withs:
            for item in w.items:
                e, v = item.context_expr, item.optional_vars
                if not (isinstance(v, ast.Name) and isinstance(e, ast.Call)):
                    continue
                is_atomic = isinstance(e.func, ast.Name) and e.func.id == "atomic_path"
                if is_atomic or _is_temporary(_written(e), names):
                    names.add(v.id)
        if len(names) == before:
            return names


def _is_temporary(target: ast.expr | None, names: set[str]) -> bool:
    while isinstance(target, ast.Call) and isinstance(target.func, ast.Name) and target.func.id == "str" and target.args:
        target = target.args[0]  # cv2.imwrite(str(tmp), ...)
    return isinstance(target, ast.Name) and target.id in names


def _direct_writes(src: str, name: str = "<src>") -> list[str]:
    """``file:line: code`` of every write in ``src`` that does not go to an atomic temporary file."""
    tree = ast.parse(src)
    tmp = _temporary_names(tree)
    text = src.splitlines()
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and (target := _written(node)) is not None and not _is_temporary(target, tmp):
            ln = node.lineno
            near = [text[i] for i in (ln - 1, ln - 2) if i >= 0]
            if not any(EXEMPT in t or (IN_PLACE in t and t.split(IN_PLACE, 1)[1].strip()) for t in near):
                out.append((ln, f"{name}:{ln}: {text[ln - 1].strip()}"))
    return [site for _, site in sorted(out)]


def test_the_write_scan_sees_a_direct_write(tmp_path):
    src = """import numpy as np
from dsdtool.core.outputs import atomic_path

def w(p, fig, a, df, cv2):
    np.save(p / "x.npy", a)
    fig.savefig(p, dpi=100)
    with open(p, "w") as f:
        f.write("x")
    (p / "m.json").write_text("{}")
    cv2.imwrite(str(p), a)
    df.to_csv(p, index=False)
    a.tofile(p)
    with open(p) as f, open(p, mode="ab") as g:
        pass
    with atomic_path(p) as tmp, open(tmp, "wb") as fh:
        np.save(fh, a)
        fig.savefig(tmp, format="png")
    with atomic_path(p) as tmp:
        with open(tmp, "w") as fh2:
            np.savetxt(fh2, a)
        cv2.imwrite(str(tmp), a)
        df.to_csv(tmp)
    s = df.to_csv(index=False)
    # written in place: an append-only log
    with open(p, "a") as log:
        pass
    with open(p, "a") as log:  # written in place:
        pass
"""
    lines = [int(s.split(":")[1]) for s in _direct_writes(src)]
    assert lines == [5, 6, 7, 9, 10, 11, 12, 13, 27]


def test_scoring_stereo_and_synth_write_only_through_core_outputs():
    sites = [s for room in WRITE_ROOMS for p in sorted((PKG / room).rglob("*.py"))
             for s in _direct_writes(p.read_text(), str(p.relative_to(PKG.parent)))]
    assert not sites, ("write these through dsdtool.core.outputs (atomic_write_text / _bytes / _npy / _csv, or "
                       f"atomic_path), or say on the line why not ('{IN_PLACE} <reason>'):\n" + "\n".join(sites))


def test_a_ply_that_fails_half_way_leaves_the_old_file_and_no_temporary(tmp_path, monkeypatch):
    from dsdtool.stereo import write_ply

    def dies_half_way(f, values, fmt):
        f.write("0.5 0.5\n")
        raise OSError("disk full")

    p = tmp_path / "cloud.ply"
    pts = np.zeros((4, 3), np.float32)
    write_ply(p, pts, binary=False)
    before = p.read_bytes()
    monkeypatch.setattr(np, "savetxt", dies_half_way)
    with pytest.raises(OSError, match="disk full"):
        write_ply(p, pts + 1, binary=False)
    assert p.read_bytes() == before
    assert sorted(x.name for x in tmp_path.iterdir()) == ["cloud.ply"]


def test_a_map_that_fails_half_way_is_not_published(tmp_path, monkeypatch):
    from dsdtool.scoring.maps import MapWriter

    def dies_half_way(fid, arr, **_):
        fid.write(b"\x93NUMPY")
        raise OSError("disk full")

    monkeypatch.setattr(np.lib.format, "write_array", dies_half_way)
    w = MapWriter(tmp_path / "maps", ["a"], n_png=0)
    with pytest.raises(OSError, match="disk full"):  # written in the background: raised by close at the latest
        w.write([0], np.ones((1, 4, 5), np.float32))
        w.close()
    assert list((tmp_path / "maps").iterdir()) == []


def test_atomic_write_npy_keeps_the_name_and_the_bytes(tmp_path):
    a = np.arange(12, dtype=np.float16).reshape(3, 4)
    atomic_write_npy(tmp_path / "a.npy", a)
    np.save(tmp_path / "b.npy", a)
    assert sorted(x.name for x in tmp_path.iterdir()) == ["a.npy", "b.npy"]
    assert (tmp_path / "a.npy").read_bytes() == (tmp_path / "b.npy").read_bytes()


def test_the_temporary_name_holds_the_pid(tmp_path):
    assert temp_path(tmp_path / "scores.csv") == tmp_path / f"scores.csv.tmp{os.getpid()}"


def _names_and_torch_bytes(path: Path) -> tuple[Path, bytes]:
    import torch

    with atomic_path(path) as tmp:
        torch.save({"w": torch.arange(4.0)}, tmp)
    return tmp, path.read_bytes()


def test_two_processes_never_share_a_temporary_file(tmp_path):
    # ... and a checkpoint's bytes do not depend on the pid that wrote it (torch.save names
    # the records of its zip archive after the file name, up to the last dot)
    for d in "ab":
        (tmp_path / d).mkdir()
    mine, mine_bytes = _names_and_torch_bytes(tmp_path / "a" / "weights.pt")
    with multiprocessing.get_context("spawn").Pool(1) as pool:
        theirs, their_bytes = pool.apply(_names_and_torch_bytes, (tmp_path / "b" / "weights.pt",))
    assert mine.name != theirs.name
    assert mine_bytes == their_bytes
    assert zipfile.ZipFile(tmp_path / "a" / "weights.pt").namelist()[0].startswith("weights.pt/")


def test_atomic_path_renames_on_success(tmp_path):
    p = tmp_path / "w.bin"
    with atomic_path(p) as tmp:
        assert tmp.parent == p.parent and tmp != p
        tmp.write_bytes(b"new")
        assert not p.exists()  # nothing published until the block ends
    assert p.read_bytes() == b"new"
    assert sorted(x.name for x in tmp_path.iterdir()) == ["w.bin"]


class _FailingTable:
    """A table whose writer dies half-way through the file."""

    def to_csv(self, path, **_):
        Path(path).write_text("key,sco")
        raise OSError("disk full")


@pytest.mark.parametrize("write", [
    lambda p: atomic_write_bytes(p, 1),  # not bytes: fails once the temporary file is open
    lambda p: atomic_write_csv(p, _FailingTable(), float_format="%.6f"),
])
def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path, write):
    p = tmp_path / "table.csv"
    p.write_text("old\n")
    with pytest.raises((TypeError, OSError)):
        write(p)
    assert p.read_text() == "old\n"
    assert sorted(x.name for x in tmp_path.iterdir()) == ["table.csv"]


def test_a_failed_block_leaves_the_old_file_and_no_temporary(tmp_path):
    p = tmp_path / "weights.pt"
    p.write_bytes(b"old")
    with pytest.raises(RuntimeError), atomic_path(p) as tmp:
        tmp.write_bytes(b"half")
        raise RuntimeError("killed mid-write")
    assert p.read_bytes() == b"old"
    assert sorted(x.name for x in tmp_path.iterdir()) == ["weights.pt"]


def test_atomic_write_csv_writes_the_bytes_to_csv_writes(tmp_path):
    df = pd.DataFrame({"key": ["a", "b"], "score": [0.1234567891, 2.0]})
    atomic_write_csv(tmp_path / "a.csv", df, float_format="%.6f")
    df.to_csv(tmp_path / "b.csv", index=False, float_format="%.6f")
    assert (tmp_path / "a.csv").read_bytes() == (tmp_path / "b.csv").read_bytes()


def test_a_link_is_replaced_not_written_through(tmp_path):
    src = tmp_path / "source.txt"
    src.write_text("source\n")
    link = tmp_path / "link.txt"
    link.symlink_to(src)
    atomic_write_text(link, "copy\n")
    assert src.read_text() == "source\n"
    assert not link.is_symlink() and link.read_text() == "copy\n"
