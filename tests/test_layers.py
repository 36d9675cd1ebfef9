"""The package's imports point one way: each module imports only from its own layer or
the layers below it, and no group of modules imports each other in a circle. Every import
counts (at the top of a file, inside a function, under `TYPE_CHECKING`), so a cycle cannot
hide in a late import."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"

LAYERS: tuple[tuple[str, tuple[str, ...]], ...] = (
    (
        "leaves",
        (
            "rqst._tracing",
            "rqst.types",
            "rqst.errors",
            "rqst.plugins",
            "rqst.fields",
            "rqst.optimize",
            "rqst.results",
            "rqst.tblog",
            "rqst.progress",
            "rqst.backends",
            "rqst.figures",
            "rqst.generative",
        ),
    ),
    (
        "core",
        (
            "rqst.reward",
            "rqst.store",
            "rqst.acquisition",
            "rqst.planner",
            "rqst.agent",
            "rqst.synthesis",
            "rqst.pairs",
            "rqst.domain",
            "rqst.contract",
        ),
    ),
    ("loop", ("rqst.loop",)),
    ("users", ("rqst.users",)),
    (
        "orchestration",
        (
            "rqst.configs",
            "rqst.registry",
            "rqst.runner",
            "rqst.sweep",
            "rqst.experiments",
            "rqst.plotting",
            "rqst.export",
            "rqst.api",
        ),
    ),
    ("domains", ("rqst.domains",)),
    ("cli", ("rqst.cli", "rqst.commands", "rqst.__main__")),
    ("package", ("rqst",)),
)
"""Bottom to top: a module's layer is that of the longest prefix naming it. The package
itself (`rqst/__init__.py`, which exports `rqst.api.load_run` on first use) is the top,
and names only itself: a module in no other layer is in none."""


def modules(root: Path = SRC) -> dict[str, Path]:
    out = {}
    for path in sorted((root / "rqst").rglob("*.py")):
        parts = path.relative_to(root).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = path
    return out


def imports(name: str, path: Path, known: set[str]) -> set[str]:
    """The package's modules that `name` imports, wherever in the file."""
    package = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package[: len(package) - node.level + 1] + ([base] if base else []))
            targets = [f"{base}.{a.name}" for a in node.names] + [base]
        else:
            continue
        for target in targets:
            # `from rqst.x import y` names module rqst.x.y if there is one, else rqst.x.
            if target in known and target != name:
                found.add(target)
                break
    return found


def layer(name: str) -> int:
    best = (-1, -1)
    for rank, (_, prefixes) in enumerate(LAYERS):
        for prefix in prefixes:
            inside = name.startswith(prefix + ".") and prefix != "rqst"
            if (name == prefix or inside) and len(prefix) > best[0]:
                best = (len(prefix), rank)
    if best[1] < 0:
        raise AssertionError(f"{name} is in no layer: add it to LAYERS")
    return best[1]


def graph(root: Path = SRC) -> dict[str, set[str]]:
    mods = modules(root)
    return {name: imports(name, path, set(mods)) for name, path in mods.items()}


def upward(edges: dict[str, set[str]]) -> list[str]:
    return sorted(
        f"{a} ({LAYERS[layer(a)][0]}) imports {b} ({LAYERS[layer(b)][0]})"
        for a, targets in edges.items()
        for b in targets
        if layer(b) > layer(a) and b != "rqst"
    )


def cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(edges.get(v, ())):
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

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return out


def test_every_module_is_in_a_layer_and_imports_only_downwards():
    edges = graph()
    for name in edges:
        layer(name)
    assert upward(edges) == []


def test_no_modules_import_each_other_in_a_circle():
    assert cycles(graph()) == []


@pytest.mark.parametrize(
    ("files", "problem"),
    [
        ({"rqst/loop.py": "from rqst.domains.nav import domain\n"}, "upward"),
        (
            {
                "rqst/plotting.py": "import rqst.sweep\n",
                "rqst/sweep.py": "def f():\n    from rqst import plotting\n",
            },
            "cycle",
        ),
        (
            {
                "rqst/registry.py": (
                    "from typing import TYPE_CHECKING\n"
                    "if TYPE_CHECKING:\n    from rqst.experiments.registry import E\n"
                ),
                "rqst/experiments/__init__.py": "",
                "rqst/experiments/registry.py": "from ..registry import x\n",
            },
            "cycle",
        ),
    ],
)
def test_the_check_catches_an_upward_import_and_a_hidden_cycle(tmp_path, files, problem):
    for rel, text in {"rqst/__init__.py": "", "rqst/domains/__init__.py": "", **files}.items():
        path = tmp_path / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    (tmp_path / "rqst/domains/nav").mkdir(exist_ok=True)
    (tmp_path / "rqst/domains/nav/__init__.py").write_text("")
    (tmp_path / "rqst/domains/nav/domain.py").write_text("")
    edges = graph(tmp_path)
    found = upward(edges) if problem == "upward" else cycles(edges)
    assert found, f"no {problem} found in {files}"
