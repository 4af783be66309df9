"""The house rules that docs/architecture.md states, read from the code itself: the layers import one
way (sn/geometry without torch, sn/data and sn/nn beside each other, sn/tasks below the shell),
and no function in sn/ runs over 80 lines."""

import ast
from pathlib import Path

import pytest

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
