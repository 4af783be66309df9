"""What the test data give away without learning, and where the models' error lies.
`python -m sn.diagnose [task=...] [--checkpoint PATH ...] [--json] [overrides ...]`

    python -m sn.diagnose experiment=quick --checkpoint outputs/temporal/mlp/<time>/checkpoints/last.ckpt
    python -m sn.diagnose task=correspondence experiment=quick

For correspondence, on the test pairs of the configured data (in their test frames), the
matchers that need no learning (random, nearest position, nearest position after the best
rigid alignment), with the metrics of results.json.

For the temporal task, on the test split of the configured data (generated first if missing)
it reports, as means over sequences of the per-sequence smooth-L1 sum (Table 1's metric):
  - the zero and constant-velocity baselines;
  - the best per-sequence rigid prediction: a Kabsch fit of the last input frame onto each
    true future frame, which bounds what a model that gets only the rigid motion right reaches;
  - the share of the target's energy (squared offsets) that no rigid motion explains;
  - the first frame in contact with the ground;
and, for each checkpoint, its error on the predicted frames before and after first contact.
"""
from __future__ import annotations

import argparse
import json
import sys

import numpy as np
import torch
from hydra.utils import get_class
from matplotlib.image import imsave

from sn.data.cache import read_store
from sn.data.falls import FORMAT_VERSION
from sn.data.temporal import TemporalSequences, collate_temporal
from sn.errors import ConfigError
from sn.tasks.temporal import TemporalPredictor
from sn.train import instantiate, load_config

# Positions are clamped to z >= 0 at contact, so a touching vertex sits at exactly 0.
CONTACT_HEIGHT = 1e-6


def smooth_l1(x: np.ndarray) -> np.ndarray:
    """torch's smooth L1 with beta = 1, elementwise."""
    a = np.abs(x)
    return np.where(a < 1.0, 0.5 * x * x, a - 0.5)


