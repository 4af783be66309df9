"""sn.evaluate: a run's checkpoint on its own test data changed by data overrides, into
<run>/evaluations/, and sn.report's robustness table."""

import json

import numpy as np
import pytest
import yaml
from conftest import smoke_run

from sn.evaluate import evaluate_run, main, parse_overrides, perturbation
from sn.report import AS_TRAINED, EVALUATIONS


@pytest.fixture(scope="module")
def run(tmp_path_factory, cache_dir):
    """A temporal smoke run in a sweep folder, of 4 steps with a periodic checkpoint at step 3 (so
    that its checkpoint holds the final weights only if the end of training saves them too)."""
    overrides = [
        "task=temporal",
        "model=laplace",
        "experiment=smoke",
        "model.depth=2",
        "model.width=8",
        "checkpoint_every_n_steps=3",
    ]
    return smoke_run(tmp_path_factory.mktemp("sweep") / "model=laplace", overrides, cache_dir)


def test_no_override_reproduces_the_runs_own_test_and_never_touches_its_results(run):
    own = (run / "results.json").read_bytes()
    [combination] = parse_overrides([])
    path = evaluate_run(run, combination)
    assert path == run / EVALUATIONS / AS_TRAINED / "results.json"
    evaluated, trained = json.loads(path.read_text()), json.loads(own)
    assert evaluated["test"] == trained["test"]
    assert evaluated["evaluation"] == {"run": str(run), "name": AS_TRAINED, "overrides": []}
    assert (run / "results.json").read_bytes() == own


def test_a_checkpoint_older_than_its_finished_run_is_refused_naming_both_steps(run, tmp_path):
    import shutil

    from sn.errors import ConfigError
    from sn.predict import load_run

    assert load_run(run)[3] == json.loads((run / "results.json").read_text())["steps"] == 4
    stale = tmp_path / "stale"
    shutil.copytree(run, stale, ignore=shutil.ignore_patterns(EVALUATIONS, "events.out.tfevents.*"))
    results = json.loads((stale / "results.json").read_text())
    (stale / "results.json").write_text(json.dumps({**results, "steps": 7}))
    with pytest.raises(ConfigError, match="holds step 4, but the run finished at step 7"):
        load_run(stale)


def test_batch_statistics_change_the_test_and_leave_the_running_statistics_as_trained(run, tmp_path):
    import torch

    from sn.predict import evaluate, evaluation_trainer, load_run
    from sn.config import build_data

    cfg, task, checkpoint, steps = load_run(run)
    datamodule = build_data(cfg, task)
    path = evaluate(evaluation_trainer(cfg, batch_statistics=True), task, datamodule, checkpoint, steps, tmp_path)
    trained = torch.load(checkpoint, map_location="cpu", weights_only=False)["state_dict"]
    running = {k: v for k, v in task.state_dict().items() if k.endswith(("running_mean", "running_var"))}
    assert running and all(torch.equal(v, trained[k]) for k, v in running.items())
    own = json.loads((run / "results.json").read_text())["test"]
    assert json.loads(path.read_text())["test"]["mean"] != pytest.approx(own["mean"], rel=1e-3)

    import shutil

    # A copy: the shared run's evaluations are the report tests' columns.
    copy = shutil.copytree(run, tmp_path / "copy", ignore=shutil.ignore_patterns(EVALUATIONS))
    [combination] = parse_overrides([])
    recorded = json.loads(evaluate_run(copy, combination, batch_statistics=True).read_text())
    assert recorded["evaluation"] == {
        "run": str(copy),
        "name": "batch-statistics",
        "overrides": [],
        "batch_statistics": True,
        "test_batch_size": 4,  # the smoke preset's data.batch_size: the number depends on it
    }
    assert recorded["test"] == json.loads(path.read_text())["test"]
    # The flag may come between the run and its overrides.
    main([str(copy), "--batch-statistics", "data.test_sequences=4"])
    assert (copy / EVALUATIONS / "data.test_sequences=4,batch-statistics" / "results.json").is_file()


def test_the_report_leaves_out_an_evaluation_of_another_checkpoint_step_and_lists_it(run, tmp_path):
    import shutil

    from sn.report import report

    copy = shutil.copytree(run, tmp_path / "sweep" / run.name, ignore=shutil.ignore_patterns(EVALUATIONS))
    [combination] = parse_overrides([])
    stale = evaluate_run(copy, combination)
    stale.write_text(json.dumps({**json.loads(stale.read_text()), "steps": 3}))
    text = report([copy.parent])
    assert f"{AS_TRAINED} of {run.name} (step 3; the run finished at step 4)" in text
    assert "| Model | clean |" not in text  # no evaluation left to compare


