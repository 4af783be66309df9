"""Benchmarks: `python -m sn.bench {step,profile,fields,data,statistics} [--json]`.

Every figure that is compared is measured side by side in the same process, with
the measurements interleaved, because absolute times on shared machines drift.
"""

from __future__ import annotations

import argparse
import itertools
import json
import resource
import statistics
import sys
import time
from collections.abc import Sequence

import numpy as np
import torch

from hydra.utils import get_class

from sn.data.collate import pack_meshes
from sn.geometry.fields import field_families, mesh_fields
from sn.geometry.mesh import grid_mesh
from sn.nn import count_parameters
from sn.nn.blocks import NormLinear
from sn.nn.norms import NORMS
from sn.errors import ConfigError, UserError
from sn.hardware import cpu_name_and_bf16_flags
from sn.tasks.base import Task
from sn.tasks.capabilities import Benchmarked, require
from sn.config import PRECISIONS, build_data, build_task, load_config, model_names


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _linear_shapes(model: torch.nn.Module, run) -> list[tuple[int, int, int]]:
    """(rows, in, out) of every Linear layer applied by `run()`: plain nn.Linear calls
    and the linear inside each NormLinear (which applies it in column slices). A backbone's
    input layer applied to parts (the VAE decoder's) is not a module call and is left out,
    which makes the bound smaller, never larger."""
    shapes = []

    def record(module, args, out):
        linear = module.linear if isinstance(module, NormLinear) else module
        shapes.append((out.shape[0], linear.in_features, linear.out_features))

    fused = {id(m.linear) for m in model.modules() if isinstance(m, NormLinear)}
    hooks = [
        m.register_forward_hook(record)
        for m in model.modules()
        if isinstance(m, NormLinear) or (isinstance(m, torch.nn.Linear) and id(m) not in fused)
    ]
    run()
    for hook in hooks:
        hook.remove()
    return shapes


def task_class(task: str) -> type[Task]:
    """The Task class of the task config `task` (conf/task/<task>.yaml)."""
    return get_class(load_config([f"task={task}"]).task._target_)


class _StepBench:
    """One model's training step on a batch of `patches`, built as `python -m sn.run` builds it,
    and the GEMM bound of that step: its Linear layers' GEMMs and the task's own products alone."""

    def __init__(self, task: str, model: str, patches, width: int, depth: int | None, device, precisions, norm: str):
        overrides = [f"task={task}", f"model={model}", f"model.width={width}", f"model.norm={norm}"]
        self.net = net = build_task(load_config(overrides + ([f"model.depth={depth}"] if depth else []))).to(device)
        ops = [mesh_fields(V, F, net.required_fields) for V, F in patches]
        self.meshes = pack_meshes([F for _, F in patches], [len(V) for V, _ in patches], ops)
        self.data = net.random_batch(self.meshes).to(device)
        self.optimizer = net.configure_optimizers()["optimizer"]
        self.device = device
        self.shapes = _linear_shapes(net, self.step)
        # The step's peak memory, read before the bound's own tensors exist.
        self.peak = (
            {"peak_cuda_mb": torch.cuda.max_memory_allocated(device) / 2**20}
            if device.type == "cuda"
            else {"peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}
        )
        self.weights = {p: self._layers(torch.bfloat16 if p == "bf16-mixed" else torch.float32) for p in precisions}
        # The task's own GEMM work beyond its layers (the correspondence loss's N1 x d x N2 products):
        # the forward product and the two of its backward, in row blocks written into buffers made
        # once, so that the bound holds GEMM time only, not the first touch of an N1 x N2 result.
        self.block_rows = net.gemm_rows
        self.products = [
            (
                torch.randn(m, k, device=device),
                torch.randn(k, n, device=device),
                torch.empty(m, k, device=device),
                torch.empty(k, n, device=device),
                torch.empty(min(m, self.block_rows), n, device=device),
            )
            for m, k, n in net.gemm_work(self.data)
        ]

    def _layers(self, dtype):
        return [
            (
                torch.randn(n, i, device=self.device, dtype=dtype, requires_grad=True),
                torch.nn.Linear(i, o, device=self.device, dtype=dtype),
                torch.randn(n, o, device=self.device, dtype=dtype),
            )
            for n, i, o in self.shapes
        ]

    def step(self, precision: str = "32-true"):
        # A new batch object each step, as in training: what operators derive once per batch
        # (MeshBatch.derived) is computed again, not read from the previous step's cache.
        data = self.data.to(self.device)
        with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=precision == "bf16-mixed"):
            loss = self.net.loss(data).mean()
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()

    def linears_only(self, precision: str = "32-true"):
        for x, linear, grad in self.weights[precision]:
            linear(x).backward(grad)
        rows = self.block_rows
        for a, b, grad_a, grad_b, block in self.products:
            grad_b.zero_()
            for start in range(0, len(a), rows):
                part = slice(start, start + rows)
                out = block[: len(a[part])]
                torch.mm(a[part], b, out=out)
                torch.mm(out, b.t(), out=grad_a[part])
                grad_b.addmm_(a[part].t(), out)


