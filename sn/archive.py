"""`python -m sn.archive SWEEP DEST`: a sweep's records, small enough to commit, for a table that
pools runs trained in different sessions (a sweep run seed by seed, whose outputs/ folders do not
outlive their session).

For each run folder below SWEEP (one with .hydra/overrides.yaml) it copies what sn.report reads:
results.json or failed.json, .hydra/config.yaml and overrides.yaml, each evaluation's
results.json (the robustness table), and the TensorBoard scalars (the curves behind "Still
improving?"), rewritten into one events file without the images and checkpoints that make a run
folder megabytes. `python -m sn.report DEST` then reads them as it reads the run folders, but
draws no figure (that needs checkpoints). The run folders are untrusted input (sn.runs): no
symbolic link in one is followed, and the archive is written only inside DEST, into folders it
makes.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import stat
from pathlib import Path

from sn.report import EVALUATIONS, events_folder
from sn.runs import RUN_CONFIG, RunFolderError, check_destination, claimed, write_file
from sn.checkpoints import CHECKPOINT

RECORDS = ("results.json", "failed.json", str(RUN_CONFIG), ".hydra/overrides.yaml")


def _no_link_on_the_way(path: Path, top: Path) -> None:
    here = top
    for part in path.relative_to(top).parts:
        here = here / part
        if here.is_symlink():
            raise RunFolderError(f"{here}: a symbolic link in a run folder; sn.archive follows none")


def _plain_file(path: Path, top: Path) -> bool:
    """Whether `path` exists, as a regular file reached from `top` through no symbolic link: an
    error if a link is on the way or the file is not regular (a FIFO or device would hang a read)."""
    _no_link_on_the_way(path, top)
    if not path.exists():
        return False
    if not stat.S_ISREG(os.lstat(path).st_mode):
        raise RunFolderError(f"{path}: not a regular file; sn.archive reads only regular files from a run folder")
    return True


def _plain_folder(path: Path, top: Path) -> bool:
    """Whether `path` is a folder reached from `top` through no symbolic link (an error if one is)."""
    _no_link_on_the_way(path, top)
    return path.is_dir()


def _records(run: Path, top: Path) -> list[str]:
    """The run's records that exist, relative to it: RECORDS and each evaluation's results.json
    (sn.report's robustness table), every one checked by _plain_file."""
    names = [name for name in RECORDS if _plain_file(run / name, top)]
    evaluations = run / EVALUATIONS
    if _plain_folder(evaluations, top):
        for folder in sorted(evaluations.iterdir()):
            if _plain_folder(folder, top) and _plain_file(folder / "results.json", top):
                names.append(str((folder / "results.json").relative_to(run)))
    return names


def _events_folder(run: Path, top: Path) -> Path | None:
    """sn.report's events folder of the run, or None where it holds no events. TensorBoard reads
    every file with 'tfevents' in its name there, so each of those is checked by _plain_file."""
    folder = events_folder(run)
    if not _plain_folder(folder, top):
        return None
    files = [path for path in folder.iterdir() if "tfevents" in path.name]
    for path in files:
        _plain_file(path, top)
    return folder if files else None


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


def _copies(runs: list[Path], top: Path) -> dict[Path, Path]:
    """{run: the run it is a copy of} for each run whose results.json equals another's: an archive
    kept inside the sweep holds copies, which are not runs of their own. Of equal ones the run kept
    is the first with a checkpoint (an archive holds none), else the first."""
    import hashlib

    alike: dict[str, list[Path]] = {}
    for run in runs:
        results = run / "results.json"
        if _plain_file(results, top):
            alike.setdefault(hashlib.sha256(results.read_bytes()).hexdigest(), []).append(run)
    copies = {}
    for group in alike.values():
        kept = min(group, key=lambda r: not (r / CHECKPOINT).is_file())
        copies |= {run: kept for run in group if run != kept}
    return copies


def archive(sweep: Path, dest: Path, force: bool = False, say=print) -> list[tuple[Path, int]]:
    """Copy the records of every run below `sweep` into the same relative folder below `dest` (a run
    folder given as `sweep` into dest/<its name>);
    (run folder, scalar points kept) for each. Each run's folder in `dest` is made by this call
    (an earlier one refused unless `force`), through real folders only, and every folder made is
    removed again if anything fails, so that a failure leaves no part-archive. A run that is a copy
    of another below `sweep` (the same results.json) is skipped, and `say` names it."""
    check_destination(dest, "DEST")
    if not sweep.is_dir():
        raise RunFolderError(f"{sweep} is not a folder; give a sweep folder or a run folder")
    sweep, kept = sweep.resolve(), []
    if dest.resolve() == sweep or dest.resolve().is_relative_to(sweep):
        raise RunFolderError(
            f"DEST {dest} lies inside {sweep}: the archive's copies would then be found as runs of the sweep "
            "(sn.report would count each twice); give a folder outside it"
        )
    runs = sorted(path.parent.parent for path in sweep.rglob(".hydra/overrides.yaml"))
    if not runs:
        raise RunFolderError(f"{sweep}: no run folders (with .hydra/overrides.yaml) below it")
    copies = _copies(runs, sweep)
    for run, original in copies.items():
        say(f"{run}: skipped, a copy of {original} (the same results.json)")
    runs = [run for run in runs if run not in copies]
    plans = [(run, _records(run, sweep), _events_folder(run, sweep)) for run in runs]  # all checked first
    # A run folder given alone goes into dest under its own name, beside the runs archived before.
    named = sweep.parent if runs == [sweep] else sweep
    with contextlib.ExitStack() as made:
        targets = [
            made.enter_context(claimed(dest, run.relative_to(named), force, "an archived run")) for run, _, _ in plans
        ]
        for (run, records, events), target in zip(plans, targets):
            for name in records:
                write_file(target, name, (run / name).read_bytes())
            kept.append((run, 0 if events is None else _copy_scalars(events, target)))
    return kept


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="python -m sn.archive", description=__doc__.split("\n\n")[0])
    parser.add_argument("sweep", type=Path, help="a sweep folder (or one run folder)")
    parser.add_argument("dest", type=Path, help="a folder for the records, e.g. docs/results/runs/<sweep>")
    parser.add_argument("--force", action="store_true", help="replace runs archived there before")
    args = parser.parse_args(argv)
    try:
        kept = archive(args.sweep, args.dest, args.force)
    except RunFolderError as err:
        raise SystemExit(f"error: {err}") from None
    for run, points in kept:
        print(f"{run.name}: records and {points} scalar points")
    print(f"archived {len(kept)} runs into {args.dest}; read them with: python -m sn.report {args.dest}")


if __name__ == "__main__":
    main()