def test_a_data_override_evaluates_other_test_data_and_is_recorded(run, capsys):
    own = (run / "results.json").read_bytes()
    main([str(run), "data.test_sequences=4,6"])
    printed = capsys.readouterr().out.split()
    assert printed == [str(run / EVALUATIONS / f"data.test_sequences={n}" / "results.json") for n in (4, 6)]
    counts = {}
    for n, path in zip((4, 6), printed):
        results = json.loads(open(path).read())
        assert results["evaluation"]["overrides"] == [f"data.test_sequences={n}"]
        counts[n] = results["test"]["count"]
    assert counts[6] * 4 == counts[4] * 6 and counts[4] > 0  # test samples in proportion to the sequences
    assert (run / "results.json").read_bytes() == own
    # sn.report puts the evaluations beside the clean test, with their ratio to it.
    from sn.report import report

    text = report([run.parent])
    clean = json.loads(own)["test"]["mean"]
    four = json.loads(open(printed[0]).read())["test"]["mean"]
    assert "| Model | clean | as-trained | data.test_sequences=4 | data.test_sequences=6 |" in text
    assert f"{four:.4g} (× {four / clean:.3g}, 1)" in text


@pytest.mark.parametrize(
    "override, named",
    [
        ("model.depth=3", "model.depth=3: sn.evaluate changes the test data only"),
        ("task.condition_frames=3", "task.condition_frames=3: sn.evaluate changes the test data only"),
        ("+data.extra=1", "+data.extra=1: sn.evaluate replaces keys"),
        ("data.no_such_key=1", "data.no_such_key=1: the run's data config has no key data.no_such_key"),
        ("data.val_fraction=0.2", "data.val_fraction=0.2: data.val_fraction changes what training sees, never"),
        ("data.train_sequences=9", "data.train_sequences=9: data.train_sequences changes what training sees"),
    ],
)
def test_overrides_outside_the_data_are_refused_naming_them(run, override, named, capsys):
    before = sorted(p.name for p in (run / EVALUATIONS).iterdir()) if (run / EVALUATIONS).is_dir() else []
    with pytest.raises(SystemExit) as exit:
        main([str(run), override])
    assert exit.value.code == 1
    err = capsys.readouterr().err
    assert err.startswith(f"error: {named}") and "Traceback" not in err
    after = sorted(p.name for p in (run / EVALUATIONS).iterdir()) if (run / EVALUATIONS).is_dir() else []
    assert after == before


def test_a_sweep_evaluates_every_run_below_it_and_an_evaluation_is_never_overwritten(run, capsys):
    main(["--sweep", str(run.parent), "data.test_sequences=5"])
    assert capsys.readouterr().out.split() == [str(run / EVALUATIONS / "data.test_sequences=5" / "results.json")]
    with pytest.raises(SystemExit):
        main(["--sweep", str(run.parent), "data.test_sequences=5"])
    assert "already holds" in capsys.readouterr().err


def test_an_evaluation_under_a_perturbation_records_it_and_its_no_learning_results(run, capsys):
    capsys.readouterr()
    own = (run / "results.json").read_bytes()
    main([str(run), "perturb=rotation,noise"])
    printed = capsys.readouterr().out.split()
    assert printed == [str(run / EVALUATIONS / f"perturb={name}" / "results.json") for name in ("rotation", "noise")]
    for name, path in zip(("rotation", "noise"), printed):
        results = json.loads(open(path).read())
        assert results["evaluation"]["perturbation"]["name"] == name
        assert set(results["no_learning"]) == {"zero", "constant_velocity", "vertex_fall", "patch_fall"}
        assert np.isfinite(results["test"]["mean"])
    assert (run / "results.json").read_bytes() == own
    path = evaluate_run(run, parse_overrides(["perturb=rotation", "perturb.kind=vertical"])[0])
    recorded = json.loads(path.read_text())["evaluation"]["perturbation"]
    assert recorded == {"name": "rotation", "seed": 0, "kind": "vertical"}