def _interleaved_medians(timings, warmup: int, repeats: int, device: torch.device):
    """Each (bench, precision) of `timings` timed `repeats` times, interleaved so that drift hits all
    alike, after `warmup` rounds: its step times, and the medians (step, GEMM bound) of each."""

    def timed(fn, precision) -> float:
        # Each timed call follows an untimed call of the same function, as a training step follows
        # a step: what the other function allocated or evicted is not charged to this one.
        fn(precision)
        _sync(device)
        start = time.perf_counter()
        fn(precision)
        _sync(device)
        return time.perf_counter() - start

    for _ in range(warmup):
        for timing, precision in timings:
            timing.step(precision)
            timing.linears_only(precision)
    # One list of step times and one of bound times per timing, in the order of `timings`.
    step_times = [[] for _ in timings]
    bound_times = [[] for _ in timings]
    for _ in range(repeats):
        for key, (timing, precision) in enumerate(timings):
            step_times[key].append(timed(timing.step, precision))
            bound_times[key].append(timed(timing.linears_only, precision))
    medians = [(statistics.median(s), statistics.median(b)) for s, b in zip(step_times, bound_times)]
    return step_times, medians


def _by_precision(precisions: Sequence[str], medians: list[tuple[float, float]]) -> dict:
    """Each precision's step, bound and their ratio, and its step over the first's (none for one)."""
    if len(precisions) < 2:
        return {}
    first, (first_step, _) = precisions[0], medians[0]
    found = {"precisions": list(precisions)}
    for key, p in enumerate(precisions):
        s, b = medians[key]
        found.update({f"step_s_{p}": s, f"gemm_bound_s_{p}": b, f"ratio_{p}": s / b})
        if p != first:
            found[f"step_{p}_over_{first}"] = s / first_step
    return found


def _check_precisions(precisions: Sequence[str]) -> None:
    unknown = set(precisions) - set(PRECISIONS)
    if unknown or not precisions:
        raise ValueError(f"--precision {' '.join(precisions)}: choose from {', '.join(PRECISIONS)}")


def _bench_patches(task: str, batch: int | None, vertices: int | None) -> tuple[int, list]:
    """The task's meshes for a step: `batch` of about `vertices` vertices (None: its bench_batch)."""
    kind = task_class(task)
    require(kind, Benchmarked)
    batch, vertices = batch or kind.bench_batch[0], vertices or kind.bench_batch[1]
    return batch, kind.bench_meshes(batch, vertices)


def _machine(device: torch.device) -> dict:
    """What a timing ran on: the device, torch's threads, and the CPU with its bf16 flags or the GPU."""
    return {
        "device": str(device),
        "threads": torch.get_num_threads(),
        **(cpu_name_and_bf16_flags() if device.type == "cpu" else {"gpu": torch.cuda.get_device_name(device)}),
    }


