import json

import pytest
from conftest import shipped_network
import torch

from sn import bench
from sn.nn import count_parameters


@pytest.mark.slow  # 16-18 s on 2 cores: keeps the default suite under 10 min
def test_step_benchmark_builds_the_task_as_a_run_does():
    result = bench.bench_step(
        "temporal", "dirac", batch=2, vertices=120, depth=3, width=8, device="cpu", repeats=2, warmup=1
    )
    assert (result["task"], result["model"], result["depth"], result["width"]) == ("temporal", "dirac", 3, 8)
    # Two real patches of about 120 vertices each, packed.
    assert isinstance(result["rows"], int) and 0.8 * 2 * 120 <= result["rows"] <= 1.1 * 2 * 120
    # input + head Linear, plus two NormLinear halves per block
    assert result["linear_calls"] == 2 + 2 * 3
    assert result["step_s"] > 0 and result["gemm_bound_s"] > 0 and len(result["step_s_all"]) == 2
    # The temporal task's backbone: 3 x 2 frames in, 3 x 40 out.
    assert result["params"] == count_parameters(shipped_network("dirac", 6, 120, depth=3, width=8))
    assert result["fields"] == ["dirac", "dirac_adj"]


def test_step_benchmark_and_profile_take_the_models_norm(capsys):
    tiny = ["--depth", "1", "--width", "8", "--batch", "2", "--vertices", "120", "--repeats", "1", "--warmup", "0"]
    bench.main(["step", "--model", "laplace", "--norm", "graph", *tiny, "--json"])
    result = json.loads(capsys.readouterr().out)
    assert result["norm"] == "graph"
    assert result["params"] == count_parameters(shipped_network("laplace", 6, 120, depth=1, width=8, norm="graph"))
    assert result["params"] != count_parameters(shipped_network("laplace", 6, 120, depth=1, width=8))
    bench.main(["profile", "--model", "laplace", "--norm", "layer", *tiny, "--precision", "32-true"])
    assert "model.norm=layer" in capsys.readouterr().out.splitlines()[0]


@pytest.mark.slow  # 16-18 s on 2 cores: keeps the default suite under 10 min
def test_step_benchmark_of_the_vae_runs_encoder_and_decoder():
    result = bench.bench_step(
        "vae", "laplace", batch=2, vertices=120, depth=None, width=8, device="cpu", repeats=2, warmup=1
    )
    assert (result["task"], result["depth"]) == ("vae", 5), "the VAE's own depth: 5 blocks in each backbone"
    encoder, decoder = (
        count_parameters(shipped_network("laplace", i, o, depth=5, width=8)) for i, o in ((3, 8), (102, 3))
    )
    assert result["params"] == encoder + decoder + (8 * 200 + 200) + 1  # + posterior map and decoder σ
    # Per backbone: input + head Linear and two halves per block, less the decoder's input layer
    # (applied to its parts by slices, not called as a module); then the posterior's Linear.
    assert result["linear_calls"] == 2 * (2 + 2 * 5) - 1 + 1
    assert result["fields"] == ["laplacian"]


def test_the_profile_splits_each_precisions_step_by_operation_side_by_side(capsys):
    tiny = ["--depth", "1", "--width", "8", "--batch", "2", "--vertices", "120", "--repeats", "1", "--warmup", "0"]
    bench.main(["profile", *tiny, "--top", "40", "--json"])
    result = json.loads(capsys.readouterr().out)
    assert result["precisions"] == ["32-true", "bf16-mixed"] and (result["task"], result["model"]) == (
        "temporal",
        "dirac",
    )
    operations = [row["operation"] for row in result["operations"]]
    # Dirac's sparse products are there, as the autograd function that carries them (sn.nn.sparse).
    assert "_SparseProduct" in operations and len(operations) <= 40
    first = [row["ms_32-true"] for row in result["operations"]]
    assert first == sorted(first, reverse=True), "listed by the reference precision's time"
    for precision in result["precisions"]:
        listed = sum(row[f"ms_{precision}"] for row in result["operations"])
        assert listed + result[f"other_ms_{precision}"] == pytest.approx(result[f"total_ms_{precision}"])
        assert result[f"total_ms_{precision}"] > 0
    bench.main(["profile", *tiny, "--precision", "32-true"])
    table = capsys.readouterr().out.splitlines()
    assert table[1] == "| operation | 32-true ms |" and "| total | " in table[table.index("") - 1]