def test_a_sweep_file_runs_its_evaluations_and_the_robustness_table_shows_no_learning_on_each(run, tmp_path, capsys):
    from sn.report import report

    plan = tmp_path / "plan.yaml"
    plan.write_text("evaluations:\n  - perturb=rotation perturb.seed=1\n  - data.test_sequences=3\n")
    capsys.readouterr()
    main(["--sweep", str(run.parent), "--plan", str(plan)])
    printed = capsys.readouterr().out.split()
    names = ("perturb=rotation,perturb.seed=1", "data.test_sequences=3")
    assert printed == [str(run / EVALUATIONS / name / "results.json") for name in names]
    zero = json.loads(open(printed[0]).read())["no_learning"]["zero"]["test"]["mean"]
    robustness = report([run.parent]).split("on other test data (sn.evaluate)")[1]
    [row] = [line for line in robustness.splitlines() if line.startswith("| Zero motion, no learning |")]
    assert f" {zero:.4g} (× " in row


def test_every_sweep_file_of_evaluations_parses_into_data_overrides_and_perturbations():
    from pathlib import Path

    from sn.evaluate import plan_lines

    files = sorted((Path(__file__).parents[1] / "sweeps").glob("*_robustness.yaml"))
    assert {f.name for f in files} >= {"temporal_robustness.yaml", "correspondence_robustness.yaml"}
    for path in files:
        for line in plan_lines(path, []):
            for combination in parse_overrides(line):
                perturbing = perturbation(combination)
                assert perturbing is not None or all(key.startswith("data.") for key, _, _ in combination)