def bench_step(
    task: str,
    model: str,
    batch: int | None,
    vertices: int | None,
    depth: int | None,
    width: int,
    device: str,
    repeats: int,
    warmup: int,
    precisions: Sequence[str] = ("32-true",),
    against: str | None = None,
    norm: str = "batch",
) -> dict:
    """One training step of `task` with `model` (forward, backward, optimiser) on `batch` real
    meshes of about `vertices` vertices (Benchmarked.bench_meshes; None: Benchmarked.bench_batch),
    built as `python -m sn.run` builds them, against its Linear layers' GEMMs and the task's own
    GEMM work (Benchmarked.gemm_work) alone; with the process's peak memory.
    `depth` None keeps the task's own depth (its config's). Each of `precisions` gets its own step
    time and GEMM bound, all interleaved; under "bf16-mixed" the step runs in torch.autocast as
    Lightning's bf16-mixed does, and its bound has the Linear layers' GEMMs in bfloat16 and the task's
    own products in float32, where the step keeps them (sn.nn.similarity). With `against`, a second
    model's step on the same meshes is timed interleaved with the first (at the first precision), and
    the result adds its times and the ratio of the two steps. `norm` is model.norm, for both models."""
    _check_precisions(precisions)
    device = bench_device(device)
    torch.manual_seed(0)
    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    batch, patches = _bench_patches(task, batch, vertices)
    bench = _StepBench(task, model, patches, width, depth, device, precisions, norm)
    net, meshes = bench.net, bench.meshes
    depth = net.summary()["depth"]
    other = _StepBench(task, against, patches, width, depth, device, precisions[:1], norm) if against else None
    timings = [(bench, p) for p in precisions] + ([(other, precisions[0])] if other else [])
    step_times, medians = _interleaved_medians(timings, warmup, repeats, device)
    step_s, bound_s = medians[0]
    compared = {}
    if other:
        other_step, other_bound = medians[-1]
        compared = {
            "against": against,
            "against_params": count_parameters(other.net),
            "against_step_s": other_step,
            "against_gemm_bound_s": other_bound,
            "against_ratio": other_step / other_bound,
            "step_over_against": step_s / other_step,
        }
    return {
        "task": task,
        "model": model,
        "params": count_parameters(net),
        "fields": list(net.required_fields),
        "batch": batch,
        "rows": meshes.num_vertices,
        "faces": meshes.num_faces,
        "depth": depth,
        "width": width,
        "norm": norm,
        **_machine(device),
        "precision": precisions[0],
        "step_s": step_s,
        "gemm_bound_s": bound_s,
        "ratio": step_s / bound_s,
        "step_s_all": step_times[0],
        **_by_precision(precisions, medians),
        **compared,
        "linear_calls": len(bench.shapes),
        "task_products": len(bench.products),
        **bench.peak,
        "rss_before_mb": rss_before,
    }


