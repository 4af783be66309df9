"""A trained run's checkpoint on other test data: `python -m sn.evaluate <run> [data overrides ...]`.

    python -m sn.evaluate outputs/temporal/dirac/<time> data.test_sources=[cow,elk]
    python -m sn.evaluate outputs/correspondence/dirac/<time> data.vertices=1000,2000   # one per value
    python -m sn.evaluate --sweep outputs/temporal/multirun/<time> data.source_edge_length=0.02

The run's own config (`.hydra/config.yaml`) describes its test data; the overrides change keys of
its data group only (Hydra's syntax: a comma-separated value gives one evaluation per value). An
override of anything else (the model, the task, training) is refused with its key named: the
checkpoint was trained with those. Each evaluation goes to `<run>/evaluations/<name>/results.json`,
named by its overrides, with the overrides recorded in it; the run's own results.json is never
touched. `sn.report` shows the evaluations beside the clean test (its robustness table).

    python -m sn.evaluate <run> perturb=remesh,noise,rotation,decimate
    python -m sn.evaluate <run> perturb=noise perturb.sigma=0.5

`perturb=<name>` (conf/perturb/) perturbs the test meshes only (sn.geometry.perturb): a new
connectivity, decimation, noise along the normals or a rigid motion, with its ground truth carried
along; `perturb.<key>=<value>` sets its parameters. The evaluation records the perturbation, and the
task's predictors that need no learning on the same perturbed test set.

    python -m sn.evaluate <run> --batch-statistics

`--batch-statistics` normalises each test batch by its own BatchNorm statistics instead of the
running ones learnt in training (named `batch-statistics` among the evaluations), as a run of
`test_statistics=batch` tests and the authors' code tests Table 1 (one implementation,
sn.tasks.statistics.batch_statistics): where it helps much, the test error comes from the running
statistics, e.g. a vertex whose Δ or D entries lie far outside the training batches', not from
the weights. An evaluation without flags tests as the run did, by its own test_statistics.

    python -m sn.evaluate <run> --recomputed-statistics 100

`--recomputed-statistics N` recomputes the running statistics with the final weights, as the plain
average over the first N batches of the run's own training data (data overrides change the test
only), then tests in evaluation mode (named `recomputed-statistics-N`): where it helps much, the
running statistics lagged behind weights that were still moving at the end of training (the
training curve is still falling), and the test measured that lag. The checkpoint is not changed.
"""

from __future__ import annotations

import argparse
import importlib.resources
import itertools
import shlex
import signal
import sys
from collections.abc import Sequence
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from sn.errors import ConfigError, UserError
from sn.predict import check_statistics_batches, evaluate, evaluation_trainer, load_run
from sn.runs import RUN_CONFIG, claimed, resolved_checked, run_config
from sn.tasks.capabilities import no_learning_of
from sn.tasks.statistics import batch_norms, recompute_running_statistics
from sn.geometry.perturb import Perturbation
from sn.report import AS_TRAINED, EVALUATIONS, find_runs
from sn.checkpoints import CHECKPOINT
from sn.config import build_data, config_group, instantiate
from sn.names import safe_path_part, short_name
from sn.runs import CONFIG_MODULE
from sn.signals import sigterm_raises

PERTURB = "perturb"  # the config group of perturbations (conf/perturb/)
BATCH_STATISTICS = "batch-statistics"  # the name part of an evaluation with --batch-statistics
RECOMPUTED_STATISTICS = "recomputed-statistics-{}"  # ... with --recomputed-statistics N


