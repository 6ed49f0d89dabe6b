"""The house rules of the package layout (docs/architecture.md), checked from the source.

Imports are read with ``ast``, counting imports inside functions too, so a lazy import cannot
hide a cycle or an arrow pointing from the library back to the command line.
"""

from __future__ import annotations

import ast
import functools
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "dsdtool"
MAX_MODULE_LINES = 600
COMMAND_MODULES = ("dsdtool.cli", "dsdtool.commands", "dsdtool.__main__")


def _module_name(path: Path) -> str:
    rel = path.relative_to(PKG.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


MODULES = {_module_name(p): p for p in sorted(PKG.rglob("*.py"))}


def _imports(name: str) -> set[str]:
    """The dsdtool modules ``name`` imports anywhere in its body (resolved to known modules)."""
    path = MODULES[name]
    tree = ast.parse(path.read_text(encoding="utf-8"))
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(tree):
        targets: list[str] = []
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, base] if base else anchor)
            targets = [f"{base}.{a.name}" for a in node.names] + [base]
        for t in targets:
            while t and t not in MODULES:
                t = t.rpartition(".")[0]
            if t and t != name and t.startswith("dsdtool"):
                found.add(t)
    return found


@functools.cache
def import_graph() -> dict[str, set[str]]:
    """Module -> the dsdtool modules it imports; parsed on first use, not at collection (each
    xdist worker collects every test module)."""
    return {m: _imports(m) for m in MODULES}


def _is_package_init(name: str) -> bool:
    return MODULES[name].name == "__init__.py"


def test_no_import_cycle():
    # A package __init__ re-exporting its submodules is not an arrow back into the package.
    graph = {m: {t for t in deps if not (_is_package_init(t) and m.startswith(t + "."))}
             for m, deps in import_graph().items()}
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str):
        state[m] = 1
        stack.append(m)
        for t in sorted(graph[m]):
            if state.get(t) == 1:
                cycle = stack[stack.index(t):] + [t]
                pytest.fail("import cycle: " + " -> ".join(cycle))
            if t not in state:
                visit(t)
        stack.pop()
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m)


def test_library_never_imports_a_command_module():
    bad = sorted(f"{m} -> {t}" for m, deps in import_graph().items() if not m.startswith(COMMAND_MODULES)
                 for t in deps if t.startswith(COMMAND_MODULES))
    assert not bad, "the library imports the command line: " + "; ".join(bad)


def _third_party(name: str) -> set[str]:
    tree = ast.parse(MODULES[name].read_text(encoding="utf-8"))
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and not node.level and node.module:
            out.add(node.module.split(".")[0])
    return out


@pytest.mark.parametrize("lib, allowed", [
    ("typer", COMMAND_MODULES),
    ("h5py", ("dsdtool.cache", "dsdtool.data.midair", "dsdtool.data.synth.write_midair")),  # Mid-Air is HDF5
    ("torch", tuple(m for m in MODULES if not m.startswith("dsdtool.metrics"))),
])
def test_third_party_imports_stay_in_their_rooms(lib, allowed):
    bad = sorted(m for m in MODULES if lib in _third_party(m) and not m.startswith(allowed))
    assert not bad, f"{lib} imported outside its room: {', '.join(bad)}"


def test_no_module_is_too_big():
    sizes = {m: len(p.read_text(encoding="utf-8").splitlines()) for m, p in MODULES.items()}
    big = sorted(f"{m} ({n} lines)" for m, n in sizes.items() if n > MAX_MODULE_LINES)
    assert not big, f"modules over {MAX_MODULE_LINES} lines: {', '.join(big)}"


def test_no_print_below_the_command_line():
    bad = []
    for m, p in MODULES.items():
        if m.startswith(COMMAND_MODULES):
            continue
        for node in ast.walk(ast.parse(p.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Call) and getattr(node.func, "id", None) == "print":
                bad.append(f"{m}:{node.lineno}")
    assert not bad, "print() below the CLI (log or return instead): " + ", ".join(bad)


TOP_LEVEL = {"dsdtool", "dsdtool.cli", "dsdtool.__main__"}


def test_the_top_level_holds_no_loose_module():
    # The top level shows the pipeline: cli.py, __main__.py and packages (docs/architecture.md).
    loose = sorted(m for m, p in MODULES.items() if m.count(".") == 1 and p.name != "__init__.py"
                   and m not in TOP_LEVEL)
    assert not loose, "loose modules at the package's top level (move each into its package): " + ", ".join(loose)


def test_every_package_says_what_it_holds():
    silent = sorted(m for m, p in MODULES.items() if p.name == "__init__.py"
                    and not ast.get_docstring(ast.parse(p.read_text(encoding="utf-8"))))
    assert not silent, "packages whose __init__ has no docstring: " + ", ".join(silent)


# docs/architecture.md, "What each room may import": a room imports only rooms of a lower layer.
LAYERS = {"metrics": 1, "core": 1, "compute": 2, "data": 3, "models": 4, "cache": 5, "detectors": 6,
          "scoring": 7, "evaluation": 8, "stereo": 8, "uav": 8, "report": 9, "monitor": 9, "benchmark": 10,
          "commands": 11, "cli": 12, "__main__": 13}
# the two file formats a fit writes, which sit below the detectors although scoring/ holds them
ALLOWED_UP = {("detectors", "dsdtool.scoring.scores_file"), ("detectors", "dsdtool.scoring.thresholds")}


def _room(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else None


def test_rooms_import_only_lower_layers():
    bad = []
    for m, deps in import_graph().items():
        a = _room(m)
        for d in deps:
            b = _room(d)
            if a is None or b is None or a == b or (a, d) in ALLOWED_UP:
                continue
            if a not in LAYERS or b not in LAYERS:
                bad.append(f"{m} -> {d} (a room docs/architecture.md does not list)")
            elif LAYERS[b] >= LAYERS[a]:
                bad.append(f"{m} -> {d}")
    assert not bad, "imports against the layering of docs/architecture.md: " + "; ".join(sorted(bad))


TESTS = PKG.parent / "tests"


def test_tests_import_helpers_not_conftests_or_other_tests():
    """What tests share lives in tests/_helpers; a conftest holds fixtures, a test module tests."""
    bad = []
    for path in sorted(TESTS.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else []
            if isinstance(node, ast.ImportFrom):
                names = [("." * node.level) + (node.module or "")]
            for name in names:
                last = name.rsplit(".", 1)[-1]
                if last == "conftest" or (last.startswith("test_") and name.startswith(("tests.", "."))):
                    bad.append(f"{path.relative_to(TESTS.parent)}: imports {name}")
    assert not bad, "\n".join(bad)