def test_recomputed_statistics_are_the_plain_average_of_the_final_weights_batch_statistics(run, monkeypatch):
    import itertools

    import torch

    import sn.nn.blocks
    from sn.predict import load_run
    from sn.tasks.statistics import recompute_running_statistics
    from sn.config import build_data

    cfg, task, _, _ = load_run(run)
    datamodule = build_data(cfg, task)
    datamodule.prepare_data()
    datamodule.setup()
    norms = [m for m in task.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    for norm in norms:  # stale statistics far from anything the weights produce: none may survive
        norm.running_mean.fill_(1e3)
        norm.running_var.fill_(1e-6)
    seen = {}  # norm -> per batch, (channel range, rows) of each fused call
    folded = sn.nn.blocks.folded_norm_linear

    def recording(parts, spans, norm, *args, **kwargs):
        seen.setdefault(norm, []).append([(span, x.detach().clone()) for span, x in zip(spans, parts)])
        return folded(parts, spans, norm, *args, **kwargs)

    monkeypatch.setattr(sn.nn.blocks, "folded_norm_linear", recording)
    head_inputs = {}  # the norms called as modules (the heads' BatchNorm1d), not through the fused product
    for norm in norms:
        norm.register_forward_pre_hook(lambda m, args: head_inputs.setdefault(m, []).append(args[0].clone()))
    torch.manual_seed(5)
    batches = [batch for batch in itertools.islice(datamodule.train_dataloader(), 2)]
    assert len(batches) == 2
    # Five batches from a loader of two: three passes, the last cut short.
    assert recompute_running_statistics(task, batches, 5, seed=0) == 5
    assert not task.training and all(norm.momentum == 0.1 for norm in norms)
    assert seen and all(len(calls) == 5 for calls in seen.values())
    assert head_inputs and all(len(inputs) == 5 for inputs in head_inputs.values())
    for head, inputs in head_inputs.items():
        rows = [x.double() for x in inputs]
        assert torch.allclose(head.running_mean.double(), torch.stack([x.mean(0) for x in rows]).mean(0), atol=1e-5)
    for norm, calls in seen.items():
        for index, ((start, stop), _) in enumerate(calls[0]):
            rows = [call[index][1].double() for call in calls]
            mean = torch.stack([x.mean(0) for x in rows]).mean(0)
            var = torch.stack([x.var(0) for x in rows]).mean(0)  # unbiased, as BatchNorm keeps it
            assert torch.allclose(norm.running_mean[start:stop].double(), mean, rtol=1e-4, atol=1e-5)
            assert torch.allclose(norm.running_var[start:stop].double(), var, rtol=1e-4, atol=1e-5)


def test_recomputed_statistics_evaluate_into_their_own_folder_and_leave_the_checkpoint(run, tmp_path, monkeypatch):
    import shutil

    import torch

    from sn.errors import ConfigError

    copy = shutil.copytree(run, tmp_path / "copy", ignore=shutil.ignore_patterns(EVALUATIONS))
    checkpoint = copy / "checkpoints" / "last.ckpt"
    before = checkpoint.read_bytes()
    [combination] = parse_overrides([])
    recorded = json.loads(evaluate_run(copy, combination, recomputed_statistics=2).read_text())
    assert recorded["evaluation"] == {
        "run": str(copy),
        "name": "recomputed-statistics-2",
        "overrides": [],
        "recomputed_statistics": 2,
    }
    assert checkpoint.read_bytes() == before
    own = json.loads((copy / "results.json").read_text())["test"]
    assert recorded["test"]["mean"] != pytest.approx(own["mean"], rel=1e-3)
    assert torch.isfinite(torch.tensor(recorded["test"]["mean"]))
    with pytest.raises(ConfigError, match="exclude each other"):
        evaluate_run(copy, combination, batch_statistics=True, recomputed_statistics=2)
    with pytest.raises(ConfigError, match="--recomputed-statistics 0"):
        evaluate_run(copy, combination, recomputed_statistics=0)
    # A data override changes the test only: the statistics come from the run's own training batches.
    import sn.evaluate

    loaders = []
    recompute = sn.evaluate.recompute_running_statistics

    def recording(task, loader, *args):
        loaders.append(loader.batch_size)
        return recompute(task, loader, *args)

    monkeypatch.setattr(sn.evaluate, "recompute_running_statistics", recording)
    trained_batch = yaml.safe_load((copy / ".hydra" / "config.yaml").read_text())["data"]["batch_size"]
    main([str(copy), "--recomputed-statistics", "2", "data.batch_size=1"])
    assert loaders == [trained_batch] and trained_batch != 1
    assert (copy / EVALUATIONS / "data.batch_size=1,recomputed-statistics-2" / "results.json").is_file()


def test_a_plan_is_checked_whole_before_any_evaluation_runs(run, tmp_path, capsys):
    plan = tmp_path / "plan.yaml"
    plan.write_text("evaluations: ['data.test_sequences=2', 'data.no_such_key=1']\n")
    with pytest.raises(SystemExit) as exit:
        main([str(run), "--plan", str(plan)])
    err = capsys.readouterr().err
    assert exit.value.code == 1 and err.startswith("error: data.no_such_key=1: the run's data config has no key")
    assert not (run / EVALUATIONS / "data.test_sequences=2").exists(), "the good entry did not run first"
    plan.write_text("evaluations: ['perturb=noise perturb.sigma=0.3', perturb=blur]\n")
    with pytest.raises(SystemExit):
        main([str(run), "--plan", str(plan)])
    assert "perturb=blur: no such perturbation" in capsys.readouterr().err
    assert not (run / EVALUATIONS / "perturb=noise,perturb.sigma=0.3").exists()
    plan.write_text("evaluations: [perturb=noise\n  - : :\n")
    with pytest.raises(SystemExit):
        main([str(run), "--plan", str(plan)])
    err = capsys.readouterr().err
    assert err.startswith(f"error: --plan {plan}: cannot read it as YAML") and err.count("\n") == 1


def test_a_sweep_names_each_refused_run_and_evaluates_the_others(run, tmp_path, capsys):
    import shutil

    sweep = tmp_path / "sweep"
    for name in ("good", "damaged"):
        shutil.copytree(run, sweep / name, ignore=shutil.ignore_patterns(EVALUATIONS))
    (sweep / "damaged" / ".hydra" / "config.yaml").write_text("")
    with pytest.raises(SystemExit) as exit:
        main(["--sweep", str(sweep), "data.test_sequences=3"])
    out, err = capsys.readouterr()
    assert exit.value.code == 1
    assert out.split() == [str(sweep / "good" / EVALUATIONS / "data.test_sequences=3" / "results.json")]
    lines = err.splitlines()
    assert lines[0].startswith(f"error: {sweep / 'damaged'}: {sweep / 'damaged' / '.hydra' / 'config.yaml'} is empty")
    assert lines[1] == "error: 1 of the 2 runs refused (above)"


@pytest.mark.slow  # a Python process of its own: 15-30 s on 2 cores
def test_an_evaluation_prints_its_results_path_and_none_of_lightnings_noise(run, tmp_path):
    import shutil
    import subprocess
    import sys

    copy = shutil.copytree(run, tmp_path / "copy", ignore=shutil.ignore_patterns(EVALUATIONS))
    done = subprocess.run([sys.executable, "-m", "sn.evaluate", str(copy)], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.strip().endswith("results.json")
    for noise in ("LeafSpec", "litlogger", "Sparse CSR tensor support is in beta"):
        assert noise not in done.stderr