def parse_overrides(overrides: Sequence[str]) -> list[list[tuple[str, object, str]]]:
    """Every combination of the overrides' values (a sweep override gives one per value), each a list
    of (key, value, its text); ConfigError for a key outside `data.`."""
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.errors import HydraException

    try:
        parsed = OverridesParser.create().parse_overrides(list(overrides))
    except HydraException as err:
        raise ConfigError(f"cannot read the overrides {' '.join(overrides)}: {err}") from None
    choices = []
    for override in parsed:
        key = override.key_or_group
        if key == PERTURB or key.startswith(PERTURB + "."):
            if override.package or override.is_add() or override.is_force_add() or override.is_delete():
                raise ConfigError(f"{override.input_line}: give perturb=<name> and perturb.<key>=<value>")
        elif key.startswith("data.") and (override.is_add() or override.is_force_add() or override.is_delete()):
            raise ConfigError(
                f"{override.input_line}: sn.evaluate replaces keys that the run's data config has "
                f"(data.<key>=<value>); it neither adds nor removes them"
            )
        if override.get_key_element() != key or not key.startswith(("data.", PERTURB)) or override.package:
            raise ConfigError(
                f"{override.input_line}: sn.evaluate changes the test data only (data.<key>=<value>, "
                "perturb=<name>); the model, the task and the training are the checkpoint's own"
            )
        values = list(override.sweep_iterator()) if override.is_sweep_override() else [override.value()]
        choices.append([(key, value, f"{key}={_text(value)}") for value in values])
    return [list(combination) for combination in itertools.product(*choices)]


def _text(value) -> str:
    if isinstance(value, list):
        return "[" + ",".join(_text(v) for v in value) + "]"
    return str(value)


def perturbation(overrides: Sequence[tuple[str, object, str]]) -> Perturbation | None:
    """The perturbation that `perturb=<name>` and `perturb.<key>=<value>` describe (conf/perturb/<name>.yaml
    with those keys replaced), or None."""
    names = [value for key, value, _ in overrides if key == PERTURB]
    keys = [(key, value, text) for key, value, text in overrides if key.startswith(PERTURB + ".")]
    if not names:
        if keys:
            raise ConfigError(f"{keys[0][2]}: choose a perturbation first, perturb=<{'|'.join(perturbations())}>")
        return None
    name = str(names[-1])
    if name not in perturbations():
        raise ConfigError(f"perturb={name}: no such perturbation; choose one of {', '.join(perturbations())}")
    node = OmegaConf.load(str(importlib.resources.files(CONFIG_MODULE) / PERTURB / f"{name}.yaml"))
    for key, value, text in keys:
        field = key.removeprefix(PERTURB + ".")
        if field not in node or field == "_target_":
            known = ", ".join(k for k in node if k != "_target_")
            raise ConfigError(f"{text}: perturb={name} has no key {field}; it has perturb.{{{known}}}")
        node[field] = value
    return instantiate(node, PERTURB)


def perturbations() -> list[str]:
    """The perturbations of conf/perturb/, by name."""
    return config_group(PERTURB)


def check_test_overrides(cfg, overrides: Sequence[tuple[str, object, str]]) -> None:
    """ConfigError for a data override that would not change the test (the data module's declared
    TRAINING_ONLY_KEYS), or that would change what the checkpoint's outputs mean (CHECKPOINT_KEYS)."""
    from hydra.utils import get_class

    module = get_class(cfg.data._target_)  # one of sn's own: sn.runs.run_config checked it
    for key, value, text in overrides:
        if not key.startswith("data."):
            continue
        top = key.split(".")[1]
        if top in module.TRAINING_ONLY_KEYS:
            raise ConfigError(
                f"{text}: data.{top} changes what training sees, never the test, so this evaluation would "
                "measure the run's own test again under another name; change keys of the test data"
            )
        trained = OmegaConf.to_container(cfg.data, resolve=True).get(top)
        if top in module.CHECKPOINT_KEYS and _text(value) != _text(trained):
            raise ConfigError(
                f"{text}: the checkpoint's outputs stand for data.{top}={_text(trained)}, in that order, so "
                f"another data.{top} would score them against other meanings; keep data.{top} and change "
                "other keys of the test data"
            )


def evaluation_config(cfg, overrides: Sequence[tuple[str, object, str]]):
    """The run's config with data keys replaced; ConfigError naming a key the data group lacks."""
    cfg = cfg.copy()
    for key, value, text in overrides:
        if not key.startswith("data."):
            continue
        parent, _, name = key.rpartition(".")
        node = OmegaConf.select(cfg, parent)
        if node is None or name not in node:
            known = ", ".join(sorted(k for k in cfg.data if not k.startswith("_")))
            raise ConfigError(f"{text}: the run's data config has no key {key}; it has data.{{{known}}}")
        OmegaConf.update(cfg, key, value, merge=False)
    return cfg


