"""A model is its config: conf/model/<name>.yaml gives its label and its pattern of operators, the
paper's four as Sec. 6.2 describes them; a run from before the models were configs (a model name
without a pattern) is read, resumed and compared with its model's shipped pattern."""

import pytest
import torch
from omegaconf import OmegaConf

from sn.checkpoints import check_resumable
from sn.config import build_task, config_group, load_config, model_names
from sn.errors import ConfigError
from sn.nn import TABLE_1, SurfaceNetwork, model_label, paper_rank, shipped_model
from sn.resume import check_same_config
from sn.runs import read_run_config

# Sec. 6.2: MLP is per vertex, PointCloud pools globally, and Laplace and Dirac blocks alternate with
# average pooling blocks, starting and ending with the local operator.
PAPER = {
    "mlp": ("MLP", ["identity"]),
    "pointcloud": ("PointCloud", ["average"]),
    "laplace": ("Laplace", ["laplace", "average"]),
    "dirac": ("Dirac", ["dirac", "average"]),
}
SMOKE = ["task=temporal", "model=laplace", "experiment=smoke", "model.depth=3", "model.width=8"]


def test_the_paper_models_are_their_configs_in_table_1s_order():
    assert TABLE_1 == tuple(PAPER)
    for name, (label, pattern) in PAPER.items():
        model = load_config([f"model={name}"]).model
        assert (model.label, list(model.pattern)) == (label, pattern)
        assert model_label(name) == label and paper_rank(name) == TABLE_1.index(name)
    assert model_names()[:4] == list(TABLE_1)
    assert paper_rank("learned") == len(TABLE_1) and model_label("learned") == "learned"
    assert model_label("no_such_model") == "no_such_model" and model_label("../model/dirac") == "../model/dirac"


@pytest.mark.parametrize("name", config_group("model"))
def test_every_model_config_gives_its_label_and_pattern(name):
    shipped = shipped_model(name)
    assert shipped["name"] == name and isinstance(shipped["label"], str) and shipped["pattern"]


def test_a_model_without_a_pattern_is_refused_naming_the_key():
    with pytest.raises(ConfigError, match="model 'mine' has no model.pattern: give its operators"):
        SurfaceNetwork("mine", 3, 3)


def test_a_run_from_before_the_models_were_configs_is_read_and_resumed_with_the_shipped_pattern(tmp_path):
    cfg = load_config(SMOKE)
    older = OmegaConf.to_container(cfg, resolve=False)
    del older["model"]["pattern"], older["model"]["label"]
    (tmp_path / ".hydra").mkdir()
    (tmp_path / ".hydra" / "config.yaml").write_text(OmegaConf.to_yaml(older))
    model = read_run_config(tmp_path)["model"]
    assert (model["pattern"], model["label"]) == (["laplace", "average"], "Laplace")
    check_same_config(tmp_path, cfg)  # a resume in place: the same run
    task = build_task(cfg)
    checkpoint = tmp_path / "old.ckpt"
    old_model = {k: v for k, v in dict(task.hparams.model).items() if k not in ("pattern", "label")}
    torch.save(
        {"hyper_parameters": {"model": old_model}, "state_dict": task.state_dict(), "global_step": 1}, checkpoint
    )
    check_resumable(checkpoint, task, max_steps=10)
    wider = build_task(load_config(SMOKE[:-1] + ["model.width=12"]))
    with pytest.raises(ConfigError, match="was trained with model width=8"):
        check_resumable(checkpoint, wider, max_steps=10)
