"""Tables and figures from finished runs: `python -m sn.report <sweep or run folder> [...]`.

Every run folder below the given folders (one holding `.hydra/overrides.yaml`) is read: its
`results.json` when it finished, its `failed.json` when it failed, neither when it is unfinished.
Runs that differ only in `seed` form one row, with the mean (std) over seeds. The table is
printed and written as `table.md` into the first folder given, beside the figures.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml
from matplotlib.image import imsave

from sn.render import accuracy_curves

PAPER_ORDER = ("mlp", "pointcloud", "laplace", "dirac")
MODEL_NAMES = {"mlp": "MLP", "pointcloud": "PointCloud", "laplace": "Laplace", "dirac": "Dirac"}


@dataclass
class Run:
    folder: Path
    overrides: list[str]
    results: dict | None = None
    failure: dict | None = None
    damage: str | None = None      # a file of the run that could not be read, and why

    @property
    def status(self) -> str:
        if self.damage:
            return "damaged"
        return "finished" if self.results else "failed" if self.failure else "unfinished"

    @property
    def group(self) -> tuple[str, ...]:
        """The overrides that name this run's configuration, all but the training seed."""
        return tuple(sorted(o for o in self.overrides if not o.startswith("seed=")))

    @property
    def model(self) -> str:
        if self.results:
            return self.results["model"]
        names = [o.split("=", 1)[1] for o in self.overrides if o.startswith("model=")]
        return names[0] if names else "?"


def find_runs(folders: Sequence[Path]) -> list[Run]:
    """Every run folder at or below `folders`, in path order."""
    runs = []
    for folder in folders:
        if not folder.is_dir():
            raise SystemExit(f"error: {folder} is not a folder; give a sweep folder or a run folder")
        for overrides in sorted(folder.rglob(".hydra/overrides.yaml")):
            run_dir = overrides.parent.parent
            damage = []

            def read(name: str) -> dict | None:
                path = run_dir / name
                try:
                    return json.loads(path.read_text()) if path.is_file() else None
                except (json.JSONDecodeError, UnicodeDecodeError) as err:
                    damage.append(f"{path}: not JSON ({err})")
                    return None

            results, failure = read("results.json"), read("failed.json")
            runs.append(Run(run_dir, list(yaml.safe_load(overrides.read_text()) or []), results, failure,
                            "; ".join(damage) or None))
    if not runs:
        raise SystemExit(f"error: no run folders (with .hydra/overrides.yaml) below {', '.join(map(str, folders))}")
    return runs


@dataclass
class Column:
    title: str
    value: Callable[[dict], float | int | str | None]
    digits: int = 2
    spread: bool = True   # mean (std) over seeds


def _term(name: str) -> Callable[[dict], float]:
    return lambda r: r["test"]["terms"][name]["mean"]


TABLES = {
    # Table 1's columns.
    "temporal": [Column("Receptive field", lambda r: "-" if r["receptive_field"] is None else r["receptive_field"],
                        spread=False),
                 Column("Number of parameters", lambda r: f"{r['params']:,}", spread=False),
                 Column("Smooth L1 (mean per sequence (std))", lambda r: r["test"]["mean"])],
    "vae": [Column("Number of parameters", lambda r: f"{r['params']:,}", spread=False),
            Column("Negative ELBO (nats)", lambda r: r["test"]["mean"], 1),
            Column("NLL", _term("nll"), 1), Column("KL", _term("kl"), 1),
            Column("Posterior-mean error (px)", _term("posterior_mean_error"), 3)],
    "correspondence": [Column("Number of parameters", lambda r: f"{r['params']:,}", spread=False),
                       Column("Accuracy at 0.05", _term("accuracy_0.05"), 3), Column("AUC to 0.25", _term("auc"), 3),
                       Column("Mean geodesic error", lambda r: r["test"]["mean"], 4)],
}


def _cell(values: list, column: Column) -> str:
    if not column.spread or isinstance(values[0], str):
        return str(values[0])
    mean = statistics.fmean(values)
    if len(values) == 1:
        return f"{mean:.{column.digits}f}"
    return f"{mean:.{column.digits}f} ({statistics.stdev(values):.{column.digits}f})"


def paper_rank(model: str) -> int:
    """A model's place in the paper's order; other models after them."""
    return PAPER_ORDER.index(model) if model in PAPER_ORDER else len(PAPER_ORDER)


def _row_order(group_runs: list[Run]) -> tuple:
    return paper_rank(group_runs[0].model), group_runs[0].group


_NO_LEARNING: dict[tuple, tuple[dict[str, dict], str]] = {}


def no_learning_results(runs: list[Run]) -> tuple[dict[str, dict], str]:
    """no_learning_results_of(runs), computed once per set of runs (the table and the figure both show it)."""
    key = tuple(run.folder for run in runs)
    if key not in _NO_LEARNING:
        _NO_LEARNING[key] = no_learning_results_of(runs)
    return _NO_LEARNING[key]


