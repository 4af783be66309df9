"""Theorem 4.1 (c) and (d), measured: how far a backbone's output moves when its mesh deforms and
its input signal x stays the same.

    python -m sn.stability                                 # the four backbones at random init
    python -m sn.stability --runs outputs/sweep-quick      # trained runs, and their architectures re-initialised
    python -m sn.stability --mesh my.off --depth 15 --width 128

(c) bounds the Laplace network's change by β_Δ ‖∇τ∇τ* − 1‖∞ ‖x‖ (the metric's change: bending
costs nothing), (d) the Dirac network's by β_D ‖∇τ − 1‖∞ ‖x‖ (every change of the embedding).
For each mesh M, each deformation τ of sn.geometry.deformation.DEFORMATIONS (bending; stretching)
at each magnitude, this computes both measures per face (their maximum, the theorem's sup, and
their mean), τ(M) with its rigid part taken out, and for every network the relative change
‖Φ(M; x) − Φ(τ(M); x)‖ / ‖x‖. The MLP and PointCloud backbones never read the mesh's geometry:
their change must be 0, a control of the measurement.

Norms are root-mean-squares over vertices and channels. x is the undeformed mesh's coordinates,
standardised per axis and repeated to the backbone's input width (a fixed signal, as the theorem
asks; any x would do). Networks run in eval mode: BatchNorm applies its running statistics, a
fixed map. A randomly initialised network has none yet, and the entries of Δ grow as
1/h², so without them its outputs grow by orders of magnitude per block. Its statistics are set by
one pass in training mode over CALIBRATION_SIGNALS copies of the undeformed mesh, each with its own
Gaussian signal, as training sets them on a batch of its data: a single mesh would give the
per-mesh (average-pooled) channels zero variance, which BatchNorm would then amplify ~300-fold.

Written to --out: stability.json (every point and fit), table.md, one PNG per backbone, and
TensorBoard events with the same pictures and table.
"""

from __future__ import annotations

import argparse
import copy
import json
import re
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.ticker import NullFormatter
from scipy.stats import spearmanr

from sn.data.collate import pack_meshes
from sn.geometry.fields import mesh_fields
from sn.errors import ConfigError, UserError
from sn.geometry.correspondence import benchmark_shapes
from sn.geometry.deformation import DEFORMATIONS, deformation_measures, rigidly_aligned
from sn.geometry.mesh import MeshError, check_face_areas, face_areas, load_mesh, triangle_quality, validate_mesh
from sn.geometry.subjects import flipped_faces
from sn.nn import model_label, paper_rank
from sn.render import figure_pixels
from sn.runs import check_destination, png_bytes, write_file
from sn.tasks.statistics import batch_norms

MEASURES = {"metric": "‖∇τ∇τ* − 1‖", "gradient": "‖∇τ − 1‖"}
FAMILY_COLOURS = {"bending": "tab:blue", "stretching": "tab:orange"}
KIND_MARKERS = {"bend": "o", "axis stretch": "s", "bulge": "^"}


@dataclass
class Network:
    """One backbone as measured: its model name, its weights ("random" or "trained"), the group
    its points are fitted in (a model's random inits together) and the module, in eval mode."""

    model: str
    weights: str
    group: str
    module: torch.nn.Module


@dataclass
class Study:
    """Meshes and the networks measured on them."""

    meshes: list[tuple[str, np.ndarray, np.ndarray]]
    networks: list[Network] = field(default_factory=list)


SIGNALS = ("coordinates", "positions", "noise")