def bumpy_grid(vertices: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """An open, bumpy height-field grid of about `vertices` vertices."""
    side = max(2, int(round(np.sqrt(vertices))))
    u, v = np.meshgrid(np.linspace(0, 1, side), np.linspace(0, 1, side), indexing="ij")
    rng = np.random.default_rng(seed)
    return grid_mesh(side, 0.05 * np.sin(6 * u) * np.cos(5 * v) + 0.002 * rng.standard_normal(u.shape))


def bench_fields(vertices: int, repeats: int) -> dict:
    """The median time of each mesh-field family's computation (sn.geometry.fields, named by its
    first field) on a bumpy grid, the families interleaved."""
    V, F = bumpy_grid(vertices)
    families = field_families()
    times = {family.names[0]: [] for family in families}
    for family in families:  # warm-up
        family.compute(V, F)
    for _ in range(repeats):
        for family in families:
            start = time.perf_counter()
            family.compute(V, F)
            times[family.names[0]].append(time.perf_counter() - start)
    return {"vertices": len(V), "faces": len(F), **{f"{name}_s": statistics.median(t) for name, t in times.items()}}


def bench_data(
    task: str,
    model: str,
    experiment: str,
    batch: int | None,
    steps: int,
    workers: int | None,
    overrides: Sequence[str] = (),
) -> dict:
    """The training loop's wait for batches from the task's own data module and loader, at
    `experiment`'s data with config `overrides` (generated into the cache first, if missing;
    timed as prepare_s)."""
    overrides = [f"task={task}", f"model={model}", f"experiment={experiment}", *overrides]
    overrides += [f"data.batch_size={batch}"] * (batch is not None)
    overrides += [f"data.num_workers={workers}"] * (workers is not None)
    cfg = load_config(overrides)
    net = build_task(cfg)
    dm = build_data(cfg, net)
    start = time.perf_counter()
    dm.prepare_data()
    dm.setup()
    prepare = time.perf_counter() - start
    optimizer = net.configure_optimizers()["optimizer"]
    waits, computes = [], []
    loader = iter(dm.train_dataloader())
    for i in range(steps + 1):
        start = time.perf_counter()
        try:
            batch_data = next(loader)
        except StopIteration:
            loader = iter(dm.train_dataloader())
            batch_data = next(loader)
        fetched = time.perf_counter()
        loss = net.loss(batch_data).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        if i:  # the first fetch includes starting the workers
            waits.append(fetched - start)
            computes.append(time.perf_counter() - fetched)
    wait, compute = sum(waits), sum(computes)
    return {
        "task": task,
        "model": model,
        "experiment": experiment,
        "batch": cfg.data.batch_size,
        "workers": cfg.data.num_workers,
        "prepare_s": prepare,
        "wait_s_per_step": wait / steps,
        "compute_s_per_step": compute / steps,
        "wait_fraction": wait / (wait + compute),
    }


def bench_statistics(task: str, model: str, experiment: str, steps: int, overrides: Sequence[str] = ()) -> dict:
    """What precise BatchNorm (sn.tasks.statistics) costs at `experiment`'s data and the run's
    config: a training step, the validation pass, and recomputing the statistics over the
    config's validation and final batch counts, each timed in this process, side by side."""
    from sn.tasks.statistics import recompute_running_statistics

    cfg = load_config([f"task={task}", f"model={model}", f"experiment={experiment}", *overrides])
    net = build_task(cfg)
    dm = build_data(cfg, net)
    dm.prepare_data()
    dm.setup()
    optimizer = net.configure_optimizers()["optimizer"]
    batches = list(itertools.islice(dm.statistics_loader(cfg.seed), steps + 1))
    net.train()
    step_times = []
    for i, batch_data in enumerate(batches):
        start = time.perf_counter()
        loss = net.loss(batch_data).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        if i:  # the first step warms up
            step_times.append(time.perf_counter() - start)
    step = sum(step_times) / len(step_times)
    net.eval()
    start = time.perf_counter()
    with torch.no_grad():
        for batch_data in dm.val_dataloader():
            net.validation_values(batch_data)
    validation = time.perf_counter() - start
    precise = cfg.callbacks.precise_batchnorm
    timed = {}
    for name in ("validation_batches", "final_batches"):
        count = int(precise[name])
        start = time.perf_counter()
        if count:
            recompute_running_statistics(net, dm.statistics_loader(cfg.seed), count, cfg.seed)
        timed[name] = (count, time.perf_counter() - start)
    interval = int(cfg.trainer.val_check_interval)
    (val_count, val_recompute), (final_count, final_recompute) = timed.values()
    return {
        "task": task,
        "model": model,
        "experiment": experiment,
        "step_s": step,
        "validation_s": validation,
        "validation_batches": val_count,
        "recompute_validation_s": val_recompute,
        "recompute_over_validation": val_recompute / validation,
        "val_check_interval": interval,
        "recompute_over_training_between_validations": val_recompute / (interval * step),
        "final_batches": final_count,
        "recompute_final_s": final_recompute,
        "recompute_final_in_steps": final_recompute / step,
    }


def bench_profile(
    task: str,
    model: str,
    batch: int | None,
    vertices: int | None,
    depth: int | None,
    width: int,
    device: str,
    repeats: int,
    warmup: int,
    precisions: Sequence[str] = ("32-true", "bf16-mixed"),
    top: int = 20,
    norm: str = "batch",
) -> dict:
    """Where a training step's time goes, per operation (torch.profiler's self time, so that nested
    calls are not counted twice), for each of `precisions` side by side: the same step as
    bench_step's, the precisions' steps interleaved over `repeats` rounds after `warmup`. The `top`
    operations by the first precision's time are listed, the rest summed as "other"; times are
    per step, in ms, and the profiler's overhead is in them, so compare rows, not these to step_s."""
    from torch.profiler import ProfilerActivity, profile

    _check_precisions(precisions)
    device = bench_device(device)
    torch.manual_seed(0)
    bench = _StepBench(task, model, _bench_patches(task, batch, vertices)[1], width, depth, device, precisions, norm)
    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if device.type == "cuda" else [])
    sn_functions = _sn_autograd_functions()  # after the task's build has imported every one it uses
    for _ in range(warmup):
        for precision in precisions:
            bench.step(precision)
    # precision: {operation, region or (region, operation): total self time, µs}
    times, region_times, pair_times = ({p: {} for p in precisions} for _ in range(3))
    for _ in range(repeats):
        for precision in precisions:
            with profile(activities=activities) as profiled:
                bench.step(precision)
                _sync(device)
            for event in profiled.events():
                own = event.self_cpu_time_total + getattr(event, "self_device_time_total", 0)
                region = _region(event, sn_functions)
                for table, key in ((times, event.name), (region_times, region), (pair_times, (region, event.name))):
                    table[precision][key] = table[precision].get(key, 0.0) + own

    def ranked(table: dict, label) -> tuple[list[dict], dict]:
        """The `top` keys by the first precision's time, in ms per step, and the rest summed."""
        first = table[precisions[0]]
        listed = sorted(first, key=first.get, reverse=True)[:top]
        per_step = {p: {key: t / repeats / 1e3 for key, t in table[p].items()} for p in precisions}
        rows = [{**label(key), **{f"ms_{p}": per_step[p].get(key, 0.0) for p in precisions}} for key in listed]
        rest = {p: sum(t for key, t in per_step[p].items() if key not in listed) for p in precisions}
        return rows, rest

    operations, other = ranked(times, lambda op: {"operation": op})
    regions, other_regions = ranked(region_times, lambda region: {"region": region})
    pairs, _ = ranked(pair_times, lambda key: {"region": key[0], "operation": key[1]})
    total = {p: sum(times[p].values()) / repeats / 1e3 for p in precisions}
    return {
        "task": task,
        "model": model,
        "rows": bench.meshes.num_vertices,
        "depth": bench.net.summary()["depth"],
        "width": width,
        "norm": norm,
        **_machine(device),
        "precisions": list(precisions),
        "repeats": repeats,
        "operations": operations,
        **{f"other_ms_{p}": other[p] for p in precisions},
        **{f"total_ms_{p}": total[p] for p in precisions},
        "regions": regions,
        **{f"other_regions_ms_{p}": other_regions[p] for p in precisions},
        "region_operations": pairs,
    }


