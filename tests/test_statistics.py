"""Precise BatchNorm (sn.tasks.statistics): the test and the validations read BatchNorm statistics
recomputed with the network's weights, not the running average of training."""

import json
import socket

import lightning as L
import pytest
import torch
from conftest import smoke_run

from sn.errors import ConfigError
from sn.evaluate import evaluate_run
from sn.predict import predict
from sn.report import logged_losses
from sn.tasks.statistics import PreciseBatchNorm, batch_norms, recompute_running_statistics
from sn.checkpoints import load_checkpoint


class StaleStatistics(L.Callback):
    """Moves every BatchNorm's running statistics far from what the weights produce after the last
    training step (before the end of training and before the validation at that step), as a
    network still descending leaves them."""

    def __init__(self, at_step: int):
        self.at_step = at_step

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        if trainer.global_step == self.at_step:
            for norm in batch_norms(pl_module):
                norm.running_mean.add_(3 * norm.running_var.sqrt() + 1)
                norm.running_var.mul_(9)


SMOKE = ["task=temporal", "model=laplace", "experiment=smoke", "model.depth=2", "model.width=8"]
STALE = ["+callbacks.stale._target_=test_statistics.StaleStatistics", "+callbacks.stale.at_step=4"]


def _smoke_record(protocol: str) -> dict:
    """results.json's batchnorm of a one-process smoke run tested and validated by `protocol`."""
    counts = {"final_batches": 3, "validation_batches": 2}
    setting = {"from_step": 0, "test": protocol, "validation": protocol, **counts, "seed": 0}
    return {"test": protocol, "validation": protocol, **counts, "settings": [setting], "ranks": 1}


def _numbers(test: dict) -> dict[str, float]:
    return {k: v for k, v in test.items() if k in ("mean", "std", "median", "p90")}


def _weights(run) -> dict[str, torch.Tensor]:
    state = load_checkpoint(run / "checkpoints" / "last.ckpt")["state_dict"]
    return {k: v for k, v in state.items() if not k.endswith(("running_mean", "running_var", "num_batches_tracked"))}


def _statistics(run) -> list[torch.Tensor]:
    state = load_checkpoint(run / "checkpoints" / "last.ckpt")["state_dict"]
    return [v for k, v in state.items() if k.endswith(("running_mean", "running_var", "num_batches_tracked"))]


@pytest.fixture(scope="module")
def runs(tmp_path_factory, cache_dir):
    """Smoke runs of 4 steps, validated at step 4, whose last periodic checkpoint is that of the
    final step: one plain, three with stale statistics at step 4, precise, running and batch."""
    root = tmp_path_factory.mktemp("statistics")
    every = ["checkpoint_every_n_steps=4"]
    plain = smoke_run(root / "plain", SMOKE + every, cache_dir)
    stale = smoke_run(root / "stale", SMOKE + every + STALE, cache_dir)
    running = smoke_run(
        root / "running",
        SMOKE + every + STALE + ["test_statistics=running", "validation_statistics=running"],
        cache_dir,
    )
    return plain, stale, running


@pytest.fixture(scope="module")
def batch_run(runs, cache_dir):
    """The stale run of `runs` tested and validated by each batch's own statistics."""
    return smoke_run(
        runs[0].parent / "batch",
        SMOKE + ["checkpoint_every_n_steps=4"] + STALE + ["test_statistics=batch", "validation_statistics=batch"],
        cache_dir,
    )


def test_a_run_with_stale_running_statistics_tests_its_recomputed_ones_and_its_checkpoint_holds_them(runs):
    plain, stale, running = runs
    results = json.loads((stale / "results.json").read_text())
    assert results["batchnorm"] == _smoke_record("precise")
    assert torch.isfinite(torch.tensor(results["test"]["mean"]))
    # The same weights with the statistics made stale test the same: the recomputed statistics replaced them.
    assert _weights(stale).keys() == _weights(plain).keys()
    assert all(torch.equal(a, b) for a, b in zip(_weights(stale).values(), _weights(plain).values()))
    plain_test = json.loads((plain / "results.json").read_text())["test"]
    assert _numbers(results["test"]) == pytest.approx(_numbers(plain_test), rel=1e-5)
    # The checkpoint holds the tested statistics (the periodic save at step 4 came before them):
    # evaluating it as trained, and recomputing over the same batches, reproduce the run's test.
    as_trained = json.loads(evaluate_run(stale, []).read_text())["test"]
    recomputed = json.loads(evaluate_run(stale, [], recomputed_statistics=3).read_text())["test"]
    assert _numbers(as_trained) == pytest.approx(_numbers(results["test"]), rel=1e-5)
    assert _numbers(recomputed) == pytest.approx(_numbers(results["test"]), rel=1e-5)
    # Without precise BatchNorm the stale statistics are what the test measures.
    kept = json.loads((running / "results.json").read_text())
    assert kept["batchnorm"] == _smoke_record("running")
    assert abs(kept["test"]["mean"] / results["test"]["mean"] - 1) > 0.1


