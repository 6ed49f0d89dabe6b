"""Every Python and shell block of README.md and docs/*.md runs here, on the tiny synthetic world.

How (the annotations themselves: ``tests/docs/blocks.py``):

- Each fenced block with info string python/py or bash/sh/shell/console is one test, id
  ``PAGE:LINE`` (the line of its opening fence). Blocks of one page run in page order and share
  that page's state: its Python blocks one namespace (a module of their own), its shell blocks
  one working directory, in which the Python blocks run too. A test run alone (``-k``) first runs
  the page's earlier blocks. Each page is a test class, so ``--dist loadscope`` keeps a page on one
  worker.
- Shell blocks run as ``bash -euo pipefail -c BLOCK`` with the venv's bin (``dsdtool``) first on
  PATH, and must exit 0 (or the code of an ``exit N`` annotation).
- The working directory (``tests/docs/world.py``) holds the world at the paths the docs use:
  ``data/kitti_raw`` (KITTI raw), ``data/ddad`` (DDAD), ``data/kitti2015`` (KITTI 2015),
  ``weights/mono_640x192`` (a Monodepth2 folder in the released format), ``datasets/`` (the
  repo's), and the bundled KITTI split names (eigen, eigen_zhou_train, ...) read as lists of the
  synthetic frames (the world's ``bin/dsdtool`` in shell blocks, :func:`bundled_splits_here` in
  Python blocks). The world is written once per session. Its ``bin/dsdtool`` forks each call
  from a server that imported the CLI once (``tests/docs/forkserver.py``): the same process a
  fresh ``dsdtool`` is, without two seconds of imports per call.
- What would run long or cannot run here says so on the line above its block, visibly in the
  page's source: ``replace "OLD" "NEW"`` (e.g. a smaller size, or the model hub's name by a
  local folder), ``check (REASON)`` (installs, downloads, GPUs and clusters, hours of compute:
  the block is not run, its commands are checked against the CLI, the Makefile, pyproject.toml
  and constraints.txt by ``tests/docs/commands.py``), ``slow`` (marked ``pytest.mark.slow``; a
  block after a slow one on its page is slow too, since it may use its outputs).
- Blocks that only show output or a format use a non-executed info string (text, json, ...);
  every block names one, and a command in an indented (unfenced) block is refused, since it
  would escape these tests. The checked blocks are listed by ``test_checked_blocks_are_few_and_each_says_why``.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import types
from pathlib import Path

import pytest

from tests.docs.blocks import REPO, Block, all_blocks, doc_pages, indented_commands, page_blocks
from tests.docs.commands import check_block
from tests.docs.world import build_world, bundled_splits_here, cli_server, prepare_page

MAX_CHECKED = 15
SHELL_TIMEOUT_S = 900
VENV_BIN = Path(sys.executable).parent


def _executed(page: str) -> list[Block]:
    blocks = [b for b in page_blocks(REPO / page) if b.kind]
    slow = False
    for b in blocks:  # a block after a slow one may use its outputs: it is slow too
        slow = slow or (b.slow and not b.check)
        b.slow = slow
    return blocks


@pytest.fixture(scope="session")
def doc_world(tmp_path_factory):
    world = build_world(tmp_path_factory.mktemp("doc_world"))
    with cli_server(world, {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}):
        yield world


class PageState:
    def __init__(self, page: str, work: Path, world: Path):
        self.page, self.work, self.world = page, work, world
        self.blocks = _executed(page)
        self.done = 0  # blocks[:done] have run (or were checked: they do not run)
        self.failed: str | None = None
        self.module = types.ModuleType("doc_" + re.sub(r"\W", "_", Path(page).stem))

    def env(self) -> dict:
        path = os.pathsep.join([str(self.world / "bin"), str(VENV_BIN), os.environ.get("PATH", "")])
        return {**os.environ, "PATH": path, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}

    def run_through(self, target: Block) -> None:
        stop = next(i for i, b in enumerate(self.blocks) if b.line == target.line) + 1
        while self.done < stop:
            block = self.blocks[self.done]
            if not block.check:
                if self.failed:
                    pytest.fail(f"{block.id}: not run, the earlier block {self.failed} of its page failed")
                try:
                    self._run(block)
                except BaseException:
                    self.failed = block.id
                    raise
            self.done += 1

    def _run(self, block: Block) -> None:
        if block.kind == "shell":
            r = subprocess.run(["bash", "-euo", "pipefail", "-c", block.source()], cwd=self.work, env=self.env(),
                               capture_output=True, text=True, timeout=SHELL_TIMEOUT_S)
            assert r.returncode == block.exit_code, (
                f"{block.id}: exit {r.returncode}, expected {block.exit_code}\n--- block ---\n{block.source()}"
                f"--- stdout ---\n{r.stdout[-4000:]}\n--- stderr ---\n{r.stderr[-4000:]}")
            return
        assert block.exit_code == 0, f"{block.id}: 'exit N' is for shell blocks"
        old_cwd = Path.cwd()
        sys.modules[self.module.__name__] = self.module  # dataclasses and pickling look modules up by name
        os.chdir(self.work)
        try:
            with bundled_splits_here(self.world):
                exec(compile(block.source(), block.id, "exec"), self.module.__dict__)
        finally:
            os.chdir(old_cwd)


@pytest.fixture(scope="class")
def page_state(request, doc_world, tmp_path_factory):
    from dsdtool.data.base import DATASETS, dataset_names
    from dsdtool.detectors.registry import DETECTORS

    page = request.cls.page
    dataset_names()  # the format modules register on first use: the snapshot must hold them
    registries = [(reg, dict(reg)) for reg in (DATASETS, DETECTORS)]
    work = prepare_page(tmp_path_factory.mktemp("doc_page"), doc_world, page, REPO)
    state = PageState(page, work, doc_world)
    yield state
    for reg, before in registries:  # a page's blocks may register a dataset or a detector
        reg.clear()
        reg.update(before)
    sys.modules.pop(state.module.__name__, None)


class _Page:
    page = ""

    def test_block(self, block: Block, request):
        assert not block.problems, f"{block.id}: " + "; ".join(block.problems)
        if block.check:  # not run here (its reason is on the page): its commands checked, no world needed
            problems = check_block(block.source())
            assert not problems, f"{block.id} (check: {block.check}):\n" + "\n".join(problems)
            return
        page_state: PageState = request.getfixturevalue("page_state")
        page_state.run_through(block)


def pytest_generate_tests(metafunc):
    if "block" in metafunc.fixturenames:
        blocks = _executed(metafunc.cls.page)
        metafunc.parametrize("block", [pytest.param(b, id=b.id, marks=[pytest.mark.slow] if b.slow else [])
                                       for b in blocks])


for _path in doc_pages():
    _page = _path.relative_to(REPO).as_posix()
    if any(b.kind for b in page_blocks(_path)):
        _name = "Test_" + re.sub(r"\W", "_", _page.removesuffix(".md"))
        globals()[_name] = type(_name, (_Page,), {"page": _page})


# --- the pages' blocks as a whole ------------------------------------------------------------


def test_every_block_names_its_language_and_its_annotations_parse():
    bad = [f"{b.id}: a fence without an info string (python, bash, text, json, ...)" for b in all_blocks() if not b.info]
    bad += [f"{b.id}: {p}" for b in all_blocks() for p in b.problems]
    bad += [f"{i}: a command in an indented block; fence it (```bash) so that it runs here"
            for page in doc_pages() for i in indented_commands(page)]
    bad += [f"{b.id}: a doc-test annotation on a block that is not run ({b.info})"
            for b in all_blocks() if not b.kind and (b.check or b.replace or b.exit_code or b.slow)]
    assert not bad, "\n".join(bad)


def test_checked_blocks_are_few_and_each_says_why():
    checked = [(b.id, b.check) for b in all_blocks() if b.kind and b.check is not None]
    listing = "\n".join(f"  {i}: {why}" for i, why in checked)
    assert all(why.strip() for _, why in checked), listing
    assert len(checked) <= MAX_CHECKED, f"{len(checked)} doc blocks checked, not run (at most {MAX_CHECKED}):\n{listing}"
    print(f"doc blocks checked, not run ({len(checked)}):\n{listing}")


def test_the_world_has_what_the_docs_name(doc_world):
    for rel in ("data/kitti_raw", "data/ddad", "data/kitti2015", "weights/mono_640x192/encoder.pth",
                "splits/kitti/eigen/test_files.txt"):
        assert (doc_world / rel).exists(), rel


def test_the_readme_stays_a_five_minute_read():
    words = len((REPO / "README.md").read_text(encoding="utf-8").split())
    assert words <= 1600, f"README.md has {words} words (at most 1,600: the rest belongs in docs/)"