def test_the_profile_charges_each_operation_to_the_sn_function_or_backward_node_it_ran_in(capsys):
    tiny = ["--depth", "1", "--width", "8", "--batch", "2", "--vertices", "120", "--repeats", "1", "--warmup", "0"]
    bench.main(["profile", *tiny, "--top", "1000", "--json"])
    result = json.loads(capsys.readouterr().out)
    regions = {row["region"]: row for row in result["regions"]}
    for precision in result["precisions"]:
        in_regions = sum(row[f"ms_{precision}"] for row in result["regions"])
        assert in_regions + result[f"other_regions_ms_{precision}"] == pytest.approx(result[f"total_ms_{precision}"])
    assert {"_SparseProduct", "backward: _SparseProductBackward", "_FoldedNormLinear", "_ELU"} <= set(regions)
    pairs = {(row["region"], row["operation"]): row for row in result["region_operations"]}
    # The CSR product runs inside the sparse function, and under bf16-mixed so do the casts it
    # makes (its products are float32, sn.nn.sparse); the Linear layers' GEMMs are not charged to it.
    assert pairs["_SparseProduct", "aten::addmm"]["ms_32-true"] > 0
    assert pairs["_SparseProduct", "aten::copy_"]["ms_bf16-mixed"] > 0
    assert pairs["backward: _SparseProductBackward", "aten::addmm"]["ms_32-true"] > 0
    assert ("aten::linear", "aten::addmm") in pairs
    for (region, operation), row in pairs.items():
        assert row["ms_32-true"] <= regions[region]["ms_32-true"] + 1e-9


def test_field_benchmark_on_a_grid(capsys):
    bench.main(["fields", "--vertices", "400", "--repeats", "2", "--json"])
    result = json.loads(capsys.readouterr().out)
    assert result["vertices"] == 400 and result["faces"] == 2 * 19 * 19
    from sn.geometry.fields import field_families

    families = {f"{family.names[0]}_s" for family in field_families()}  # each family of the registry, timed
    assert {"laplacian_s", "dirac_s", "corner_edges_s"} <= families
    assert set(result) == {"vertices", "faces"} | families


@pytest.mark.parametrize(
    "task",
    [
        pytest.param("temporal", marks=pytest.mark.slow),
        pytest.param("vae", marks=pytest.mark.slow),
        pytest.param("correspondence", marks=pytest.mark.slow),
        "classification",
    ],
)
def test_data_benchmark_runs_each_tasks_own_loader(task, cache_dir, capsys):
    bench.main(
        [
            "data",
            "--task",
            task,
            "--batch",
            "2",
            "--steps",
            "2",
            "--model",
            "mlp",
            "--workers",
            "0",
            f"data.cache_dir={cache_dir}",
            "--json",
        ]
    )
    result = json.loads(capsys.readouterr().out)
    assert (result["task"], result["batch"], result["workers"], result["model"]) == (task, 2, 0, "mlp")
    assert result["wait_s_per_step"] > 0 and result["compute_s_per_step"] > 0 and result["prepare_s"] > 0


@pytest.mark.slow  # 20-120 s on 2 cores (sn.run processes or generation): keeps the default suite under 10 min
def test_step_benchmark_of_correspondence_counts_the_similarity_as_gemm_work():
    result = bench.bench_step(
        "correspondence", "laplace", batch=2, vertices=300, depth=3, width=8, device="cpu", repeats=2, warmup=1
    )
    assert result["task"] == "correspondence" and 400 < result["rows"] < 700  # two ~300-vertex shapes
    # One pair: its logits are the task's one product beyond the backbone's layers.
    assert result["task_products"] == 1 and result["linear_calls"] == 2 + 2 * 3
    assert result["peak_rss_mb"] >= result["rss_before_mb"] > 0