def test_each_validation_reads_recomputed_statistics_and_leaves_training_as_it_was(runs, tmp_path, cache_dir):
    plain, stale, running = runs
    # The stale statistics came before the validation at step 4, which read the recomputed ones.
    [(step, value)] = logged_losses(stale)["validation"]
    [(_, same)] = logged_losses(plain)["validation"]
    [(_, lagging)] = logged_losses(running)["validation"]
    assert step == 3 and value == pytest.approx(same, rel=1e-5)
    assert abs(lagging / value - 1) > 0.1
    # After the validation the running statistics of training came back (the stale ones here):
    # a run that keeps its running statistics at the end checkpoints exactly them.
    kept = smoke_run(
        tmp_path / "validated",
        SMOKE + STALE + ["checkpoint_every_n_steps=4", "test_statistics=running"],
        cache_dir,
    )
    assert all(torch.equal(a, b) for a, b in zip(_statistics(kept), _statistics(running), strict=True))
    assert all(torch.equal(a, b) for a, b in zip(_weights(kept).values(), _weights(running).values(), strict=True))


def test_a_batch_protocol_run_tests_by_each_batchs_statistics_as_sn_evaluate_does(runs, batch_run):
    plain, stale, running = runs
    results = json.loads((batch_run / "results.json").read_text())
    record = results["batchnorm"]
    assert (record["test"], record["validation"]) == ("batch", "batch")
    assert record["test_batch_size"] == 4 and record["test_order"] == "the test set's, unshuffled"
    # Neither the batch validation nor the batch test touched training or the checkpoint: its weights
    # and (stale) running statistics are those of the run that keeps its running statistics.
    assert all(torch.equal(a, b) for a, b in zip(_weights(batch_run).values(), _weights(running).values()))
    assert all(torch.equal(a, b) for a, b in zip(_statistics(batch_run), _statistics(running), strict=True))
    # One implementation: sn.evaluate --batch-statistics of this run, of the run with the running
    # statistics (the same weights), and this run's evaluation as trained all give its test.
    for evaluated in (
        evaluate_run(batch_run, [], batch_statistics=True),
        evaluate_run(running, [], batch_statistics=True),
        evaluate_run(batch_run, []),
    ):
        again = json.loads(evaluated.read_text())
        assert _numbers(again["test"]) == pytest.approx(_numbers(results["test"]), rel=1e-5), evaluated
        assert again["evaluation"]["batch_statistics"] and again["evaluation"]["test_batch_size"] == 4
    predicted = json.loads(predict(batch_run, test=True)[-1].read_text())  # sn.predict --test, as the run tests
    assert _numbers(predicted["test"]) == pytest.approx(_numbers(results["test"]), rel=1e-5)
    # The protocol was applied: the stale running statistics test otherwise.
    running_test = json.loads((running / "results.json").read_text())["test"]
    assert abs(running_test["mean"] / results["test"]["mean"] - 1) > 0.1
    # The validation at step 4 read batch statistics too: not the stale ones' lagging value.
    [(_, value)] = logged_losses(batch_run)["validation"]
    [(_, lagging)] = logged_losses(running)["validation"]
    assert abs(lagging / value - 1) > 0.1