# The autograd engine's frame around one backward node; the node's name follows the prefix.
_BACKWARD_NODE = "autograd::engine::evaluate_function: "


def _region(event, sn_functions: frozenset[str]) -> str:
    """The part of the step that a profiled operation's time belongs to: its nearest enclosing sn
    autograd function (its forward, named by its class, or its backward node), else its nearest
    enclosing backward node, else its outermost caller (a top-level operation such as aten::linear,
    or the optimiser's step). So a cast is charged to the sparse product or the norm that made it."""
    outermost = event
    while event is not None:
        if event.name in sn_functions:
            return event.name
        if event.name.startswith(_BACKWARD_NODE):
            return "backward: " + event.name.removeprefix(_BACKWARD_NODE)
        outermost, event = event, event.cpu_parent
    return outermost.name


def _sn_autograd_functions() -> frozenset[str]:
    """The class names of sn's own autograd functions (those imported so far), which torch's
    profiler records by name."""
    found, pending = set(), list(torch.autograd.Function.__subclasses__())
    while pending:
        cls = pending.pop()
        pending += cls.__subclasses__()
        if cls.__module__.startswith("sn."):
            found.add(cls.__name__)
    return frozenset(found)


def _print_profile(result: dict) -> None:
    precisions = result["precisions"]
    machine = f"{result['device']} ({result.get('cpu') or result.get('gpu')}), {result['threads']} threads"
    print(
        f"{result['task']} / {result['model']}: {result['rows']} rows, depth {result['depth']}, width "
        f"{result['width']}, model.norm={result['norm']}, {machine}; self time per step over "
        f"{result['repeats']} steps each"
    )
    totals = [("total", [result[f"total_ms_{p}"] for p in precisions])]
    _print_times(
        ["operation"],
        precisions,
        [((r["operation"],), [r[f"ms_{p}"] for p in precisions]) for r in result["operations"]],
        [(("other",), [result[f"other_ms_{p}"] for p in precisions]), *(((n,), v) for n, v in totals)],
    )
    print("\nBy region: the sn autograd function, backward node or top-level call each operation ran in")
    _print_times(
        ["region"],
        precisions,
        [((r["region"],), [r[f"ms_{p}"] for p in precisions]) for r in result["regions"]],
        [(("other",), [result[f"other_regions_ms_{p}"] for p in precisions]), *(((n,), v) for n, v in totals)],
    )
    print("\nBy region and operation")
    _print_times(
        ["region", "operation"],
        precisions,
        [((r["region"], r["operation"]), [r[f"ms_{p}"] for p in precisions]) for r in result["region_operations"]],
        [],
    )