def fixed_signal(V: np.ndarray, channels: int, kind: str = "coordinates", seed: int = 0) -> np.ndarray:
    """x on the undeformed mesh, repeated to `channels` columns: its coordinates standardised per
    axis ("coordinates", a smooth signal of unit scale), its positions as they are ("positions":
    for a temporal run, the input of the patch at rest), or Gaussian noise per vertex and channel."""
    if kind == "noise":
        return np.random.default_rng(seed).standard_normal((len(V), channels)).astype(np.float32)
    if kind not in SIGNALS:
        raise ConfigError(f"--signal {kind}: choose one of {SIGNALS}")
    signal = V if kind == "positions" else (V - V.mean(0)) / np.maximum(V.std(0), 1e-12)
    return np.ascontiguousarray(np.tile(signal, (1, -(-channels // 3)))[:, :channels], dtype=np.float32)


def rms(a: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(a, dtype=np.float64))))


def random_networks(depth: int, width: int, inits: int, seed: int) -> list[Network]:
    """Every model's backbone (sn.config.model_names) at `inits` random initialisations (3
    coordinates in, 16 out)."""
    from sn.config import backbone_constructor, model_names

    networks = []
    for model in model_names():
        build = backbone_constructor(model)
        for init in range(inits):
            torch.manual_seed(seed + init)
            module = build(in_channels=3, out_channels=16, depth=depth, width=width).eval()
            networks.append(Network(model, "random", f"{model_label(model)}, random", module))
    return networks


def reinitialised(module: torch.nn.Module, seed: int) -> torch.nn.Module:
    """A copy of `module` with fresh random weights and BatchNorm statistics."""
    torch.manual_seed(seed)
    fresh = copy.deepcopy(module)
    for part in fresh.modules():
        if part is not fresh and hasattr(part, "reset_parameters"):
            part.reset_parameters()
    return fresh.eval()


def run_studies(folders: Sequence[Path], meshes, count: int, inits: int, seed: int) -> list[Study]:
    """Per trained run below `folders`: its backbones, trained and re-initialised, on `meshes` or
    else on `count` of its own test meshes (each fixed kind of its test split)."""
    from sn.errors import UserError
    from sn.predict import load_run
    from sn.report import find_runs
    from sn.checkpoints import CHECKPOINT
    from sn.config import build_data

    studies, skipped = [], []
    for run in find_runs(folders):
        if not (run.folder / CHECKPOINT).is_file():
            skipped.append(f"{run.folder}: no {CHECKPOINT}")
            print(f"skipped {skipped[-1]}", file=sys.stderr)
            continue
        try:
            cfg, task, _, _ = load_run(run.folder)
        except UserError as err:  # one stale or damaged run: the others are still measured
            skipped.append(f"{run.folder}: {err}")
            print(f"skipped {skipped[-1]}", file=sys.stderr)
            continue
        study = Study(meshes if meshes else test_meshes(build_data(cfg, task), count, run.folder.name))
        names = {id(module): name for name, module in task.named_modules()}
        model = str(cfg.model.name)
        for backbone in task.backbones:
            where = f"{model_label(model)} {names[id(backbone)]} ({run.folder.name})"
            study.networks.append(Network(model, "trained", f"{where}, trained", backbone.eval()))
            for init in range(inits):
                study.networks.append(
                    Network(model, "random", f"{where}, random", reinitialised(backbone, seed + init))
                )
        studies.append(study)
    if not studies:
        raise ConfigError(f"no run below {', '.join(map(str, folders))} can be measured: {'; '.join(skipped)}")
    return studies


def test_meshes(datamodule, count: int, name: str) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """`count` meshes of each fixed kind of the data module's test split, spread over it."""
    from sn.tasks.base import spread_indices

    datamodule.prepare_data()
    datamodule.setup()
    found = []
    for kind, fixed in datamodule.datasets["test"].fixed_meshes().items():
        built = fixed.build()
        found += [(f"{name} test {kind} {i}", *built[i]) for i in spread_indices(count, len(built))]
    if not found:
        raise ConfigError(f"{name}: its test split has no fixed meshes; give meshes with --mesh")
    return found


def mesh_files(paths: Sequence[str]) -> list[tuple[str, np.ndarray, np.ndarray]]:
    meshes = []
    for path in paths:
        try:
            V, F = load_mesh(path)
            validate_mesh(V, F, name=path)
        except MeshError as err:
            raise MeshError(f"--mesh {path}: {err}") from None
        meshes.append((Path(path).name, V, F))
    return meshes


def measure(
    study: Study, draws: int, seed: int, signal: str = "coordinates", families=DEFORMATIONS
) -> tuple[list[dict], list[str]]:
    """Every (mesh, deformation, magnitude, draw, network) point of the study, and the deformations
    skipped because the deformed mesh was invalid (each named)."""
    names = sorted({name for n in study.networks for name in n.module.required_fields})
    points, skipped = [], []
    for index, (mesh, V, F) in enumerate(study.meshes):
        V = np.asarray(V, dtype=np.float64)
        channels = {n.module.input.in_features for n in study.networks}
        signals = {c: torch.from_numpy(fixed_signal(V, c, signal, seed + index)) for c in channels}
        scale = {c: rms(x.numpy()) for c, x in signals.items()}
        fields = fields_of(V, F, names)
        for network in study.networks:
            if network.weights == "random":
                calibrate(network.module, V, F, fields, seed + 7919 * (index + 1))
        meshes = packed_copies(F, len(V), fields)
        before = [_outputs(n.module, signals, meshes) for n in study.networks]
        for family, kind, deform, magnitude in _deformations(families):
            for draw in range(draws):
                what = f"{mesh}: {kind} {magnitude:g}, draw {draw}"
                try:
                    moved = rigidly_aligned(V, deform(V, F, magnitude, seed + 1000 * index + draw))
                    # The connectivity is the mesh's own: only degenerate or non-finite faces can appear.
                    check_face_areas(moved, face_areas(moved, F), name=what)
                except MeshError as err:
                    skipped.append(str(err))
                    continue
                # The theorem's τ is smooth: a fold that turns a face over is not one.
                flipped = int(flipped_faces(V, moved, F).sum())
                if flipped:
                    skipped.append(f"{what}: {flipped} faces turned over")
                    continue
                measures = deformation_measures(V, moved, F)
                summary = {"quality_min": float(triangle_quality(moved, F).min())} | {
                    f"{k}_{stat}": float(getattr(v, stat)()) for k, v in measures.items() for stat in ("max", "mean")
                }
                deformed = packed_copies(F, len(V), fields_of(moved, F, names))
                for network, output in zip(study.networks, before):
                    change = _outputs(network.module, signals, deformed) - output
                    points.append(
                        {
                            "mesh": mesh,
                            "family": family,
                            "kind": kind,
                            "magnitude": magnitude,
                            "draw": draw,
                            "model": network.model,
                            "weights": network.weights,
                            "group": network.group,
                            **summary,
                            "change": rms(change) / scale[network.module.input.in_features],
                        }
                    )
    return points, skipped


def _deformations(families):
    """(family, kind, deform, magnitude) for every magnitude of every kind of `families`."""
    for family, kinds in families.items():
        for kind, deform, magnitudes in kinds:
            for magnitude in magnitudes:
                yield family, kind, deform, magnitude


def fields_of(V, F, names) -> dict:
    """The mesh's fields of `names` (none for a backbone that reads none)."""
    return mesh_fields(V, F, names) if names else {}


def packed_copies(F, vertices: int, fields: dict, copies: int = 1):
    """`copies` of one mesh packed in a batch, with its fields."""
    return pack_meshes([F] * copies, [vertices] * copies, [fields] * copies if fields else ())


def _outputs(module, signals, meshes) -> np.ndarray:
    with torch.no_grad():
        return module(signals[module.input.in_features], meshes).double().numpy()


CALIBRATION_SIGNALS = 8


def calibrate(module: torch.nn.Module, V: np.ndarray, F: np.ndarray, fields: dict, seed: int) -> None:
    """Set `module`'s BatchNorm statistics to those of one pass over CALIBRATION_SIGNALS copies of
    (V, F) with its `fields`, packed in one batch, each with its own Gaussian signal."""
    channels = module.input.in_features
    signals = [fixed_signal(V, channels, "noise", seed + k) for k in range(CALIBRATION_SIGNALS)]
    meshes = packed_copies(F, len(V), fields, CALIBRATION_SIGNALS)
    for norm in batch_norms(module):
        norm.reset_running_stats()
        norm.momentum = None  # a cumulative average: after one pass, that pass's statistics
    module.train()
    with torch.no_grad():
        module(torch.from_numpy(np.concatenate(signals)), meshes)
    module.eval()


def fits(points: list[dict]) -> list[dict]:
    """Per group and family: the slope through the origin of the change against each measure (the
    empirical β) and Spearman's ρ, on the sup and on the mean of the per-face measures."""
    rows = []
    for group in dict.fromkeys(p["group"] for p in points):
        for family in DEFORMATIONS:
            chosen = [p for p in points if p["group"] == group and p["family"] == family]
            if not chosen:
                continue
            change = np.array([p["change"] for p in chosen])
            row = {
                "group": group,
                "model": chosen[0]["model"],
                "weights": chosen[0]["weights"],
                "family": family,
                "points": len(chosen),
                "change_max": float(change.max()),
            }
            for measure in MEASURES:
                for stat in ("max", "mean"):
                    x = np.array([p[f"{measure}_{stat}"] for p in chosen])
                    row[f"{measure}_{stat}_range"] = [float(x.min()), float(x.max())]
                    row[f"beta_{measure}_{stat}"] = float(x @ change / (x @ x)) if x @ x > 0 else None
                    constant = np.ptp(change) <= 1e-12 * max(1.0, change.max()) or np.ptp(x) == 0
                    row[f"rho_{measure}_{stat}"] = None if constant else float(spearmanr(x, change).statistic)
            rows.append(row)
    return rows


def _number(value) -> str:
    return "-" if value is None else f"{value:.3g}"


def table(rows: list[dict], skipped: list[str]) -> str:
    """Markdown: the fits per group and family, then the bending-to-stretching ratio of each slope."""
    lines = [
        "| Backbone | Family | Points | ‖∇τ∇τ* − 1‖∞ | ‖∇τ − 1‖∞ | max ‖ΔΦ‖/‖x‖ | "
        "β vs ‖∇τ∇τ* − 1‖∞ (ρ) | β vs ‖∇τ − 1‖∞ (ρ) | β vs mean ‖∇τ∇τ* − 1‖ (ρ) | β vs mean ‖∇τ − 1‖ (ρ) |",
        "|---" * 10 + "|",
    ]
    for r in rows:
        ranges = [f"{r[f'{m}_max_range'][0]:.3g}-{r[f'{m}_max_range'][1]:.3g}" for m in MEASURES]
        slopes = [
            f"{_number(r[f'beta_{m}_{s}'])} ({_number(r[f'rho_{m}_{s}'])})" for s in ("max", "mean") for m in MEASURES
        ]
        lines.append(
            f"| {r['group']} | {r['family']} | {r['points']} | {' | '.join(ranges)} | {_number(r['change_max'])} | "
            + " | ".join(slopes)
            + " |"
        )
    lines += [
        "",
        "Bending β over stretching β, per measure: where a backbone's change tracks a measure, one β "
        "serves both families and the ratio is near 1.",
        "",
        "| Backbone | vs ‖∇τ∇τ* − 1‖∞ | vs ‖∇τ − 1‖∞ | vs mean ‖∇τ∇τ* − 1‖ | vs mean ‖∇τ − 1‖ |",
        "|---|---|---|---|---|",
    ]
    for group in dict.fromkeys(r["group"] for r in rows):
        by_family = {r["family"]: r for r in rows if r["group"] == group}
        if set(by_family) != set(DEFORMATIONS):
            continue
        bending, stretching = by_family["bending"], by_family["stretching"]
        cells = []
        for stat in ("max", "mean"):
            for m in MEASURES:
                b, s = bending[f"beta_{m}_{stat}"], stretching[f"beta_{m}_{stat}"]
                cells.append("-" if b is None or s is None or s <= 0 else f"{b / s:.3g}")
        lines.append(f"| {group} | " + " | ".join(cells) + " |")
    if skipped:
        lines += ["", f"{len(skipped)} deformations skipped, their mesh invalid or folded:"] + [
            f"- {s}" for s in skipped
        ]
    return "\n".join(lines)


def figure(group: str, points: list[dict], rows: list[dict]) -> np.ndarray:
    """The relative output change against each measure, its sup over the faces (the theorem's) in
    the top row and its mean below, on log axes: a colour per family, a marker per kind, and each
    family's fitted β as a line."""
    fig = Figure(figsize=(9, 7), dpi=100)
    FigureCanvasAgg(fig)
    chosen = [p for p in points if p["group"] == group]
    moved = any(p["change"] > 0 for p in chosen)
    for row, (stat, name) in enumerate((("max", "max over faces"), ("mean", "mean over faces"))):
        for column, measure in enumerate(MEASURES):
            ax = fig.add_subplot(2, 2, 2 * row + column + 1)
            for family, colour in FAMILY_COLOURS.items():
                for kind, marker in KIND_MARKERS.items():
                    mine = [p for p in chosen if p["family"] == family and p["kind"] == kind]
                    if mine:
                        ax.scatter(
                            [p[f"{measure}_{stat}"] for p in mine],
                            [p["change"] for p in mine],
                            s=14,
                            c=colour,
                            marker=marker,
                            alpha=0.6,
                            label=f"{family}: {kind}",
                        )
                fit = next((r for r in rows if r["group"] == group and r["family"] == family), None)
                if fit is not None and fit[f"beta_{measure}_{stat}"] and moved:
                    low, high = fit[f"{measure}_{stat}_range"]
                    beta = fit[f"beta_{measure}_{stat}"]
                    ax.plot([low, high], [beta * low, beta * high], c=colour, lw=1.2, label=f"{family}: β = {beta:.3g}")
            ax.set_xlabel(f"{MEASURES[measure]} ({name})", fontsize=9)
            ax.set_ylabel("‖Φ(M; x) − Φ(τ(M); x)‖ / ‖x‖", fontsize=9)
            if moved:  # proportional changes show as lines of slope 1
                ax.set_xscale("log")
                ax.set_yscale("log")
                ax.xaxis.set_minor_formatter(NullFormatter())
            else:
                ax.set_xlim(left=0)
                ax.text(
                    0.5,
                    0.75,
                    "no change: this backbone never reads the geometry",
                    transform=ax.transAxes,
                    ha="center",
                    fontsize=8,
                )
            ax.legend(fontsize=6)
            ax.tick_params(labelsize=7)
    fig.suptitle(f"{group}: output change against the deformation measures", fontsize=10)
    fig.tight_layout()
    return figure_pixels(fig.canvas)


# The fewest vertices a benchmark shape is remeshed to: a choice, below which a remeshed source
# no longer has the shape's limbs, so its deformations measure little.
MIN_VERTICES = 100


def check_flags(args) -> None:
    """ConfigError naming the flag for a count that would measure nothing, or a file as --out."""
    for flag, value, least in (
        ("--meshes", args.meshes, 1),
        ("--inits", args.inits, 1),
        ("--draws", args.draws, 1),
        ("--depth", args.depth, 1),
        ("--width", args.width, 1),
        ("--vertices", args.vertices, MIN_VERTICES),
    ):
        if value < least:
            raise ConfigError(f"{flag} {value}: give {least} or more")
    if args.threads is not None and args.threads < 1:
        raise ConfigError(f"--threads {args.threads}: give a positive number of CPU threads, or leave it out")
    if args.out:
        check_destination(Path(args.out), "--out")
        if Path(args.out).exists() and not Path(args.out).is_dir():
            raise ConfigError(f"--out {args.out} is a file; give a folder to write the tables and pictures into")


def stability(args) -> tuple[Path, str]:
    check_flags(args)
    out = Path(args.out or f"outputs/stability/{time.strftime('%Y-%m-%d_%H-%M-%S')}")
    if out.exists() and any(out.iterdir()) and not args.force:
        raise ConfigError(f"--out {out} already holds files; give another folder or --force")
    meshes = mesh_files(args.mesh)
    if args.runs:
        studies = run_studies([Path(r) for r in args.runs], meshes, args.meshes, args.inits, args.seed)
    else:
        if not meshes:
            shapes = benchmark_shapes(args.meshes, args.vertices)
            meshes = [(f"benchmark shape {i}", V, F) for i, (V, F) in enumerate(shapes)]
        studies = [Study(meshes, random_networks(args.depth, args.width, args.inits, args.seed))]
    points, skipped = [], []
    for study in studies:
        found, lost = measure(study, args.draws, args.seed, args.signal)
        points += found
        skipped += lost
    rows = fits(points)
    text = table(rows, skipped)
    write_file(out, "table.md", text + "\n")
    settings = {k: v for k, v in vars(args).items() if k not in ("force",)}
    write_file(
        out,
        "stability.json",
        json.dumps({"settings": settings, "fits": rows, "points": points, "skipped": skipped}, indent=1),
    )
    from torch.utils.tensorboard import SummaryWriter

    groups = sorted(dict.fromkeys(p["group"] for p in points), key=lambda g: (paper_rank(_model_of(points, g)), g))
    with SummaryWriter(str(out)) as writer:  # in the folder itself: TensorBoard names the run by it
        for group in groups:
            image = figure(group, points, rows)
            write_file(out, f"stability-{_file_part(group)}.png", png_bytes(image))
            writer.add_image(f"stability/{group}", image, dataformats="HWC")
        writer.add_text("stability/table", text)
    return out, text


def _model_of(points: list[dict], group: str) -> str:
    return next(p["model"] for p in points if p["group"] == group)


def _file_part(group: str) -> str:
    return re.sub("-+", "-", "".join(c if c.isalnum() else "-" for c in group.lower())).strip("-")


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m sn.stability", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--runs", nargs="*", default=[], help="run or sweep folders: their trained backbones")
    parser.add_argument("--mesh", nargs="*", default=[], help="mesh files to deform (default: benchmark shapes)")
    parser.add_argument("--meshes", type=int, default=3, help="benchmark shapes, or test meshes of each kind a run")
    parser.add_argument("--vertices", type=int, default=2000, help="the benchmark shapes' vertex count")
    parser.add_argument("--depth", type=int, default=15, help="blocks of the random backbones (the paper's 15)")
    parser.add_argument("--width", type=int, default=128, help="width of the random backbones (the paper's 128)")
    parser.add_argument("--inits", type=int, default=3, help="random initialisations per backbone")
    parser.add_argument("--draws", type=int, default=1, help="random deformations per kind and magnitude")
    parser.add_argument("--signal", choices=SIGNALS, default="coordinates", help="the fixed input x")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    parser.add_argument("--out", help="output folder (default: outputs/stability/<time>)")
    parser.add_argument("--force", action="store_true", help="write into a folder that already holds files")
    args = parser.parse_args(argv)
    try:
        check_flags(args)
        if args.threads is not None:
            torch.set_num_threads(args.threads)
        out, text = stability(args)
    except UserError as err:
        raise SystemExit(f"error: {err}") from None
    print(text)
    print(f"\nwritten to {out}")


if __name__ == "__main__":
    main()