def test_sn_report_says_which_statistics_each_tables_test_used(runs, batch_run, tmp_path):
    import shutil

    from sn.report import report

    plain, stale, running = runs
    alike = tmp_path / "alike"
    for run in (plain, stale):
        shutil.copytree(run, alike / run.name)
    assert "BatchNorm at test: precise (the running statistics recomputed over 3 training batches)." in report([alike])
    mixed = tmp_path / "mixed"
    for run in (plain, running, batch_run):
        shutil.copytree(run, mixed / run.name)
    text = report([mixed])
    assert "BatchNorm at test differs between the rows, so they are not measured alike" in text
    assert "batch (each test batch of 4 by its own statistics, the authors' test)" in text
    assert "running (BatchNorm's running statistics of training)" in text


def test_batch_statistics_normalise_by_the_batch_and_leave_the_network_as_it_was():
    from sn.tasks.statistics import batch_statistics

    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(3, 5), torch.nn.BatchNorm1d(5), torch.nn.Linear(5, 2))
    net.eval()
    net[1].running_mean.fill_(4.0)  # far from these inputs' statistics
    before = {k: v.clone() for k, v in net.state_dict().items()}
    x = torch.randn(16, 3)
    with torch.no_grad(), batch_statistics(net):
        inside = net(x)
    hidden = net[0](x)
    reference = (hidden - hidden.mean(0)) / torch.sqrt(hidden.var(0, unbiased=False) + net[1].eps)
    expected = net[2](reference * net[1].weight + net[1].bias)
    assert torch.allclose(inside, expected, atol=1e-6)
    assert not net[1].training and net[1].momentum == 0.1
    assert all(torch.equal(v, before[k]) for k, v in net.state_dict().items())


@pytest.mark.parametrize(
    "overrides, named",
    [
        (["test_statistics=batches"], "test_statistics=batches: give precise"),
        (["validation_statistics=eval"], "validation_statistics=eval: give precise"),
        (["callbacks.precise_batchnorm.final_batches=0"], "test_statistics=precise recomputes the statistics over"),
        (["~callbacks.precise_batchnorm"], "is carried out by callbacks.precise_batchnorm, which this config removes"),
    ],
)
def test_a_statistics_protocol_that_cannot_be_carried_out_is_refused_naming_the_key(overrides, named, tmp_path):
    from sn.config import load_config
    from sn.train import train

    with pytest.raises(ConfigError, match=named):
        train(load_config(SMOKE + overrides), tmp_path / "run")


@pytest.mark.parametrize("key", ["final_batches", "validation_batches"])
def test_a_negative_number_of_batches_is_refused_naming_the_key(key):
    with pytest.raises(ConfigError, match=f"callbacks.precise_batchnorm.{key}=-1"):
        PreciseBatchNorm(**{key: -1})


# Three: the ranks hold two and one, so their averages must be weighted by their batch counts.
BATCHES = 3


def _net_and_batches(patches):
    from conftest import net_and_batch

    net, _, packed = net_and_batch("temporal", "dirac", patches, meshes=4)
    torch.manual_seed(7)
    return net, [net.random_batch(packed) for _ in range(BATCHES)]


def _rank(rank: int, world: int, port: int, patches, out: str) -> None:
    torch.distributed.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=world)
    try:
        net, batches = _net_and_batches(patches)
        share = batches[rank::world]
        used = recompute_running_statistics(net, share, len(share), seed=0)
        assert used == len(share)
        if rank == 0:
            torch.save([(m.running_mean, m.running_var) for m in batch_norms(net)], out)
    finally:
        torch.distributed.destroy_process_group()


def test_the_ranks_average_is_the_single_process_average_over_the_same_batches(patches, tmp_path):
    net, batches = _net_and_batches(patches)
    recompute_running_statistics(net, batches, BATCHES, seed=0)
    single = [(m.running_mean.clone(), m.running_var.clone()) for m in batch_norms(net)]
    with socket.socket() as free:
        free.bind(("127.0.0.1", 0))
        port = free.getsockname()[1]
    out = tmp_path / "ranks.pt"
    torch.multiprocessing.spawn(_rank, args=(2, port, patches, str(out)), nprocs=2)
    ranks = torch.load(out)
    assert len(ranks) == len(single) > 2
    for (mean, var), (mean_ddp, var_ddp) in zip(single, ranks):
        assert torch.allclose(mean, mean_ddp, rtol=1e-5, atol=1e-6)
        assert torch.allclose(var, var_ddp, rtol=1e-5, atol=1e-6)
    # One rank's batches alone are not the average over all of them.
    alone = _net_and_batches(patches)[0]
    recompute_running_statistics(alone, batches[:2], 2, seed=0)
    assert not all(torch.allclose(m.running_var, v, rtol=1e-5) for m, (_, v) in zip(batch_norms(alone), single))


