"""The layering rule as a test: every finevln import (module level and inside functions,
``TYPE_CHECKING`` blocks included) points down the layer order, and the package import graph
has no cycle. A new upward import or cycle fails CI with the offending lines named.

Layers, bottom first (a package may import its own layer and those below it):

    core < fine < datasets < envs < worldmodels < encoders < backbones < qa_pretraining < prepare
         < train < eval < runner < viz < serve < build, cli

``fine`` imports only torch and ``core``. ``backbones`` sits below ``prepare`` because
preparation calls the backbone's processor (tokenizer, frame encoding). ``viz`` records what
``prepare`` made and ``eval`` rolls out; nothing below it imports it (rerun-sdk is optional).
"""

from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

import pytest

import finevln

PACKAGE = Path(finevln.__file__).parent
LAYERS = ["core", "fine", "datasets", "envs", "worldmodels", "encoders", "backbones", "qa_pretraining", "prepare", "train", "eval", "runner",
          "viz", "serve", "build", "cli"]
TOP = {"__init__", "__main__", "build", "cli"}  # may import anything
RANK = {name: i for i, name in enumerate(LAYERS)}


def module_name(path: Path) -> str:
    rel = path.relative_to(PACKAGE.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def finevln_imports(path: Path) -> list[tuple[int, str]]:
    """(line, imported module) for every finevln import in the file, relative ones resolved."""
    tree = ast.parse(path.read_text(), filename=str(path))
    here = module_name(path).split(".")
    package = here if path.name == "__init__.py" else here[:-1]
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - node.level + 1]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            if name.split(".")[0] == "finevln":
                out.append((node.lineno, name))
                for alias in node.names:  # `from finevln.x import submodule`
                    sub = f"{name}.{alias.name}"
                    if (PACKAGE.parent / Path(*sub.split("."))).with_suffix(".py").exists() or \
                            (PACKAGE.parent / Path(*sub.split(".")) / "__init__.py").exists():
                        out.append((node.lineno, sub))
        elif isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names if a.name.split(".")[0] == "finevln"]
    return out


def layer_of(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def all_modules() -> list[Path]:
    return sorted(p for p in PACKAGE.rglob("*.py"))


def test_every_package_has_a_layer():
    packages = {layer_of(module_name(p)) for p in all_modules()}
    unknown = packages - set(LAYERS) - TOP
    assert not unknown, f"packages with no place in the layer order (add them to LAYERS): {sorted(unknown)}"


def test_imports_point_down():
    bad = []
    for path in all_modules():
        src = layer_of(module_name(path))
        if src in TOP:
            continue
        for line, target in finevln_imports(path):
            dst = layer_of(target)
            if dst == "__init__":
                bad.append(f"{path.relative_to(PACKAGE.parent)}:{line} imports the top-level package")
            elif dst in TOP and dst not in RANK:
                bad.append(f"{path.relative_to(PACKAGE.parent)}:{line} imports {target}")
            elif RANK[dst] > RANK[src]:
                bad.append(f"{path.relative_to(PACKAGE.parent)}:{line} ({src}) imports {target} ({dst}, a higher layer)")
    assert not bad, "imports that point up a layer:\n" + "\n".join(bad)


def test_fine_imports_only_torch_and_core():
    allowed_third_party = {"torch", "math", "copy", "dataclasses", "typing", "__future__", "functools", "collections",
                           "contextlib"}
    bad = []
    for path in (PACKAGE / "fine").rglob("*.py"):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.ImportFrom) and not node.level:
                names = [node.module or ""]
            elif isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            for n in names:
                top = n.split(".")[0]
                if top == "finevln":
                    if layer_of(n) not in ("fine", "core"):
                        bad.append(f"{path.name}:{node.lineno} imports {n}")
                elif top not in allowed_third_party:
                    bad.append(f"{path.name}:{node.lineno} imports {n}")
    assert not bad, "fine/ must import only torch, the standard library and finevln.core:\n" + "\n".join(bad)


def _graph() -> dict[str, set[str]]:
    known = {module_name(p) for p in all_modules()}
    graph: dict[str, set[str]] = defaultdict(set)
    for path in all_modules():
        src = module_name(path)
        for _, target in finevln_imports(path):
            while target not in known and "." in target:
                target = target.rsplit(".", 1)[0]
            if target != src and target in known:
                graph[src].add(target)
    return graph


def find_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(set(graph) | {w for ws in graph.values() for w in ws}):
        if v not in index:
            visit(v)
    return out


def test_no_import_cycles():
    cycles = find_cycles(_graph())
    assert not cycles, "import cycles (cut each):\n" + "\n".join(" <-> ".join(c) for c in cycles)


@pytest.mark.parametrize("graph,expect", [({"a": {"b"}, "b": {"a"}}, [["a", "b"]]), ({"a": {"b"}, "b": set()}, [])])
def test_cycle_finder_finds_cycles(graph, expect):
    assert find_cycles(graph) == expect
