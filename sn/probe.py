"""What a learned operator learned: `python -m sn.probe <run folder> [...] [--batches N] [--json]`.

The paper's conclusion asks whether a learned operator recovers Dirac. For each block of the
run's network whose operator is learned (sn.nn.operators.learned), on the run's test meshes, this
measures how much of the operator's output a linear map of the fixed operators' features
explains, after training (the run's checkpoint) and at the run's own initialisation (its seed):

  faces      the first stage, L1 a (vertices -> faces), against D a: Dirac's first half;
  vertices   the two stages composed, L2 L1 a (vertices -> vertices), against a alone (the
             control: what needs no operator), against [a, Δa] (what a Laplace block mixes)
             and against D_adj D a (Dirac's two halves composed);

where a is the block's input after its ELU, as the block reads it. The linear map (with an
intercept) is fitted by least squares on the first half of the test batches and scored on the
other half: R² = 1 − SSE / SST, pooled over channels, so 1 means the fixed operator's features
determine the learned output, and 0 means they explain none of it beyond its mean. Both networks
are probed with BatchNorm statistics recomputed over the run's training batches (the trained
checkpoint's are already so), so that the block inputs are those the network computes.

Given several runs (seeds of one configuration), each cell is the mean (std) over the runs.

Reading the run folder is as sn.predict reads one: untrusted input (sn.runs)."""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

import lightning as L
import numpy as np
import torch

from sn.errors import ConfigError, UserError
from sn.nn.blocks import SurfaceBlock
from sn.nn.fused import elu
from sn.nn.operators.learned import Learned
from sn.nn.sparse import sparse_matmul, quaternion_matmul
from sn.predict import evaluation_trainer, load_run
from sn.runs import run_config
from sn.tasks.statistics import recompute_running_statistics
from sn.config import build_data, build_task
from sn.quiet import quiet_lightning

# The fixed operators the probe compares with, beside what the learned operator reads.
REFERENCES = ("laplacian", "dirac", "dirac_adj")
# Training batches over which the initial network's BatchNorm statistics are recomputed.
STATISTICS_BATCHES = 20


def block_features(operator: Learned, a: torch.Tensor, meshes) -> dict[str, torch.Tensor]:
    """For one block's input `a` (after its ELU): the learned stages' outputs and the fixed
    operators' features that they are compared with, in float64 on the CPU."""
    faces = operator.vertices_to_faces(a, meshes)
    dirac = quaternion_matmul(meshes.field("dirac"), a)
    features = {
        "faces": faces,
        "D a": dirac,
        "vertices": operator.faces_to_vertices(faces, meshes),
        "a": a,
        "[a, Δa]": torch.cat([a, sparse_matmul(meshes.field("laplacian"), a)], dim=1),
        "D_adj D a": quaternion_matmul(meshes.field("dirac_adj"), dirac),
    }
    return {name: value.detach().double().cpu() for name, value in features.items()}


# (what is explained, what explains it)
COMPARISONS = (("faces", "D a"), ("vertices", "a"), ("vertices", "[a, Δa]"), ("vertices", "D_adj D a"))


def explained(fit: tuple[np.ndarray, np.ndarray], scored: tuple[np.ndarray, np.ndarray]) -> float:
    """R² on `scored` (X, Y) of the least-squares linear map (with intercept) from X to Y fitted on `fit`."""
    (X, Y), (X_test, Y_test) = fit, scored
    ones = lambda rows: np.ones((len(rows), 1))  # noqa: E731
    weights, *_ = np.linalg.lstsq(np.hstack([X, ones(X)]), Y, rcond=None)
    residual = Y_test - np.hstack([X_test, ones(X_test)]) @ weights
    total = Y_test - Y_test.mean(axis=0)
    return float(1.0 - np.square(residual).sum() / np.square(total).sum())


def learned_blocks(task) -> list[tuple[int, int, SurfaceBlock]]:
    """(backbone, block index, block) of every block of the task's backbones whose operator is learned."""
    return [
        (b, k, block)
        for b, backbone in enumerate(task.backbones)
        for k, block in enumerate(backbone.blocks)
        if isinstance(block, SurfaceBlock) and isinstance(block.operator, Learned)
    ]


def _results_identity(run: Path) -> str | None:
    """A run's identity as sn.report counts runs (results_identity); None without a readable results.json."""
    import json

    from sn.report import results_identity

    try:
        return results_identity(json.loads((Path(run) / "results.json").read_text()))
    except (OSError, ValueError):
        return None


