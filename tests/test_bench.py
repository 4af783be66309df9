import json

import pytest

from sn import bench
from sn.nn import count_parameters
from sn.train import build_task, load_config


def test_step_benchmark_builds_the_task_as_a_run_does():
    result = bench.bench_step("temporal", "dirac", batch=2, vertices=120, depth=3, width=8, device="cpu",
                              repeats=2, warmup=1)
    assert (result["task"], result["model"], result["depth"], result["width"]) == ("temporal", "dirac", 3, 8)
    # Two real patches of about 120 vertices each, packed.
    assert isinstance(result["rows"], int) and 0.8 * 2 * 120 <= result["rows"] <= 1.1 * 2 * 120
    # input + head Linear, plus two NormLinear halves per block
    assert result["linear_calls"] == 2 + 2 * 3
    assert result["ratio"] == pytest.approx(result["step_s"] / result["gemm_bound_s"])
    assert len(result["step_s_all"]) == 2
    run_task = build_task(load_config(["task=temporal", "model=dirac", "model.depth=3", "model.width=8"]))
    assert result["params"] == count_parameters(run_task)
    assert result["operators"] == list(run_task.required_operators) == ["dirac", "dirac_adj"]


def test_operator_benchmark_on_a_grid(capsys):
    bench.main(["operators", "--vertices", "400", "--repeats", "2", "--json"])
    result = json.loads(capsys.readouterr().out)
    assert result["vertices"] == 400 and result["faces"] == 2 * 19 * 19
    assert set(result) == {"vertices", "faces", "laplacian_s", "dirac_s"}


def test_data_benchmark_measures_throughput_and_wait(capsys):
    bench.main(["data", "--sequences", "1", "--batch", "2", "--steps", "2", "--model", "mlp", "--workers", "0",
                "--json"])
    result = json.loads(capsys.readouterr().out)
    assert (result["batch"], result["workers"], result["model"]) == (2, 0, "mlp")
    wait, compute = result["wait_s_per_step"], result["compute_s_per_step"]
    assert result["wait_fraction"] == pytest.approx(wait / (wait + compute))
    assert 0 < result["sequences_per_s_per_core"] < 100  # a fall takes well over 10 ms