def test_validations_between_training_steps_leave_a_sampling_task_trained_as_without_them(tmp_path, cache_dir):
    # The VAE samples its posterior in training: recomputing the statistics must not move the
    # run's random stream, nor leave its statistics behind, or the steps after a validation differ.
    every_two = ["task=vae", "model=laplace", "experiment=smoke", "model.depth=2", "model.width=8"]
    every_two += ["trainer.val_check_interval=2", "test_statistics=running"]
    plain = smoke_run(tmp_path / "plain", every_two + ["validation_statistics=running"], cache_dir)
    for protocol in ("precise", "batch"):  # validations of either leave training as it was
        validated = smoke_run(tmp_path / protocol, every_two + [f"validation_statistics={protocol}"], cache_dir)
        weights = zip(_weights(validated).values(), _weights(plain).values(), strict=True)
        assert all(torch.equal(a, b) for a, b in weights), protocol
        assert all(torch.equal(a, b) for a, b in zip(_statistics(validated), _statistics(plain), strict=True))
        assert logged_losses(validated)["validation"] != logged_losses(plain)["validation"]


def test_a_run_from_before_precise_batchnorm_resumes_in_place_with_it(tmp_path):
    from omegaconf import OmegaConf

    from sn.config import load_config
    from sn.resume import check_same_config

    cfg = load_config(SMOKE)
    older = OmegaConf.to_container(cfg, resolve=False)
    del older["callbacks"]["precise_batchnorm"]
    (tmp_path / ".hydra").mkdir()
    (tmp_path / ".hydra" / "config.yaml").write_text(OmegaConf.to_yaml(older))
    check_same_config(tmp_path, cfg)  # precise BatchNorm never changes the training itself
    check_same_config(tmp_path, load_config(SMOKE + ["callbacks.precise_batchnorm.final_batches=7"]))
    with pytest.raises(ConfigError, match=r"model.width \(8 -> 9\)"):
        check_same_config(tmp_path, load_config(SMOKE[:-1] + ["model.width=9"]))


def test_a_resume_in_place_that_changes_precise_batchnorm_records_each_setting_from_its_step(tmp_path, cache_dir):
    from sn.config import load_config
    from sn.train import train

    run = smoke_run(tmp_path / "run", SMOKE + ["trainer.max_steps=4"], cache_dir)
    first = json.loads((run / "results.json").read_text())["batchnorm"]["settings"]
    protocols = {"test": "precise", "validation": "precise"}
    assert first == [{"from_step": 0, **protocols, "final_batches": 3, "validation_batches": 2, "seed": 0}]
    changed = ["callbacks.precise_batchnorm.validation_batches=1", "callbacks.precise_batchnorm.final_batches=2"]
    cfg = load_config(SMOKE + ["trainer.max_steps=8", f"data.cache_dir={cache_dir}", f"resume={run}", *changed])
    train(cfg, tmp_path / "unused")
    record = json.loads((run / "results.json").read_text())["batchnorm"]
    assert record["final_batches"] == 2 and record["validation_batches"] == 1  # what the test used
    assert record["settings"] == [
        *first,
        {"from_step": 4, **protocols, "final_batches": 2, "validation_batches": 1, "seed": 0},
    ]
    # The same settings again add nothing: one entry per change.
    train(load_config([*SMOKE, "trainer.max_steps=10", f"data.cache_dir={cache_dir}", f"resume={run}", *changed]), run)
    assert json.loads((run / "results.json").read_text())["batchnorm"]["settings"] == record["settings"]


def test_a_sampling_tasks_test_is_reproduced_by_evaluating_its_checkpoint(tmp_path, cache_dir):
    # The VAE's negative ELBO draws one posterior sample per mesh: the test seeds its draws.
    run = smoke_run(tmp_path / "vae", ["task=vae", "model=mlp", "experiment=smoke", "model.depth=1"], cache_dir)
    own = json.loads((run / "results.json").read_text())["test"]
    again = json.loads(evaluate_run(run, []).read_text())["test"]
    assert _numbers(again) == pytest.approx(_numbers(own), rel=1e-6)