def check_runs(runs: list[Path]) -> None:
    """ConfigError naming the run, before any is probed: a folder given twice, runs of different
    tasks (whose blocks are not the same blocks), or a run whose network has no learned block. Each
    config is read as untrusted input, and each network built without its weights (cheap)."""
    seen, results, tasks = {}, {}, {}
    for run in runs:
        real = Path(run).resolve()
        if real in seen:
            raise ConfigError(f"{run} is given twice (as {seen[real]} too); give each run folder once")
        seen[real] = run
        identity = _results_identity(run)  # a run's identity, as sn.report counts runs
        if identity is not None and identity in results:
            raise ConfigError(
                f"{run} holds a copy of {results[identity]} (the same results.json), which would count as "
                "a second seed; give each run once"
            )
        results.setdefault(identity, run)
        cfg = run_config(run)
        tasks[run] = cfg.task._target_
        if not learned_blocks(build_task(cfg)):
            raise ConfigError(
                f"{run}: its network ({cfg.model.get('name', '?')}) has no learned block; sn.probe probes "
                "model=learned and its kin"
            )
    if len(set(tasks.values())) > 1:
        shown = ", ".join(f"{run} ({target.rsplit('.', 1)[-1]})" for run, target in tasks.items())
        raise ConfigError(f"the runs are of different tasks: {shown}; probe seeds of one configuration together")


# Test batches at the least: two to fit, two to score (a choice; with one each, the smoke runs' R² fell
# to -2 and below, so it measured the batches, not the operator).
MIN_BATCHES = 4
# Fitted rows per regressor below which a fit's R² is not reported: a least-squares map with nearly as
# many coefficients as rows fits noise and scores far below zero on the other half (a choice).
MIN_ROWS_PER_REGRESSOR = 10


class _Recorder:
    """Forward pre-hooks on every learned block of a task's backbones, collecting block_features
    per test batch."""

    def __init__(self, task):
        self.blocks = learned_blocks(task)
        if not self.blocks:
            raise ConfigError("the run's network has no learned block: sn.probe probes model=learned and its kin")
        self.batches: dict[tuple[int, int], list[dict[str, torch.Tensor]]] = {}
        self.handles = [block.register_forward_pre_hook(self._hook(b, k)) for b, k, block in self.blocks]

    def _hook(self, backbone: int, index: int):
        def record(block, args):
            x, _, meshes = args
            with torch.no_grad():
                features = block_features(block.operator, elu(x), meshes)
            self.batches.setdefault((backbone, index), []).append(features)

        return record

    def remove(self) -> None:
        for handle in self.handles:
            handle.remove()


def probe_task(task, datamodule, cfg, batches: int) -> list[dict]:
    """Each learned block's R² of COMPARISONS for `task` on the first `batches` test batches."""
    recorder = _Recorder(task)
    trainer = evaluation_trainer(cfg, test_batches=batches)
    try:
        trainer.test(task, datamodule=datamodule, verbose=False)
    finally:
        recorder.remove()
    return [
        {"backbone": backbone, "block": index, **block_scores(per_batch)}
        for (backbone, index), per_batch in sorted(recorder.batches.items())
    ]


def block_scores(per_batch: list[dict[str, torch.Tensor]]) -> dict:
    """R² of each of COMPARISONS for one block's features (block_features per test batch), fitted on
    the first half of the batches and scored on the rest; None, with the reason under "too_few",
    where the fit has fewer than MIN_ROWS_PER_REGRESSOR rows per coefficient."""
    half = len(per_batch) // 2
    fit, scored = (
        {name: np.concatenate([b[name].numpy() for b in part]) for name in part[0]}
        for part in (per_batch[:half], per_batch[half:])
    )
    scores = {"too_few": {}}
    for target, source in COMPARISONS:
        name, coefficients = f"{target} ~ {source}", fit[source].shape[1] + 1
        if len(fit[source]) < MIN_ROWS_PER_REGRESSOR * coefficients:
            scores[name] = None
            scores["too_few"][name] = f"{len(fit[source])} rows for {coefficients} coefficients"
        else:
            scores[name] = explained((fit[source], fit[target]), (scored[source], scored[target]))
    return scores


