"""What the test data give away without learning, and where the models' error lies:
`python -m sn.diagnose [task=...] [--checkpoint PATH ...] [--figure PNG] [--json] [overrides ...]`

    python -m sn.diagnose experiment=quick --checkpoint outputs/temporal/mlp/<time>/checkpoints/last.ckpt
    python -m sn.diagnose task=correspondence experiment=quick --figure family.png

It runs the configured task's own diagnosis (`Diagnoses.diagnose`, sn.tasks.capabilities) on the
configured data, generated first if missing; each task's docstring of `diagnose` says what it measures.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from hydra.utils import get_class

from sn.errors import UserError
from sn.tasks.capabilities import Diagnoses, require
from sn.checkpoints import load_checkpoint
from sn.config import build_task, instantiate, load_config


def diagnose(overrides: list[str], checkpoints: list[str], figure: str | None = None) -> dict:
    return diagnosis(overrides, checkpoints, figure)[1]


def diagnosis(overrides: list[str], checkpoints: list[str], figure: str | None = None) -> tuple[type, dict]:
    """The configured task's class and its diagnosis of the configured data."""
    cfg = load_config(overrides)
    task = get_class(cfg.task._target_)
    require(task, Diagnoses)
    for path in checkpoints:  # read by sn's weights-only reader first: a crafted one is its one message
        if Path(path).is_file():
            load_checkpoint(path, mmap=True)
    datamodule = instantiate(cfg.data, "data")
    # The inputs the configured task reads (a correspondence task's heat kernel signature), so that
    # the predictors that need them are measured too.
    datamodule.request_inputs(build_task(cfg).required_inputs)
    return task, task.diagnose(datamodule, checkpoints, figure)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m sn.diagnose", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--checkpoint", action="append", default=[], help="a trained run's checkpoint")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--figure", help="write the task's picture of its data (a PNG), where it draws one")
    parser.add_argument("overrides", nargs="*", help="config overrides, as for python -m sn.run")
    args = parser.parse_args(argv)
    try:
        task, report = diagnosis(args.overrides, args.checkpoint, args.figure)
    except UserError as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(1)
    print(json.dumps(report, default=float) if args.json else task.diagnosis_text(report))


if __name__ == "__main__":
    main(sys.argv[1:])