def evaluate_run(
    run: Path,
    overrides: Sequence[tuple[str, object, str]],
    force: bool = False,
    batch_statistics: bool = False,
    recomputed_statistics: int | None = None,
) -> Path:
    """One evaluation of `run` (see the module's docstring): the path of its results.json."""
    if batch_statistics and recomputed_statistics is not None:
        raise ConfigError(
            "--batch-statistics and --recomputed-statistics exclude each other: the first normalises by "
            "each test batch, the second by statistics recomputed on training batches; give one"
        )
    if recomputed_statistics is not None:
        check_statistics_batches(recomputed_statistics)
    trained_cfg, task, checkpoint, steps = load_run(run)
    if (batch_statistics or recomputed_statistics is not None) and not batch_norms(task):
        flag = "--batch-statistics" if batch_statistics else "--recomputed-statistics"
        raise ConfigError(
            f"{run}: its model has no BatchNorm (model.norm={trained_cfg.model.get('norm')}), so {flag} "
            "would change nothing; evaluate it without the flag"
        )
    check_test_overrides(trained_cfg, overrides)
    cfg = evaluation_config(trained_cfg, overrides)
    texts = [text for _, _, text in overrides] + ([BATCH_STATISTICS] if batch_statistics else [])
    if recomputed_statistics is not None:
        texts.append(RECOMPUTED_STATISTICS.format(recomputed_statistics))
    name = short_name(safe_path_part(",".join(texts))) if texts else AS_TRAINED  # the overrides are recorded
    perturbing = perturbation(overrides)
    resolved_checked(cfg, run / RUN_CONFIG)  # what the data overrides made of it is checked again
    # Claimed now, so that of two evaluations of the same name at once, the second is refused; one
    # without its results.json was interrupted, and is reclaimed.
    with claimed(run, Path(EVALUATIONS) / name, force, "an evaluation", complete="results.json") as out:
        datamodule = build_data(cfg, task)
        if recomputed_statistics is None or overrides:
            datamodule.test_only()  # the training sources are read only to recompute statistics
        if perturbing is not None:
            datamodule.perturb_test(perturbing)
        datamodule.prepare_data()
        datamodule.setup()
        # As the run tested, unless a flag says otherwise: a run of test_statistics=batch tests by
        # each batch's own statistics again (its checkpoint holds training's running ones).
        by_batch = batch_statistics or (recomputed_statistics is None and cfg.get("test_statistics") == "batch")
        by_batch = by_batch and bool(batch_norms(task))
        trainer = evaluation_trainer(cfg, by_batch)
        record = {"run": str(run), "name": name, "overrides": [text for _, _, text in overrides]}
        if by_batch:
            record.update(batch_statistics=True, test_batch_size=datamodule.batch_size)
        if recomputed_statistics is not None:
            # From the run's own training batches, as it trained: data overrides (the batch size, say)
            # and perturbations apply to the test only.
            training = datamodule if not overrides else build_data(trained_cfg, task)
            training.prepare_data()
            training.setup()
            record["recomputed_statistics"] = recompute_running_statistics(
                task,
                training.statistics_loader(int(cfg.seed)),
                recomputed_statistics,
                int(cfg.seed),
                trainer.precision_plugin.forward_context,  # at the run's own precision, as it trained
            )
        if perturbing is not None:
            record["perturbation"] = perturbing.record()
        return evaluate(
            trainer,
            task,
            datamodule,
            checkpoint,
            steps,
            out,
            evaluation=record,
            no_learning=task.no_learning_results(datamodule) if no_learning_of(task) else {},
        )


class Terminated(Exception):
    """A SIGTERM while an evaluation ran."""