def check_batches(batches: int) -> None:
    if batches < MIN_BATCHES:
        raise ConfigError(
            f"--batches {batches}: the probe fits on half the test batches and scores on the rest; give "
            f"{MIN_BATCHES} or more (fitted on one batch's meshes, its R² measures how they differ from the "
            "scored ones more than the operator: -2 on a smoke run)"
        )


def probe(run: Path, batches: int = 4) -> dict:
    """{"trained": rows, "initial": rows} of probe_task for the run's checkpoint and its initialisation."""
    check_batches(batches)
    quiet_lightning()
    cfg, trained, _, steps = load_run(run)
    L.seed_everything(int(cfg.seed), verbose=False)
    initial = build_task(cfg)  # the run's own initial weights, as sn.train builds them from its seed
    datamodule = build_data(cfg, trained)
    datamodule.request_fields(tuple(sorted(set(trained.required_fields) | set(REFERENCES))))
    datamodule.prepare_data()
    datamodule.setup()
    if len(datamodule.test_dataloader()) < batches:
        raise ConfigError(f"--batches {batches}: the run's test set has {len(datamodule.test_dataloader())} batches")
    recompute_running_statistics(
        initial, datamodule.statistics_loader(int(cfg.seed)), STATISTICS_BATCHES, int(cfg.seed)
    )
    return {
        "run": str(run),
        "steps": steps,
        "batches": batches,
        "trained": probe_task(trained.eval(), datamodule, cfg, batches),
        "initial": probe_task(initial.eval(), datamodule, cfg, batches),
    }


def _blocks(report: dict) -> list[tuple[int, int]]:
    return [(row["backbone"], row["block"]) for row in report["trained"]]


def _spread(values: list[float | None]) -> str:
    if any(value is None for value in values):
        return "too few"
    if len(values) == 1:
        return f"{values[0]:.3f}"
    return f"{statistics.fmean(values):.3f} ({statistics.stdev(values):.3f})"


def probe_table(reports: list[dict]) -> str:
    """Each learned block's R² at initialisation -> trained; over several runs, mean (std) of each."""
    blocks = _blocks(reports[0])
    for report in reports[1:]:
        if _blocks(report) != blocks:
            raise ConfigError(
                f"{report['run']} has learned blocks {_blocks(report)}, {reports[0]['run']} {blocks}: "
                "probe several runs only of one model (seeds of one configuration)"
            )
    runs = ", ".join(f"{report['run']} (step {report['steps']})" for report in reports)
    over = f" Mean (std) over {len(reports)} runs." if len(reports) > 1 else ""
    lines = [
        f"R² of each learned block's output explained by a linear map of a fixed operator's features "
        f"({runs}; fitted on {reports[0]['batches'] // 2} test batches, scored on "
        f"{reports[0]['batches'] - reports[0]['batches'] // 2}), at initialisation -> trained.{over}",
        "",
        "| Backbone | Block | " + " | ".join(f"{t} ~ {s}" for t, s in COMPARISONS) + " |",
        "|---|---|" + "---|" * len(COMPARISONS),
    ]
    for position, (backbone, block) in enumerate(blocks):
        cells = [
            " -> ".join(
                _spread([report[when][position][f"{t} ~ {s}"] for report in reports]) for when in ("initial", "trained")
            )
            for t, s in COMPARISONS
        ]
        lines.append(f"| {backbone} | {block} | " + " | ".join(cells) + " |")
    few = sorted(
        {
            why
            for report in reports
            for when in ("initial", "trained")
            for row in report[when]
            for why in row.get("too_few", {}).values()
        }
    )
    if few:
        lines += [
            "",
            f"too few: the fit had too few samples to mean anything ({'; '.join(few)}; fewer than "
            f"{MIN_ROWS_PER_REGRESSOR} a coefficient), so no R² is given; probe more test batches (--batches)",
        ]
    return "\n".join(lines)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m sn.probe", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "runs", type=Path, nargs="+", help="finished run folders of a model with learned blocks (several: its seeds)"
    )
    parser.add_argument("--batches", type=int, default=4, help="test batches: half to fit, half to score")
    parser.add_argument("--json", action="store_true", help='print one JSON object: {"runs": [each run\'s report]}')
    args = parser.parse_args(argv)
    try:
        check_batches(args.batches)
        check_runs(args.runs)
        reports = [probe(run, args.batches) for run in args.runs]
        table = probe_table(reports)
    except UserError as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(1)
    print(json.dumps({"runs": reports}) if args.json else table)


if __name__ == "__main__":
    main()