def _print_times(names: list[str], precisions: list[str], rows, footer) -> None:
    """A markdown table of ms per precision, with the second precision's ratio to the first."""
    ratio = len(precisions) > 1
    header = [*names, *(f"{p} ms" for p in precisions)] + ([f"{precisions[1]} / {precisions[0]}"] if ratio else [])
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for labels, values in [*rows, *((labels + ("",) * (len(names) - 1), v) for labels, v in footer)]:
        cells = [*labels, *(f"{v:.2f}" for v in values)]
        if ratio:
            cells.append(f"{values[1] / values[0]:.2f}" if values[0] else "-")
        print("| " + " | ".join(cells) + " |")


def _print(result: dict, as_json: bool) -> None:
    if as_json:
        print(json.dumps(result))
        return
    if "operations" in result:
        _print_profile(result)
        return
    width = max(map(len, result))
    for key, value in result.items():
        if isinstance(value, float):
            value = f"{value:.4g}"
        elif isinstance(value, list):
            value = ", ".join(f"{v:.4g}" if isinstance(v, float) else str(v) for v in value)
        print(f"{key:<{width}}  {value}")


# The least of each count flag that measures something (None: the flag is not set). A choice for
# --vertices: a grid or patch of fewer than 16 vertices has almost no interior, so its timing
# measures the call's overhead and not the operator.
LEAST = {"batch": 1, "vertices": 16, "depth": 1, "width": 1, "repeats": 1, "warmup": 0, "steps": 1, "top": 1}
LEAST |= {"workers": 0, "threads": 1}


def bench_device(name: str) -> torch.device:
    """The torch device `--device` names; ConfigError for one that this torch cannot run on."""
    try:
        device = torch.device(name)
    except RuntimeError:
        raise ConfigError(f"--device {name}: not a torch device; give cpu or cuda") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(
            f"--device {name}: this torch ({torch.__version__}) sees no CUDA device (a CPU build, or no GPU "
            "here); give --device cpu, or run on a machine with a GPU and a CUDA build of torch"
        )
    if device.type not in ("cpu", "cuda"):
        raise ConfigError(f"--device {name}: sn.bench times cpu or cuda")
    return device


def check_counts(args) -> None:
    """ConfigError naming the flag, for a count below what measures anything (LEAST)."""
    for name, least in LEAST.items():
        value = getattr(args, name, None)
        if value is not None and value < least:
            raise ConfigError(f"--{name} {value}: give {least} or more")


