"""Several dsdtool commands in turn, in ONE torchrun job (one process-group start for them all).

    torchrun --standalone --nproc-per-node 2 tests/distributed/run_commands.py JOB.json

JOB.json: ``{"commands": [[ARG, ...], ...], "results": PATH}``. Every rank joins the process
group once and runs each command through the CLI inside it (the commands' own
``distributed.session`` leaves the group to this caller); rank 0 writes PATH after each command:
per command its argv and, per rank, the exit code and what it printed (the ``memtest`` dataset
registered, as in tests/_helpers/datasets.py's runner). The job stops at the
first command that fails on any rank (the ranks would disagree on what runs next).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def main(job_path: str) -> int:
    from typer.testing import CliRunner

    from dsdtool.cli import app
    from dsdtool.compute import distributed
    from tests._helpers.datasets import register
    from tests._helpers.reference import shorten_reference_speed

    register()  # the in-memory `memtest` dataset, as tests/_helpers/datasets.py's runner has it
    shorten_reference_speed()

    job = json.loads(Path(job_path).read_text())
    results = []
    with distributed.session("cpu") as dist:
        for argv in job["commands"]:
            res = CliRunner().invoke(app, [str(a) for a in argv])
            mine = {"exit_code": res.exit_code, "output": res.output}
            ranks = distributed.all_gather_object(mine)
            results.append({"argv": argv, "ranks": ranks})
            if dist.is_main:
                Path(job["results"]).write_text(json.dumps(results, indent=1) + "\n")
            if any(r["exit_code"] != 0 for r in ranks):
                return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
