import json

from sn import bench


def test_step_benchmark_reports_step_and_gemm_bound():
    result = bench.bench_step("dirac", batch=2, vertices=120, depth=3, width=8, device="cpu", repeats=2, warmup=1)
    assert {"model", "step_s", "rows", "gemm_bound_s"} <= set(result)
    assert isinstance(result["rows"], int)
    assert 0.8 * 2 * 120 <= result["rows"] <= 1.1 * 2 * 120
    # input + head Linear, plus two NormLinear halves per block
    assert result["linear_calls"] == 2 + 2 * 3
    assert 0 < result["gemm_bound_s"] and 0 < result["step_s"]


def test_operator_benchmark_on_a_grid(capsys):
    bench.main(["operators", "--vertices", "400", "--repeats", "2", "--json"])
    result = json.loads(capsys.readouterr().out)
    assert result["vertices"] == 400 and result["faces"] == 2 * 19 * 19
    assert result["laplacian_s"] > 0 and result["dirac_s"] > 0


def test_data_benchmark_measures_throughput_and_wait(capsys):
    bench.main(["data", "--sequences", "1", "--batch", "2", "--steps", "2", "--model", "mlp", "--workers", "0",
                "--json"])
    result = json.loads(capsys.readouterr().out)
    assert result["sequences_per_s_per_core"] > 0
    assert 0 <= result["wait_fraction"] < 1
