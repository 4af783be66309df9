"""The house rules that docs/architecture.md states, read from the code itself: the layers import one
way (sn/geometry without torch, sn/data and sn/nn beside each other, sn/tasks below the shell),
and no function in sn/ runs over 80 lines."""

import ast
from pathlib import Path

import pytest

from sn.config import load_config, task_names

SN = Path(__file__).parents[1] / "sn"
LONGEST_FUNCTION = 80
# The modules beside the layers: any layer may import them.
BESIDE = {"sn.errors", "sn.render", "sn.hardware", "sn.batch"}
# What each layer may import of sn, beyond itself and BESIDE.
LAYERS = {
    "sn.geometry": set(),
    "sn.data": {"sn.geometry"},
    "sn.nn": {"sn.geometry"},
    "sn.tasks": {"sn.geometry", "sn.data", "sn.nn"},
}


def modules() -> dict[str, Path]:
    found = {}
    for path in SN.rglob("*.py"):
        parts = path.relative_to(SN.parent).with_suffix("").parts
        found[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return found


def imported(path: Path) -> set[str]:
    """Every module that `path` imports, at any depth (absolute names)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return names


def layer_of(module: str) -> str | None:
    return next((layer for layer in LAYERS if module == layer or module.startswith(f"{layer}.")), None)


@pytest.mark.parametrize("module", sorted(m for m in modules() if layer_of(m)))
def test_each_layer_imports_only_the_layers_below_it(module):
    layer = layer_of(module)
    allowed = {layer, *LAYERS[layer]}
    beside = {"sn.errors"} if layer == "sn.geometry" else BESIDE  # the others bring torch or matplotlib
    for name in imported(modules()[module]):
        if not name.startswith("sn.") or name in beside:
            continue
        assert layer_of(name) in allowed, f"{module} imports {name}, outside {sorted(allowed)}"
    if layer == "sn.geometry":
        assert not any(n == "torch" or n.startswith("torch.") for n in imported(modules()[module])), module


def test_no_function_in_sn_runs_over_80_lines():
    long = []
    for module, path in modules().items():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                lines = node.end_lineno - node.lineno + 1
                if lines > LONGEST_FUNCTION:
                    long.append(f"{module}.{node.name}: {lines} lines")
    assert not long, long


def _data_module_reads(path: Path) -> set[str]:
    """The attributes that `path` reads of a data module: of a name `datamodule`, or of `self.data`."""
    reads = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if not isinstance(node, ast.Attribute):
            continue
        owner = node.value
        if isinstance(owner, ast.Name) and owner.id == "datamodule":
            reads.add(node.attr)
        elif isinstance(owner, ast.Attribute) and owner.attr == "data" and getattr(owner.value, "id", None) == "self":
            reads.add(node.attr)
    return reads


@pytest.mark.parametrize("name", task_names())
def test_a_task_reads_its_data_module_only_through_its_declared_contract(name):
    import inspect

    from hydra.utils import get_class

    from sn.tasks.base import TaskData, interface_names

    task = get_class(load_config([f"task={name}"]).task._target_)

    # The data module's own Lightning hooks, which every task may call when it builds data itself.
    hooks = {"prepare_data", "setup"}
    declared = set(interface_names(task.data_interface)) | hooks
    assert getattr(task.data_interface, "_is_runtime_protocol", False), (
        f"{task.data_interface} is not runtime_checkable"
    )
    undeclared = _data_module_reads(Path(inspect.getfile(task))) - declared
    assert not undeclared, (
        f"{task.__name__} reads {sorted(undeclared)} of its data module: declare them in {task.data_interface.__name__}"
    )
    assert _data_module_reads(SN / "tasks" / "base.py") <= set(interface_names(TaskData)) | hooks


def test_the_contract_check_is_the_protocols_own_and_names_what_is_missing():
    from sn.errors import ConfigError
    from sn.tasks.temporal import FallData, TemporalPredictor

    class Partial:
        datasets, condition, predict = {}, 2, 40

    assert not isinstance(Partial(), FallData)
    with pytest.raises(ConfigError, match="the temporal task reads params of its data module, and Partial has none"):
        TemporalPredictor.check_data(Partial())
    Partial.params = None
    assert isinstance(Partial(), FallData)
    TemporalPredictor.check_data(Partial())


def _data_module_classes() -> list[type]:
    from hydra.utils import get_class

    from sn.config import config_group

    return [get_class(load_config([f"data={name}"]).data._target_) for name in config_group("data")]


@pytest.mark.parametrize("data_module", _data_module_classes(), ids=lambda cls: cls.__name__)
def test_a_data_module_takes_the_loading_arguments_from_its_base_alone(data_module):
    import inspect

    from sn.data.module import MeshDataModule

    loading = set(inspect.signature(MeshDataModule.__init__).parameters) - {"self"}
    own = inspect.signature(data_module.__init__).parameters
    assert not loading & set(own), f"{data_module.__name__} lists {sorted(loading & set(own))} again"
    assert any(p.kind is inspect.Parameter.VAR_KEYWORD for p in own.values())


def test_a_config_key_is_checked_against_the_constructor_and_the_base_it_passes_kwargs_to():
    from sn.config import check_arguments
    from sn.errors import ConfigError

    target = {"_target_": "sn.data.temporal.TemporalDataModule"}
    with pytest.raises(ConfigError, match="data.batch_size='abc' is not of type int"):
        check_arguments({**target, "batch_size": "abc"}, "data")
    with pytest.raises(ConfigError, match="data.batchsize is not a setting of data .*train_sources.*batch_size"):
        check_arguments({**target, "batchsize": 4}, "data")
    check_arguments({**target, "batch_size": 4, "train_sources": ["camel"]}, "data")
