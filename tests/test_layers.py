"""The package's import graph runs one way: down the layers of ``LAYERS``, with no cycle.

A module may import modules of its own layer or below, never above; and no chain of imports,
function-level ones included (a deferred import is still a dependency), comes back to where it
started. Imports under ``if TYPE_CHECKING:`` are annotations only, never run, and are not counted.
A new top-level module must be given its layer here: the test names it.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parent.parent / "hmer_data"

# Top-level module or sub-package of hmer_data -> layer (docs/design.md, "Layers").
LAYERS: dict[str, int] = {
    # the ground floor: vocabulary, seeds, the record contract, dataset I/O, small utilities
    "__init__": 0,
    "keys": 0,
    "seeds": 0,
    "progress": 0,
    "quiet": 0,
    "tables": 0,
    "pool": 0,
    "command_line": 0,
    "records": 0,
    "dataset_io": 0,
    "envs": 1,
    "provenance": 2,
    "planner": 2,
    "collect": 3,
    "policies": 3,
    "train": 4,
    "viz": 4,
    "eval": 5,
    "dagger": 6,
    "finetune": 6,
    "lerobot": 6,
    "demo": 7,
    "cli_docs": 7,
}


def module_name(path: Path) -> str:
    parts = ("hmer_data", *path.relative_to(PACKAGE).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def modules() -> dict[str, Path]:
    return {module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def _type_checking(node: ast.AST) -> bool:
    test = getattr(node, "test", None)
    return isinstance(node, ast.If) and (
        (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")
    )


def _run_code(tree: ast.AST):
    """Every node of ``tree`` outside ``if TYPE_CHECKING:`` blocks."""
    for node in ast.iter_child_nodes(tree):
        if _type_checking(node):
            for other in node.orelse:
                yield other
                yield from _run_code(other)
            continue
        yield node
        yield from _run_code(node)


def imported(path: Path, known: set[str]) -> set[str]:
    """The package's modules ``path`` imports, at any depth of its code (``from pkg import mod`` names ``pkg.mod``)."""
    out: set[str] = set()
    for node in _run_code(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.startswith("hmer_data")}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module and node.module.startswith("hmer_data"):
            subs = {f"{node.module}.{a.name}" for a in node.names} & known
            out |= subs or {node.module}
    return out


def layer_of(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def graph() -> dict[str, set[str]]:
    mods = modules()
    return {m: imported(p, set(mods)) - {m} for m, p in mods.items()}


def test_every_module_has_a_layer():
    missing = sorted({layer_of(m) for m in modules()} - set(LAYERS))
    assert not missing, f"give these modules a layer in tests/test_layers.py LAYERS: {missing}"


def test_no_import_runs_up_a_layer():
    up = [
        f"{a} (layer {LAYERS[layer_of(a)]}) imports {b} (layer {LAYERS[layer_of(b)]})"
        for a, bs in graph().items()
        for b in sorted(bs)
        if LAYERS.get(layer_of(b), 99) > LAYERS.get(layer_of(a), -1)
    ]
    assert not up, "imports up a layer:\n" + "\n".join(up)


def find_cycle(edges: dict[str, set[str]]) -> list[str] | None:
    """One cycle of ``edges`` as a list of nodes (first == last), or None."""
    state: dict[str, int] = {}  # 1: on the current path, 2: finished
    path: list[str] = []

    def visit(n: str) -> list[str] | None:
        state[n] = 1
        path.append(n)
        for m in sorted(edges.get(n, ())):
            if state.get(m) == 1:
                return path[path.index(m) :] + [m]
            if m not in state and (c := visit(m)):
                return c
        state[n] = 2
        path.pop()
        return None

    for n in sorted(edges):
        if n not in state and (c := visit(n)):
            return c
    return None


def test_the_import_graph_has_no_cycle():
    cycle = find_cycle(graph())
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


@pytest.mark.parametrize(
    ("edges", "has_cycle"),
    [({"a": {"b"}, "b": {"c"}, "c": set()}, False), ({"a": {"b"}, "b": {"c"}, "c": {"a"}}, True), ({"a": {"a"}}, True)],
)
def test_the_cycle_finder_finds_cycles(edges, has_cycle):
    assert (find_cycle(edges) is not None) == has_cycle


def test_deferred_and_package_imports_are_seen(tmp_path):
    src = tmp_path / "m.py"
    src.write_text(
        "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    import hmer_data.eval\n"
        "def f():\n    from hmer_data.planner import motion\n    import hmer_data.keys\n"
    )
    assert imported(src, {"hmer_data.planner.motion", "hmer_data.keys"}) == {"hmer_data.planner.motion", "hmer_data.keys"}