def rigid_fit(source: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """The best rigid motion (Kabsch, no reflection) of `source` (n, 3) onto each of `targets`
    (T, n, 3), applied to `source`: (T, n, 3)."""
    centre = source.mean(0)
    X = source - centre
    target_centres = targets.mean(1, keepdims=True)
    H = np.einsum("ni,tnj->tij", X, targets - target_centres)
    U, _, Wt = np.linalg.svd(H)
    flip = np.sign(np.linalg.det(U @ Wt))
    D = np.broadcast_to(np.eye(3), H.shape).copy()
    D[:, 2, 2] = flip
    R = U @ D @ Wt  # X @ R maps onto the targets
    return np.einsum("ni,tij->tnj", X, R) + target_centres


def sequence_statistics(frames: np.ndarray, condition: int, predict: int) -> dict[str, float]:
    """The baselines, the rigid bound and the contact frame of one stored sequence (n, T, 3)."""
    frames = frames.astype(np.float64).transpose(1, 0, 2)  # (T, n, 3)
    last, previous = frames[condition - 1], frames[condition - 2] if condition > 1 else frames[condition - 1]
    future = frames[condition:condition + predict]
    target = future - last
    steps = np.arange(1, predict + 1)[:, None, None]
    rigid = rigid_fit(last, future)
    touching = np.flatnonzero(frames[:, :, 2].min(1) <= CONTACT_HEIGHT)
    return {
        "zero": smooth_l1(target).sum(),
        "constant_velocity": smooth_l1(steps * (last - previous) - target).sum(),
        "rigid": smooth_l1(rigid - future).sum(),
        "target_energy": np.square(target).sum(),
        "non_rigid_energy": np.square(future - rigid).sum(),
        "contact_frame": int(touching[0]) if len(touching) else -1,
    }


def per_frame_errors(task: TemporalPredictor, dataset: TemporalSequences, batch_size: int = 16) -> np.ndarray:
    """(sequences, predicted frames): the smooth-L1 sum over each sequence's vertices and
    coordinates, frame by frame, of the task's predictions in eval mode."""
    task.eval()
    rows = []
    with torch.no_grad():
        for start in range(0, len(dataset), batch_size):
            batch = collate_temporal([dataset[i] for i in range(start, min(start + batch_size, len(dataset)))])
            error = torch.nn.functional.smooth_l1_loss(task(batch), batch.targets, reduction="none")
            per_frame = error.reshape(len(error), -1, 3).sum(2)  # (vertices, frames)
            rows.append(batch.meshes.vertex_sum(per_frame).numpy())
    return np.concatenate(rows)


def diagnose_correspondence(cfg, checkpoints: list[str], figure: str | None = None) -> dict:
    """The no-learning matchers on the configured test pairs; with `figure`, a picture of the
    first family's subjects and poses written there."""
    from sn.tasks.correspondence import family_picture, no_learning_matchers

    if checkpoints:
        raise ConfigError("sn.diagnose task=correspondence takes no --checkpoint: evaluate a run with "
                          "python -m sn.predict <run> --test")
    datamodule = instantiate(cfg.data)
    datamodule.prepare_data()
    datamodule.setup()
    if figure is not None:
        imsave(figure, family_picture(datamodule))
    return {"test_pairs": len(datamodule.datasets["test"]), "holdout": datamodule.holdout,
            "test_rotation": datamodule.test_rotation, "matchers": no_learning_matchers(datamodule)}


def diagnose(overrides: list[str], checkpoints: list[str], figure: str | None = None) -> dict:
    cfg = load_config(overrides)
    task = get_class(cfg.task._target_).name
    if task == "correspondence":
        return diagnose_correspondence(cfg, checkpoints, figure)
    if figure is not None:
        raise ConfigError("--figure draws the correspondence data's subjects and poses: add task=correspondence")
    if task != "temporal":
        raise ConfigError(f"sn.diagnose has no diagnosis of task {task!r}; it diagnoses temporal and correspondence")
    datamodule = instantiate(cfg.data)
    datamodule.prepare_data()
    arrays = read_store(datamodule.split("test").path, FORMAT_VERSION, datamodule.verify_cache)[0]
    condition, predict = datamodule.condition, datamodule.predict
    offsets = arrays["vertex_offsets"]
    stats = [sequence_statistics(np.asarray(arrays["frames"][offsets[i]:offsets[i + 1]]), condition, predict)
             for i in range(len(offsets) - 1)]
    column = lambda key: np.array([s[key] for s in stats], dtype=np.float64)  # noqa: E731
    contact = column("contact_frame")
    report = {
        "sequences": len(stats),
        "zero": column("zero").mean(),
        "constant_velocity": column("constant_velocity").mean(),
        "rigid_bound": column("rigid").mean(),
        "non_rigid_share": column("non_rigid_energy").sum() / column("target_energy").sum(),
        "non_rigid_share_median": float(np.median(column("non_rigid_energy") / column("target_energy"))),
        "contact_frame_median": float(np.median(contact[contact >= 0])) if (contact >= 0).any() else None,
        "no_contact": int((contact < 0).sum()),
        "models": {},
    }
    # Predicted frame k (0-based) is stored frame condition + k.
    after = np.arange(predict)[None, :] + condition >= np.where(contact < 0, np.inf, contact)[:, None]
    for path in checkpoints:
        task = TemporalPredictor.load_from_checkpoint(path, map_location="cpu", weights_only=True)
        window = (task.hparams.condition_frames, task.hparams.predict_frames)
        if window != (condition, predict):
            raise ConfigError(f"{path} was trained on {window[0]} frames in, {window[1]} out; pass "
                              f"task.condition_frames={window[0]} task.predict_frames={window[1]} to diagnose it")
        dataset = TemporalSequences(arrays, np.arange(len(stats)), condition, predict, task.required_operators)
        errors = per_frame_errors(task, dataset)
        report["models"][path] = {
            "model": task.hparams.model["name"],
            "mean": errors.sum(1).mean(),
            "per_frame_before_contact": errors[~after].mean() if (~after).any() else None,
            "per_frame_after_contact": errors[after].mean() if after.any() else None,
        }
    return report


def matcher_table(report: dict) -> str:
    """The no-learning matchers as a Markdown table with results.json's correspondence metrics."""
    from sn.tasks.correspondence import NO_LEARNING_MATCHERS, REPORTED_THRESHOLDS

    terms = [f"accuracy_{t:g}" for t in REPORTED_THRESHOLDS] + ["auc"]
    lines = [f"{report['test_pairs']} test pairs, holdout={report['holdout']}, "
             f"test_rotation={report['test_rotation']}", "",
             "| matcher | " + " | ".join(terms) + " | mean error |", "|---" * (len(terms) + 2) + "|"]
    for name, values in report["matchers"].items():
        lines.append(f"| {name} | " + " | ".join(f"{values[t]:.3f}" for t in terms) + f" | {values['mean']:.4f} |")
    lines += ["", *(f"{name}: {what}" for name, (_, what) in NO_LEARNING_MATCHERS.items())]
    return "\n".join(lines)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="python -m sn.diagnose", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", action="append", default=[], help="a trained temporal task's checkpoint")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--figure", help="correspondence: write a PNG of the first family's subjects and poses")
    parser.add_argument("overrides", nargs="*", help="config overrides, as for python -m sn.run")
    args = parser.parse_args(argv)
    report = diagnose(args.overrides, args.checkpoint, args.figure)
    if args.json:
        print(json.dumps(report, default=float))
        return
    if "matchers" in report:
        print(matcher_table(report))
        return
    for key, value in report.items():
        if key != "models":
            print(f"{key:<24} {value:.4g}" if isinstance(value, float) else f"{key:<24} {value}")
    number = lambda value: "-" if value is None else f"{value:.4g}"  # noqa: E731
    for path, errors in report["models"].items():
        print(f"{errors['model']:<11} test mean {number(errors['mean'])}; per frame before contact "
              f"{number(errors['per_frame_before_contact'])}, after {number(errors['per_frame_after_contact'])}"
              f"  ({path})")


if __name__ == "__main__":
    main(sys.argv[1:])