def no_learning_results_of(runs: list[Run]) -> tuple[dict[str, dict], str]:
    """The correspondence matchers that need no learning, as results.json-shaped entries, on the
    test pairs of the finished runs' one test set (their data configs equal but for the keys
    that change training only); none, and why, when the runs' test data differ."""
    from hydra.utils import get_class
    from omegaconf import OmegaConf

    from sn.tasks.correspondence import no_learning_matchers
    from sn.train import instantiate

    configs = [run.folder / ".hydra" / "config.yaml" for run in runs if run.results]
    data = [OmegaConf.to_container(OmegaConf.load(c).data, resolve=True) for c in configs if c.is_file()]
    if not data or len(data) < len(configs):
        return {}, "some runs have no .hydra/config.yaml"
    ignored = getattr(get_class(data[0]["_target_"]), "TRAINING_ONLY_KEYS", ())
    test_data = [{k: v for k, v in d.items() if k not in ignored} for d in data]
    differ = sorted({k for d in test_data for k in set(d) | set(test_data[0]) if d.get(k) != test_data[0].get(k)})
    if differ:
        return {}, f"the runs' test data differ in data.{', data.'.join(differ)}"
    datamodule = instantiate(OmegaConf.create(data[0]))
    datamodule.prepare_data()
    datamodule.setup()
    from sn.tasks.correspondence import CURVE_THRESHOLDS

    found = {}
    for name, values in no_learning_matchers(datamodule).items():
        terms = {k: {"mean": v} for k, v in values.items() if k not in ("mean", "curve")}
        curve = {"thresholds": CURVE_THRESHOLDS.tolist(), "correct": values["curve"]}
        found[name] = {"params": 0, "test": {"mean": values["mean"], "terms": terms, "curve": curve}}
    return found, ""


def task_table(task: str, runs: list[Run]) -> str:
    """The Markdown table of one task's runs: for correspondence first the matchers that need no
    learning (when the runs share one dataset), then one row per configuration (seeds pooled), in
    the paper's model order, then the failed and unfinished runs."""
    columns = TABLES[task]
    groups: dict[tuple, list[Run]] = {}
    for run in runs:
        if run.results:
            groups.setdefault(run.group, []).append(run)
    shared = set.intersection(*(set(g) for g in groups)) if groups else set()
    lines = ["| Model | " + " | ".join(c.title for c in columns) + " | Seeds |",
             "|---" * (len(columns) + 2) + "|"]
    from sn.tasks.correspondence import NO_LEARNING_MATCHERS

    baselines, omitted = no_learning_results(runs) if task == "correspondence" else ({}, "")
    for name, results in baselines.items():
        label = f"{NO_LEARNING_MATCHERS[name][0]}, no learning"
        lines.append(f"| {label} | " + " | ".join(_cell([c.value(results)], c) for c in columns) + " | - |")
    for group in sorted(groups.values(), key=_row_order):
        label = MODEL_NAMES.get(group[0].model, group[0].model)
        extra = [o for o in group[0].group if o not in shared and not o.startswith("model=")]
        if extra:
            label += f" ({', '.join(extra)})"
        cells = [_cell([c.value(r.results) for r in group], c) for c in columns]
        lines.append(f"| {label} | " + " | ".join(cells) + f" | {len(group)} |")
    for run in runs:
        if not run.results:
            why = (f": {run.damage}" if run.damage else
                   f": {run.failure['error']}: {run.failure['message']}" if run.failure else "")
            lines.append(f"| {MODEL_NAMES.get(run.model, run.model)} ({run.folder.name}) | {run.status}{why} |"
                         + " |" * len(columns))
    if omitted:
        lines.append(f"\nNo rows for the matchers that need no learning: {omitted}.")
    return "\n".join(lines)


def _task_of(run: Run) -> str:
    if run.results:
        return run.results["task"]
    tasks = [o.split("=", 1)[1] for o in run.overrides if o.startswith("task=")]
    config = run.folder / ".hydra" / "config.yaml"
    if not tasks and config.is_file():
        target = (yaml.safe_load(config.read_text()).get("task") or {}).get("_target_", "")
        tasks = [name for name in TABLES if f".{name}." in target]
    return tasks[0] if tasks else "temporal"


def curves_figure(runs: list[Run], damaged: list[str]) -> np.ndarray | None:
    """The correspondence curves of all finished runs on one plot (mean over seeds), with the
    position-only matchers dashed when the runs share their test data."""
    from sn.tasks.correspondence import NO_LEARNING_MATCHERS

    curves: dict[str, list[np.ndarray]] = {}
    thresholds = None
    for run in runs:
        curve = run.results and run.results["test"].get("curve")
        if curve:
            thresholds = np.array(curve["thresholds"])
            curves.setdefault(run.model, []).append(np.array(curve["correct"]))
    if not curves:
        return None
    lines = {MODEL_NAMES.get(m, m): np.mean(curves[m], axis=0) for m in sorted(curves, key=paper_rank)}
    baselines = {NO_LEARNING_MATCHERS[name][0]: np.array(results["test"]["curve"]["correct"])
                 for name, results in no_learning_results(runs)[0].items() if name != "random"}
    return accuracy_curves(thresholds, {**lines, **baselines}, "correct correspondences, test pairs",
                           dashed=set(baselines))


