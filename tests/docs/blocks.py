"""The fenced code blocks of README.md and docs/*.md, with their ``doc-test`` annotations.

An annotation is an HTML comment on its own line directly above a block's fence (several lines
may stack; each applies to that block only):

    <!-- doc-test: check (REASON) -->      not run, its commands checked against the project
                                           instead (tests/docs/commands.py); REASON is required (an
                                           install, a download, a GPU or cluster, hours of compute)
    <!-- doc-test: replace "OLD" "NEW" --> run with OLD replaced by NEW (OLD must occur)
    <!-- doc-test: exit N -->              the block shows a failure: it must exit with N
    <!-- doc-test: slow -->                a longer block (its test is marked slow)

Info strings: python/py run as Python; bash/sh/shell run under ``bash -euo pipefail``; console
runs its ``$ `` lines only (the rest is output). Everything else (text, json, toml, ...) is
shown, never run, and every block must name one.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
PYTHON = ("python", "py")
SHELL = ("bash", "sh", "shell", "console")

_FENCE = re.compile(r"^(\s*)(`{3,}|~{3,})\s*([^\s`]*)")
_NOTE = re.compile(r"^\s*<!--\s*doc-test:\s*(.*?)\s*-->\s*$")
_CHECK = re.compile(r"^check\s*\((.+)\)$")
_SKIP = re.compile(r"^skip\b")
_REPLACE = re.compile(r'^replace\s+"((?:[^"\\]|\\.)*)"\s+"((?:[^"\\]|\\.)*)"$')
_EXIT = re.compile(r"^exit\s+(\d+)$")


@dataclass
class Block:
    """One fenced block: ``page`` (repo-relative), ``line`` (of its opening fence, 1-based)."""

    page: str
    line: int
    info: str
    code: str
    check: str | None = None
    replace: list[tuple[str, str]] = field(default_factory=list)
    exit_code: int = 0
    slow: bool = False
    problems: list[str] = field(default_factory=list)

    @property
    def id(self) -> str:
        return f"{self.page}:{self.line}"

    @property
    def kind(self) -> str | None:
        lang = self.info.lower()
        return "python" if lang in PYTHON else "shell" if lang in SHELL else None

    def source(self) -> str:
        """The code as the test runs it: the replacements applied, a console's prompts only."""
        code = self.code
        for old, new in self.replace:
            code = code.replace(old, new)
        if self.info.lower() == "console":
            code = "\n".join(ln[2:] for ln in code.splitlines() if ln.startswith("$ "))
        return code


def _unescape(s: str) -> str:
    return s.replace('\\"', '"').replace("\\\\", "\\")


def _annotate(block: Block, notes: list[str]) -> None:
    for note in notes:
        if m := _CHECK.match(note):
            block.check = m.group(1).strip()
            if block.kind != "shell":
                block.problems.append("check (REASON) is for shell blocks: a Python block runs (replace what it reaches)")
        elif _SKIP.match(note):
            block.problems.append("skip: a block runs, or its commands are checked: check (REASON)")
        elif m := _REPLACE.match(note):
            old, new = _unescape(m.group(1)), _unescape(m.group(2))
            if old not in block.code:
                block.problems.append(f'replace "{old}": not in the block')
            block.replace.append((old, new))
        elif m := _EXIT.match(note):
            block.exit_code = int(m.group(1))
        elif note == "slow":
            block.slow = True
        else:
            block.problems.append(f"unknown doc-test annotation {note!r} (check (REASON), replace \"OLD\" \"NEW\", exit N, slow)")


def _page_name(path: Path) -> str:
    path = Path(path).resolve()
    return path.relative_to(REPO).as_posix() if path.is_relative_to(REPO) else path.name


def page_blocks(path: Path) -> list[Block]:
    """Every fenced block of one page, in page order."""
    lines = path.read_text(encoding="utf-8").splitlines()
    page = _page_name(path)
    blocks, i = [], 0
    while i < len(lines):
        m = _FENCE.match(lines[i])
        if not m:
            i += 1
            continue
        indent, fence, info = m.groups()
        end = i + 1
        while end < len(lines) and not re.match(rf"^\s*{re.escape(fence[0])}{{{len(fence)},}}\s*$", lines[end]):
            end += 1
        body = [ln[len(indent):] if ln.startswith(indent) else ln.lstrip() for ln in lines[i + 1:end]]
        block = Block(page, i + 1, info, "\n".join(body) + "\n")
        notes, j = [], i - 1
        while j >= 0 and (n := _NOTE.match(lines[j])):
            notes.insert(0, n.group(1))
            j -= 1
        _annotate(block, notes)
        blocks.append(block)
        i = end + 1
    return blocks


def indented_commands(path: Path) -> list[str]:
    """``PAGE:LINE`` of commands in indented (unfenced) code blocks: they would escape the tests."""
    lines = path.read_text(encoding="utf-8").splitlines()
    page, fenced, out = _page_name(path), set(), []
    for b in page_blocks(path):
        fenced.update(range(b.line, b.line + b.code.count("\n") + 2))
    for i, ln in enumerate(lines):
        if (i + 1 not in fenced and i and not lines[i - 1].strip()
                and re.match(r"^ {4,}(\$ |dsdtool |make |python |torchrun )", ln)):
            out.append(f"{page}:{i + 1}")
    return out


def doc_pages() -> list[Path]:
    return [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]


def all_blocks() -> list[Block]:
    return [b for p in doc_pages() for b in page_blocks(p)]