def _add_step_arguments(parser: argparse.ArgumentParser, precisions: list[str]) -> None:
    """The arguments that build a training step to time or profile, as `step` and `profile` take them."""
    parser.add_argument("--task", default="temporal", help="a task config of conf/task")
    parser.add_argument("--model", default="dirac", choices=model_names())
    parser.add_argument("--batch", type=int, default=None, help="meshes (default: the task's bench_batch)")
    parser.add_argument("--vertices", type=int, default=None, help="per mesh (default: the task's bench_batch)")
    parser.add_argument("--depth", type=int, default=None, help="blocks per backbone (default: the paper's)")
    parser.add_argument("--width", type=int, default=128)
    parser.add_argument("--norm", default="batch", choices=NORMS, help="model.norm (sn.nn.norms)")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument(
        "--precision",
        nargs="+",
        default=precisions,
        choices=PRECISIONS,
        help="one or more, side by side (e.g. --precision 32-true bf16-mixed); the first is the reference",
    )


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m sn.bench", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    step = sub.add_parser("step", help="training-step time against the Linear layers' GEMM time")
    _add_step_arguments(step, ["32-true"])
    step.add_argument("--against", choices=model_names(), help="a second model, timed interleaved with the first")
    profiled = sub.add_parser("profile", help="a training step's self time per operation, precisions side by side")
    _add_step_arguments(profiled, ["32-true", "bf16-mixed"])
    profiled.add_argument("--top", type=int, default=20, help="operations listed (the rest: other)")
    ops = sub.add_parser("fields", help="time each mesh-field family's computation on a mesh of about N vertices")
    ops.add_argument("--vertices", type=int, default=6890)
    ops.add_argument("--repeats", type=int, default=5)
    data = sub.add_parser("data", help="the training loop's wait for the task's data loader")
    data.add_argument("--task", default="temporal", help="a task config of conf/task")
    data.add_argument("--model", default="dirac", choices=model_names())
    data.add_argument("--experiment", default="smoke", help="the preset whose data to load (generated if missing)")
    data.add_argument("--batch", type=int, default=None, help="default: the preset's data.batch_size")
    data.add_argument("--steps", type=int, default=6)
    data.add_argument("--workers", type=int, default=None, help="default: the preset's data.num_workers")
    data.add_argument("overrides", nargs="*", help="config overrides, as for python -m sn.run")
    stats = sub.add_parser("statistics", help="what precise BatchNorm costs: per validation and at the end")
    stats.add_argument("--task", default="temporal", help="a task config of conf/task")
    stats.add_argument("--model", default="dirac", choices=model_names())
    stats.add_argument("--experiment", default="quick", help="the preset whose data and config to use")
    stats.add_argument("--steps", type=int, default=10, help="training steps timed")
    stats.add_argument("overrides", nargs="*", help="config overrides, as for python -m sn.run")
    for p in (step, profiled, ops, data, stats):
        p.add_argument("--json", action="store_true", help="print one JSON object")
    return parser


def _run(args) -> dict:
    if args.command in ("step", "profile"):
        built = (args.task, args.model, args.batch, args.vertices, args.depth, args.width, args.device)
        timing = (args.repeats, args.warmup, args.precision)
        if args.command == "step":
            return bench_step(*built, *timing, args.against, args.norm)
        return bench_profile(*built, *timing, args.top, args.norm)
    if args.command == "fields":
        return bench_fields(args.vertices, args.repeats)
    if args.command == "statistics":
        return bench_statistics(args.task, args.model, args.experiment, args.steps, args.overrides)
    return bench_data(args.task, args.model, args.experiment, args.batch, args.steps, args.workers, args.overrides)


def main(argv=None) -> None:
    args = _parser().parse_args(argv)
    try:
        check_counts(args)
        if getattr(args, "threads", None):
            torch.set_num_threads(args.threads)
        result = _run(args)
    except UserError as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(1)
    _print(result, args.json)


if __name__ == "__main__":
    main(sys.argv[1:])