def plan_lines(path: Path, extra: Sequence[str]) -> list[list[str]]:
    """The evaluations of a sweep file (`evaluations:`, a list of override lines), each with `extra`."""
    import yaml

    try:
        plan = OmegaConf.load(path)
    except (OSError, ValueError, yaml.YAMLError) as err:
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise ConfigError(f"--plan {path}: cannot read it as YAML ({first})") from None
    entries = plan.get("evaluations") if isinstance(plan, DictConfig) else None
    if not entries or not all(isinstance(e, str) for e in entries):
        raise ConfigError(f"--plan {path}: give `evaluations:`, a list of override lines such as 'perturb=noise'")
    return [[*shlex.split(entry), *extra] for entry in entries]


def run_folders(run: Path | None, sweep: Path | None) -> list[Path]:
    if (run is None) == (sweep is None):
        raise ConfigError("give one run folder, or --sweep <folder of runs>")
    if run is not None:
        return [run]
    found = [r.folder for r in find_runs([sweep]) if (r.folder / CHECKPOINT).is_file()]
    if not found:
        raise ConfigError(f"--sweep {sweep}: no run below it has a checkpoint")
    return found


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m sn.evaluate", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("run", type=Path, nargs="?", help="a run folder (holding .hydra/ and checkpoints/)")
    parser.add_argument("overrides", nargs="*", help="data overrides, as for python -m sn.run")
    parser.add_argument("--sweep", type=Path, help="evaluate every run with a checkpoint below this folder")
    parser.add_argument("--force", action="store_true", help="overwrite an earlier evaluation of the same name")
    parser.add_argument(
        "--batch-statistics",
        action="store_true",
        help="normalise each test batch by its own BatchNorm statistics, not the running ones (a diagnosis)",
    )
    parser.add_argument(
        "--recomputed-statistics",
        type=int,
        metavar="N",
        help="recompute BatchNorm's running statistics with the final weights over N training batches (a diagnosis)",
    )
    parser.add_argument(
        "--plan", type=Path, help="a sweep file (sweeps/*_robustness.yaml): its evaluations, one override line each"
    )
    # Intermixed: flags may come after overrides and before them (`<run> --batch-statistics data.x=1`).
    args = parser.parse_intermixed_args(argv)
    overrides = list(args.overrides)
    if args.sweep is not None and args.run is not None and "=" in str(args.run):
        overrides.insert(0, str(args.run))  # with --sweep, the first positional is an override
        args.run = None
    try:
        lines = [overrides] if args.plan is None else plan_lines(args.plan, overrides)
        combinations = [combination for line in lines for combination in parse_overrides(line)]
        runs = run_folders(args.run, args.sweep)
        for combination in combinations:  # every perturbation of the plan, before anything runs
            perturbation(combination)
    except UserError as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(1)
    # A refused run (its config, or one of its evaluations) is named, and the others go on.
    refused = []
    for run in [run for run in runs if _plan_fits(run, combinations, refused)]:
        for combination in combinations:
            try:
                # A SIGTERM ends the evaluation as an error, which removes its folder (sn.runs.claimed).
                with sigterm_raises(Terminated):
                    print(evaluate_run(run, combination, args.force, args.batch_statistics, args.recomputed_statistics))
            except Terminated as err:
                print(f"error: {run}: {err} during its evaluation; its unfinished folder was removed", file=sys.stderr)
                sys.exit(128 + signal.SIGTERM)
            except UserError as err:
                refused.append((run, err))
    for run, err in refused:
        print(f"error: {run}: {err}" if args.sweep is not None else f"error: {err}", file=sys.stderr)
    if refused:
        if args.sweep is not None:
            print(f"error: {len({r for r, _ in refused})} of the {len(runs)} runs refused (above)", file=sys.stderr)
        sys.exit(1)


def _plan_fits(run: Path, combinations, refused: list) -> bool:
    """Whether every evaluation of the plan can be made of `run` (its config read, every override a
    key of its test data), checked before any runs; else the reason is added to `refused`."""
    try:
        cfg = run_config(run)
        for combination in combinations:
            check_test_overrides(cfg, combination)
            evaluation_config(cfg, combination)
    except UserError as err:
        refused.append((run, err))
        return False
    return True


if __name__ == "__main__":
    main(sys.argv[1:])
