"""`python -m sn.archive SWEEP DEST`: a sweep's records, small enough to commit, for a table that
pools runs trained in different sessions (a sweep run seed by seed, whose outputs/ folders do not
outlive their session).

For each run folder below SWEEP (one with .hydra/overrides.yaml) it copies what sn.report reads:
results.json or failed.json, .hydra/config.yaml and overrides.yaml, and the TensorBoard scalars
(the curves behind "Still improving?"), rewritten into one events file without the images and
checkpoints that make a run folder megabytes. `python -m sn.report DEST` then reads them as it
reads the run folders. The run folders are untrusted input (sn.runs): no symbolic link in one is
followed, and the archive is written only inside DEST, into folders it makes.
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

from sn.runs import RUN_CONFIG, RunFolderError

RECORDS = ("results.json", "failed.json", str(RUN_CONFIG), ".hydra/overrides.yaml")


def _plain_file(path: Path, top: Path) -> bool:
    """Whether `path` is a regular file reached from `top` through no symbolic link (an error if
    one is on the way)."""
    here = top
    for part in path.relative_to(top).parts:
        here = here / part
        if here.is_symlink():
            raise RunFolderError(f"{here}: a symbolic link in a run folder; sn.archive follows none")
    return path.is_file()


def _events_folder(run: Path) -> Path | None:
    """Where the run's TensorBoard events are (runs trained before issue 36 wrote them to
    tensorboard/, as sn.report.logged_losses reads them), or None."""
    for folder in (run, run / "tensorboard"):
        files = sorted(folder.glob("events.out.tfevents.*"))
        if files:
            for path in files:
                _plain_file(path, run)
            return folder
    return None


def _copy_scalars(events_folder: Path, target: Path) -> int:
    """Every scalar point of a run's TensorBoard events, with its step and wall time, into one
    events file in `target`; the number of points."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    from torch.utils.tensorboard import SummaryWriter

    events = EventAccumulator(str(events_folder), size_guidance={"scalars": 0, "images": 1, "tensors": 1})
    events.Reload()
    points = 0
    writer = SummaryWriter(str(target))
    try:
        for tag in events.Tags()["scalars"]:
            for event in events.Scalars(tag):
                writer.add_scalar(tag, event.value, event.step, walltime=event.wall_time)
                points += 1
    finally:
        writer.close()
    return points


def archive(sweep: Path, dest: Path) -> list[tuple[Path, int]]:
    """Copy the records of every run below `sweep` into the same relative folder below `dest`;
    (run folder, scalar points kept) for each."""
    sweep, kept = sweep.resolve(), []
    runs = sorted(path.parent.parent for path in sweep.rglob(".hydra/overrides.yaml"))
    if not runs:
        raise RunFolderError(f"{sweep}: no run folders (with .hydra/overrides.yaml) below it")
    targets = [dest / run.relative_to(sweep) for run in runs]
    # Everything checked before anything is written, so that a refusal leaves no part-archive.
    for target in targets:
        if target.exists():
            raise RunFolderError(f"{target} exists: archive into a new folder, or remove it first")
    plans = [([name for name in RECORDS if _plain_file(run / name, sweep)], _events_folder(run)) for run in runs]
    for run, target, (records, events) in zip(runs, targets, plans):
        (target / ".hydra").mkdir(parents=True)
        for name in records:
            shutil.copyfile(run / name, target / name, follow_symlinks=False)
        kept.append((run, 0 if events is None else _copy_scalars(events, target)))
    return kept


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="python -m sn.archive", description=__doc__.split("\n\n")[0])
    parser.add_argument("sweep", type=Path, help="a sweep folder (or one run folder)")
    parser.add_argument("dest", type=Path, help="a new folder for the records, e.g. docs/results/runs/<sweep>")
    args = parser.parse_args(argv)
    try:
        kept = archive(args.sweep, args.dest)
    except RunFolderError as err:
        raise SystemExit(f"error: {err}") from None
    for run, points in kept:
        print(f"{run.name}: records and {points} scalar points")
    print(f"archived {len(kept)} runs into {args.dest}; read them with: python -m sn.report {args.dest}")


if __name__ == "__main__":
    main()