def _models_with_test_data(runs: list[Run], damaged: list[str]):
    """Per model, in the paper's order, its first finished run with a loadable checkpoint (the
    first seed): (model, task with the checkpoint's weights, its data module, set up). A run
    whose checkpoint cannot be loaded is added to `damaged` with the reason, and skipped."""
    from sn.errors import UserError
    from sn.predict import load_run
    from sn.train import CHECKPOINT, build_data

    loaded: dict[str, tuple] = {}
    for run in runs:
        if run.model in loaded or not run.results or not (run.folder / CHECKPOINT).is_file() or \
                not (run.folder / ".hydra" / "config.yaml").is_file():
            continue
        try:
            loaded[run.model] = load_run(run.folder)[:2]
        except UserError as err:
            damaged.append(str(err))
    for model in sorted(loaded, key=paper_rank):
        cfg, task = loaded[model]
        datamodule = build_data(cfg, task)
        datamodule.prepare_data()
        datamodule.setup()
        yield model, task, datamodule


def temporal_figure(runs: list[Run], damaged: list[str], index: int = 0) -> np.ndarray | None:
    """Fig. 6: one test sequence, a column for the ground truth and one for each model's
    prediction, a row for each of predicted frames 1, 10, 20, 30 and 40, coloured by error (full
    red at 10 % of the patch's diagonal)."""
    import torch

    from sn.data.temporal import collate_temporal
    from sn.render import prediction_columns
    from sn.tasks.temporal import PICTURED_FRAMES

    rows, truth, faces, labels = [], None, None, None
    for model, task, datamodule in _models_with_test_data(runs, damaged):
        sample = datamodule.datasets["test"][index]
        batch = collate_temporal([sample])
        with torch.no_grad():
            offsets = task(batch).numpy().reshape(len(sample["inputs"]), -1, 3)
        frames = [f for f in PICTURED_FRAMES if f <= offsets.shape[1]]
        last = sample["last_frame"][:, None]
        if truth is None:
            truth = (last + sample["targets"].reshape(len(last), -1, 3))[:, [f - 1 for f in frames]].transpose(1, 0, 2)
            faces, labels = sample["faces"], [f"frame +{f}" for f in frames]
            rows.append(("Ground Truth", truth))
        rows.append((MODEL_NAMES.get(model, model), (last + offsets)[:, [f - 1 for f in frames]].transpose(1, 0, 2)))
    if not rows:
        return None
    diagonal = float(np.linalg.norm(np.ptp(truth[0], axis=0)))
    return prediction_columns(rows, truth, faces, labels, 0.1 * diagonal, f"test sequence {index}")


def vae_figure(runs: list[Run], damaged: list[str], samples: int = 8) -> np.ndarray | None:
    """Each model's meshes decoded from the same prior samples on the same test triangulations,
    a row per model, under a row of test meshes."""
    import torch

    from sn.data.meshmnist import collate_height_fields
    from sn.render import height_field_grid

    rows, names, height = [], [], 1.0
    for model, task, datamodule in _models_with_test_data(runs, damaged):
        dataset, height = datamodule.datasets["test"], datamodule.height
        batch = collate_height_fields([dataset[i] for i in range(min(samples, len(dataset)))])
        prior = torch.randn(len(batch), task.posterior.out_features // 2, generator=torch.Generator().manual_seed(0))
        with torch.no_grad():
            decoded = task.decode(prior, batch.flat, batch.flat_positions).numpy()
        parts = batch.flat.mesh_parts()
        if not rows:
            positions = batch.positions.numpy()
            rows.append([(positions[r], f.numpy()) for r, f in parts])
            names.append("test data")
        rows.append([(decoded[r], f.numpy()) for r, f in parts])
        names.append(MODEL_NAMES.get(model, model))
    if not rows:
        return None
    return height_field_grid(rows, names, height, "meshes decoded from the same prior samples")


def report(folders: Sequence[Path]) -> str:
    runs = find_runs(folders)
    by_task: dict[str, list[Run]] = {}
    for run in runs:
        by_task.setdefault(_task_of(run), []).append(run)
    parts, out = [], folders[0]
    for task in sorted(by_task):
        parts.append(f"## {task}\n\n{task_table(task, by_task[task])}\n")
        draw = {"correspondence": curves_figure, "temporal": temporal_figure, "vae": vae_figure}.get(task)
        damaged: list[str] = []
        image = draw(by_task[task], damaged) if draw else None
        parts += [f"Not drawn, damaged: {reason}\n" for reason in damaged]
        if image is not None:
            figure = out / f"{task}_models.png"
            imsave(figure, image)
            parts.append(f"![{task}: the models side by side]({figure.name})\n")
    text = "\n".join(parts)
    (out / "table.md").write_text(text)
    return text


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="python -m sn.report", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("folders", nargs="+", type=Path, help="sweep folders or run folders")
    args = parser.parse_args(argv)
    print(report(args.folders))
    print(f"written: {args.folders[0] / 'table.md'}", file=sys.stderr)


if __name__ == "__main__":
    main(sys.argv[1:])
