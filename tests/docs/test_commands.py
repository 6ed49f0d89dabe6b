"""The checker of doc blocks that cannot run here (tests/docs/commands.py): it passes the real
commands and names what is wrong in a broken one."""

from __future__ import annotations

import pytest

from tests.docs.commands import check_block, commands

SOUND = """\
python3 -m venv .venv && source .venv/bin/activate
pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu   # CPU only
pip install -e ".[hf]"
#SBATCH --nodes 2
head=$(scontrol show hostnames "$SLURM_JOB_NODELIST" | head -n 1)
srun torchrun --nnodes 2 --nproc-per-node 4 --rdzv-backend c10d --rdzv-endpoint "$head:29500" \\
    -m dsdtool fit i2i --cache c.h5 --layer 3 --device cuda --amp bf16 --out i2i
dsdtool --help
make demo
python -m dsdtool.benchmark.reproduction --out r --seeds 0 --size bench --arithmetic avx
"""


def test_the_commands_of_a_block_are_split_as_the_shell_would():
    got = commands(SOUND)
    assert got[0] == ["python3", "-m", "venv", ".venv"] and got[1] == ["source", ".venv/bin/activate"]
    assert ["scontrol", "show", "hostnames", "$SLURM_JOB_NODELIST"] in got and ["head", "-n", "1"] in got
    srun = next(c for c in got if c[0] == "srun")
    assert srun[-2:] == ["--out", "i2i"] and "#SBATCH" not in sum(got, [])


def test_a_sound_block_passes():
    assert check_block(SOUND) == []


@pytest.mark.parametrize(("line", "wanted"), [
    ("dsdtool nocmd", "no command 'nocmd'"),
    ("dsdtool fit i2i --cache c.h5 --no-such 1", "No such option: --no-such"),
    ("dsdtool fit i2i --cache c.h5 --amp bf17", "'bf17' is not one of"),
    ("dsdtool fit i2i --cache c.h5 --batch-size many", "--batch-size"),
    ("dsdtool extract --root r", "missing --dataset"),
    ("dsdtool fit vae --cache c.h5 --decay-epochs 2", "--decay-epochs: does not apply to vae"),
    ("torchrun --standalone --nproc-per-node 4 -m dsdtool fit i2i --cache c.h5 --lr x", "--lr"),
    ("torchrun --nproc-per-node 4 --no-such-launcher-flag -m dsdtool doctor", "unrecognized arguments"),
    ("python -m dsdtool.benchmark.reproduction --seedz 0", "unrecognized arguments: --seedz"),
    ("make reproducton", "no target 'reproducton'"),
    ('pip install -e ".[gpu]"', "no extra 'gpu'"),
    ("pip install torch==2.12.0", "constraints.txt pins torch==2.13.0"),
    ("python -m pip install 'dsdtool[gpu]'", "no extra 'gpu'"),
    ("frobnicate --all", "no check for 'frobnicate'"),
])
def test_a_broken_command_is_named_with_what_is_wrong(line, wanted):
    problems = check_block(line + "\n")
    assert len(problems) == 1 and wanted in problems[0], problems
