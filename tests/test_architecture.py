"""The import graph of ``python/vfmpc`` (read with ``ast``, function-level imports included):
no cycle, and every module imports only from its own layer or the layers below it, in the
order docs/ARCHITECTURE.md gives: base -> sim -> data -> model -> control -> eval -> cli/demo/serve."""
from __future__ import annotations

import ast
import importlib
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "python" / "vfmpc"

# Module name (or package prefix) -> layer; the longest matching prefix wins.
LAYERS = {
    "vfmpc": 0,  # the package root: the Rust kernels (vfmpc._core) and the shared helpers
    "vfmpc.sim": 1,
    "vfmpc.data": 2,
    "vfmpc.model": 3,
    "vfmpc.control": 4,
    "vfmpc.eval": 5,
    "vfmpc.cli": 6,
    "vfmpc.demo": 6,
    "vfmpc.serve": 6,
}
# Modules of the package root that are shared helpers, not entry points (layer 0).
BASE_MODULES = {"vfmpc", "vfmpc._core", "vfmpc.viz", "vfmpc.files", "vfmpc.fields", "vfmpc.errors"}


def module_files() -> dict[str, Path]:
    modules = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        modules[name] = path
    return modules


def imports_of(name: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """The vfmpc modules ``name`` imports: ``from a.b import c`` counts as ``a.b.c`` when that
    is a module, else as ``a.b``."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names if a.name.split(".")[0] == "vfmpc")
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            if base.split(".")[0] != "vfmpc":
                continue
            for alias in node.names:
                full = f"{base}.{alias.name}"
                found.add(full if full in modules else base)
    found.discard(name)
    return found


def layer_of(name: str) -> int:
    if name.rpartition(".")[0] == "vfmpc" and name not in LAYERS and name not in BASE_MODULES:
        raise AssertionError(f"{name}: a top-level module with no layer; add it to LAYERS or BASE_MODULES")
    prefix = max((p for p in LAYERS if name == p or name.startswith(p + ".")), key=len)
    return LAYERS[prefix]


@pytest.fixture(scope="module")
def graph() -> dict[str, set[str]]:
    modules = module_files()
    return {name: imports_of(name, path, modules) for name, path in modules.items()}


def test_the_graph_reader_sees_the_imports(graph):
    # A check that reads nothing cannot fail: the reader must find known edges, lazy ones too.
    assert "vfmpc.eval.tasks" in graph["vfmpc.eval.episode"]
    assert "vfmpc.data.episodes" in graph["vfmpc.data.preview"]
    assert "vfmpc.model" in graph["vfmpc.eval.harness"]  # imported inside evaluate_suite
    assert len(graph) >= 30


def test_no_module_imports_from_a_higher_layer(graph):
    upward = [
        f"{name} (layer {layer_of(name)}) imports {dep} (layer {layer_of(dep)})"
        for name, deps in graph.items()
        for dep in sorted(deps)
        if layer_of(dep) > layer_of(name)
    ]
    assert not upward, "\n".join(upward)


def find_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Every back edge of a depth-first search, as the cycle it closes."""
    state: dict[str, int] = {}  # 1: on the current path, 2: finished
    cycles: list[list[str]] = []

    def visit(node: str, path: list[str]) -> None:
        state[node] = 1
        for dep in sorted(graph.get(node, ())):
            if state.get(dep) == 1:
                cycles.append(path[path.index(dep):] + [dep])
            elif dep not in state:
                visit(dep, path + [dep])
        state[node] = 2

    for name in sorted(graph):
        if name not in state:
            visit(name, [name])
    return cycles


def test_the_import_graph_has_no_cycle(graph):
    cycles = find_cycles(graph)
    assert not cycles, "\n".join(" -> ".join(c) for c in cycles)


def test_the_cycle_check_finds_a_cycle():
    assert find_cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c", "a"]]
    assert find_cycles({"a": {"b", "c"}, "b": {"c"}, "c": set()}) == []


def test_every_cli_subcommand_names_an_importable_module():
    from vfmpc.cli import SUBCOMMANDS

    modules = module_files()
    for command, (module, _) in SUBCOMMANDS.items():
        assert module in modules, f"{command}: {module} is not a module of the package"
        loaded = importlib.import_module(module)
        assert callable(loaded.add_arguments) and callable(loaded.run), command


def test_no_private_name_is_imported_from_another_module():
    crossing = []
    for name, path in module_files().items():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("vfmpc"):
                crossing += [f"{name}: from {node.module} import {a.name}" for a in node.names
                             if a.name.startswith("_") and not a.name.startswith("__") and a.name != "_core"]
    assert not crossing, "\n".join(crossing)


def test_mujoco_gl_is_set_in_one_place():
    setters = sorted(name for name, path in module_files().items()
                     if 'environ.setdefault("MUJOCO_GL"' in path.read_text())
    assert setters == ["vfmpc.sim"]


def tree_paths(tree: str, root: str = "python/vfmpc/") -> set[str]:
    """The paths below ``root`` that an indented tree (two spaces a level) names."""
    paths, stack, inside = set(), [], False
    for line in tree.splitlines():
        if not line.strip():
            continue
        name, depth = line.split()[0], (len(line) - len(line.lstrip())) // 2
        if depth == 0:
            inside, stack = name == root, []
            continue
        if inside:
            stack = stack[: depth - 1] + [name.rstrip("/")]
            paths.add("/".join(stack))
    return paths


def test_the_architecture_tree_lists_every_module():
    text = (PACKAGE.parents[1] / "docs" / "ARCHITECTURE.md").read_text()
    listed = tree_paths(text.split("## Tree", 1)[1].split("```")[1])
    assert {"sim/env.py", "data/episodes.py", "viz.py"} <= listed  # the reader reads the tree
    missing = sorted(rel for path in module_files().values()
                     if (rel := str(path.relative_to(PACKAGE))) not in listed
                     and not (path.name == "__init__.py" and rel.count("/") == 1 and rel.split("/")[0] in listed))
    assert not missing, f"docs/ARCHITECTURE.md's tree leaves out {missing}"


def test_no_file_cites_a_document_outside_the_repository():
    root = PACKAGE.parents[1]
    outside = ("DESIGN" + ".md", "../" + "shared")  # the first draft lived outside the repository
    texts = [p for d in ("python", "rust", "tests", "benches", "docs") for p in (root / d).rglob("*")
             if p.suffix in (".py", ".pyi", ".rs", ".md", ".toml")] + [root / "README.md"]
    cited = [f"{p.relative_to(root)}: {s}" for p in texts for s in outside if s in p.read_text()]
    assert not cited, "\n".join(cited)