@pytest.mark.slow  # 16-18 s on 2 cores, as the step benchmarks above
def test_step_benchmark_times_each_precision_side_by_side_and_names_the_cpu():
    result = bench.bench_step(
        "temporal",
        "laplace",
        batch=2,
        vertices=120,
        depth=2,
        width=8,
        device="cpu",
        repeats=2,
        warmup=1,
        precisions=("32-true", "bf16-mixed"),
    )
    assert result["precisions"] == ["32-true", "bf16-mixed"] and result["precision"] == "32-true"
    assert result["step_s"] == result["step_s_32-true"] > 0 and result["gemm_bound_s_bf16-mixed"] > 0
    assert result["step_bf16-mixed_over_32-true"] == result["step_s_bf16-mixed"] / result["step_s_32-true"]
    assert result["cpu"] and set(result["cpu_bf16_flags"]) <= {"amx_bf16", "avx512_bf16"}


def test_step_benchmark_refuses_a_precision_it_cannot_time():
    with pytest.raises(ValueError, match="--precision 16-mixed: choose from 32-true, bf16-mixed"):
        bench.bench_step("temporal", "mlp", 2, 120, 1, 8, "cpu", 1, 0, precisions=("16-mixed",))


def test_statistics_benchmark_times_the_recomputations_of_the_config_beside_a_step(cache_dir, capsys):
    overrides = ["model.depth=2", "model.width=8", f"data.cache_dir={cache_dir}"]
    bench.main(["statistics", "--experiment", "smoke", "--steps", "2", "--model", "laplace", *overrides, "--json"])
    result = json.loads(capsys.readouterr().out)
    # The smoke preset's counts (conf/preset/temporal/smoke.yaml) and its validation interval.
    assert (result["validation_batches"], result["final_batches"], result["val_check_interval"]) == (2, 3, 4)
    assert min(result["step_s"], result["validation_s"], result["recompute_validation_s"]) > 0
    assert result["recompute_over_validation"] == pytest.approx(
        result["recompute_validation_s"] / result["validation_s"]
    )
    assert result["recompute_final_in_steps"] == pytest.approx(result["recompute_final_s"] / result["step_s"])


@pytest.mark.parametrize(
    "arguments, named",
    [
        (["step", "--task", "bogus"], "task"),
        (["step", "--repeats", "0"], "--repeats 0: give 1 or more"),
        (["fields", "--vertices", "-5"], "--vertices -5: give 16 or more"),
        (["profile", "--top", "0"], "--top 0: give 1 or more"),
        (["data", "--workers", "-1"], "--workers -1: give 0 or more"),
        pytest.param(
            ["step", "--device", "cuda"],
            "--device cuda: this torch",
            marks=pytest.mark.skipif(torch.cuda.is_available(), reason="this torch has a CUDA device"),
        ),
        (["step", "--device", "nosuch"], "--device nosuch: not a torch device"),
    ],
)
def test_a_user_error_is_one_line_naming_the_flag(arguments, named, capsys):
    with pytest.raises(SystemExit) as exit:
        bench.main(arguments)
    err = capsys.readouterr().err
    assert exit.value.code == 1 and err.startswith("error: ") and named in err and err.count("\n") == 1, err


@pytest.mark.slow  # 20-30 s on 2 cores: two models' steps, interleaved
def test_step_benchmark_times_a_second_model_on_the_same_meshes_interleaved():
    result = bench.bench_step(
        "temporal",
        "learned",
        batch=2,
        vertices=120,
        depth=3,
        width=8,
        device="cpu",
        repeats=2,
        warmup=1,
        against="dirac",
    )
    alone = bench.bench_step(
        "temporal", "dirac", batch=2, vertices=120, depth=3, width=8, device="cpu", repeats=1, warmup=0
    )
    assert result["against"] == "dirac" and result["against_params"] == alone["params"] != result["params"]
    assert result["step_over_against"] == result["step_s"] / result["against_step_s"]
    assert result["against_ratio"] == result["against_step_s"] / result["against_gemm_bound_s"]
    assert result["fields"] == ["corner_edges", "corner_incidence", "face_areas", "face_normals", "vertex_areas"]
